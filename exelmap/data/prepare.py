"""`exelmap prepare`: AV2 / TbV logs → per-frame lane-segment shards (the dataset every later stage reads).

Per log, once: read and validate the map, resegment it (`exelmap.data.resegment`), read poses and the camera rig.
Per frame, in one vectorised batch for the whole log: transform, crop to the field of view, resample
(`exelmap.data.fov`). Output layout (`docs/format.md`):

    DATASET/manifest.json
    DATASET/maps/<log_id>.parquet     one row per element, city frame
    DATASET/frames/<log_id>.parquet   one row per frame, elements in the ego frame

Shards are written atomically. A rerun adds logs to the dataset and skips those already converted from the same
input (fingerprint of the map, pose, calibration and image files) with the same config; a log whose input
changed is converted again and reported.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from time import perf_counter
from typing import Any

import numpy as np
import pyarrow as pa

from exelmap import __version__
from exelmap.data import schema
from exelmap.data.av2_map import BadElementPolicy, read_log_map
from exelmap.data.cameras import REFERENCE_CAMERA, RING_CAMERAS, CameraCalibration, image_timestamps, read_rig
from exelmap.data.elements import LANE, PED_CROSSING
from exelmap.data.fov import crop_to_fov
from exelmap.data.logs import LogRef, find_logs
from exelmap.data.marks import MARK_MAPPING_VERSION
from exelmap.data.outputs import (
    MANIFEST,
    check_log_id,
    check_output_folder,
    file_sha256,
    remove_own_temporaries,
    writer_lock,
)
from exelmap.data.poses import interpolate_poses, nearest_index, read_poses, sample_timestamps
from exelmap.data.resegment import resegment
from exelmap.errors import DataError, UsageError
from exelmap.parallel import LogResult, RunSummary, check_executor, map_logs

KIND = "exelmap.prepare"
OUTPUT_NAMES = (MANIFEST, "maps", "frames")


@dataclass(frozen=True)
class PrepareConfig:
    """Configuration of `prepare`.

    Args:
        fov_x: half extent of the field of view along ego x (forward), metres.
        fov_y: half extent along ego y (left), metres.
        rate_hz: frame rate; OpenLane-V2 samples at 2 Hz.
        num_points: points per polyline (OpenLane-V2: 10).
        min_piece_length: cropped pieces with a shorter 2D centerline (metres) are dropped.
        cameras: cameras recorded per frame.
        on_bad_element: "fail" fails the log on a bad lane segment or crossing; "drop" drops the element and
            records a warning. The default is "fail": a silently missing crossing would look like a map change.
    """

    fov_x: float = 25.0
    fov_y: float = 25.0
    rate_hz: float = 2.0
    num_points: int = 10
    min_piece_length: float = 1.0
    cameras: tuple[str, ...] = RING_CAMERAS
    on_bad_element: BadElementPolicy = "fail"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict."""
        d = asdict(self)
        d["cameras"] = list(self.cameras)
        return d

    def hash(self) -> str:
        """Stable 16-hex-digit hash of the config, the schema version and the mark-type mapping's version."""
        payload = json.dumps(
            {
                "config": self.to_dict(),
                "schema_version": schema.SCHEMA_VERSION,
                "mark_mapping_version": MARK_MAPPING_VERSION,
            },
            sort_keys=True,
        )
        return hashlib.sha256(payload.encode()).hexdigest()[:16]

    def validate(self) -> None:
        """Raise `UsageError` on values that cannot work."""
        if self.fov_x <= 0 or self.fov_y <= 0:
            raise UsageError(f"field of view must be positive, got {self.fov_x} x {self.fov_y}")
        if self.rate_hz <= 0:
            raise UsageError(f"rate must be positive, got {self.rate_hz}")
        if not self.min_piece_length >= 0:
            raise UsageError(f"min_piece_length must be >= 0, got {self.min_piece_length}")
        if self.num_points < 2:
            raise UsageError(f"num_points must be at least 2, got {self.num_points}")
        if self.on_bad_element not in ("fail", "drop"):
            raise UsageError(f"on_bad_element must be 'fail' or 'drop', got {self.on_bad_element!r}")


PRESETS: dict[str, PrepareConfig] = {
    "exelmap": PrepareConfig(),  # the ExelMap paper: ±25 m square, 2 Hz
    "lanesegnet": PrepareConfig(fov_x=51.2, fov_y=25.6),  # LaneSegNet / OpenLane-V2 range
}


@dataclass
class PrepareSummary(RunSummary):
    """What `prepare` did, with the config it used."""

    config: PrepareConfig = PRESETS["exelmap"]
    kept: dict[str, Any] = field(default_factory=dict)  # manifest entries of earlier runs' logs, kept as they are


def shard_paths(out: Path, log_id: str) -> tuple[Path, Path]:
    """`(maps, frames)` shard paths of a log."""
    return out / "maps" / f"{log_id}.parquet", out / "frames" / f"{log_id}.parquet"


def _camera_records(
    log: LogRef, root: Path, rig: list[CameraCalibration], frame_ns: np.ndarray
) -> list[list[dict[str, Any]]]:
    """Per frame, one record per camera of the rig with its nearest image (or none)."""
    per_camera = []
    for cam in rig:
        stamps = image_timestamps(log.path, cam.name)
        static = {
            "name": cam.name,
            "width": cam.width,
            "height": cam.height,
            "K": cam.K.reshape(-1).tolist(),
            "distortion": cam.distortion.tolist(),
            "ego_SE3_cam": cam.ego_SE3_cam.reshape(-1).tolist(),
        }
        if len(stamps) == 0:
            per_camera.append([{**static, "image_path": None, "timestamp_ns": None}] * len(frame_ns))
            continue
        folder = (log.path / "sensors" / "cameras" / cam.name).relative_to(root).as_posix()
        nearest = stamps[nearest_index(stamps, frame_ns)]
        per_camera.append(
            [{**static, "image_path": f"{folder}/{ts}.jpg", "timestamp_ns": int(ts)} for ts in nearest.tolist()]
        )
    return [list(frame) for frame in zip(*per_camera, strict=True)] if rig else [[] for _ in frame_ns]


def input_fingerprint(log: LogRef) -> str:
    """SHA-256 over everything `prepare_log` reads: the map folder, poses and calibration (content), and the
    camera image file names (not their pixels). Hex, 16 digits."""
    h = hashlib.sha256()
    files = [
        *sorted((log.path / "map").glob("*")),
        log.path / "city_SE3_egovehicle.feather",
        *sorted((log.path / "calibration").glob("*")),
    ]
    for path in files:
        if path.is_file():
            h.update(f"{path.relative_to(log.path).as_posix()}\0{file_sha256(path)}\0".encode())
    cameras = log.path / "sensors" / "cameras"
    if cameras.is_dir():
        for folder in sorted(p for p in cameras.iterdir() if p.is_dir()):
            names = sorted(p.name for p in folder.glob("*.jpg"))
            h.update(f"{folder.name}\0{len(names)}\0{chr(0).join(names)}\0".encode())
    return h.hexdigest()[:16]


def _kept_shards(
    paths: tuple[Path, Path], config_hash: str, fingerprint: str, recorded: dict[str, str] | None
) -> tuple[dict[str, str], dict[str, Any]] | None:
    """`(shard hashes, frames metadata)` when both shards are complete and current, else None."""
    metas = [schema.read_shard_metadata(p) for p in paths]
    if not all(
        m
        and m.get("config_hash") == config_hash
        and m.get("schema_version") == schema.SCHEMA_VERSION
        and m.get("input_fingerprint") == fingerprint
        for m in metas
    ):
        return None
    hashes = {"maps": file_sha256(paths[0]), "frames": file_sha256(paths[1])}
    if recorded is not None and recorded != hashes:
        return None  # changed since the manifest recorded it
    if recorded is None:  # a killed run wrote them but no manifest: verify page checksums and row counts
        try:
            for p in paths:
                schema.read_parquet(p, check_rows=True)
        except DataError:
            return None
    return hashes, metas[1]


def prepare_log(
    log: LogRef,
    root: Path,
    out: Path,
    config: PrepareConfig,
    overwrite: bool = False,
    recorded: dict[str, str] | None = None,
) -> LogResult:
    """Convert one log into its `maps/` and `frames/` shards.

    Args:
        recorded: the shard hashes the dataset's manifest holds for the log, if any.

    Never raises for bad input: a `DataError` becomes a "failed" result naming log, file and field, and no
    shard of the log is left behind.
    """
    start = perf_counter()
    try:
        check_log_id(log.log_id, log.path)
    except DataError as e:  # reported, but kept out of the manifest, where the id would be a path
        shown = log.log_id if len(log.log_id) <= 60 else log.log_id[:60] + "..."
        return LogResult(log.log_id, log.split, "failed", reason=f"log {shown}: {e}", extra={"unsafe_id": True})
    maps_path, frames_path = shard_paths(out, log.log_id)
    config_hash = config.hash()
    extra = {"root": str(root), "path": log.path.relative_to(root).as_posix()}
    warnings: list[str] = []
    try:
        fingerprint = input_fingerprint(log)
    except OSError as e:
        reason = f"log {log.log_id}: cannot read its files: {e}"
        return LogResult(log.log_id, log.split, "failed", reason=reason, extra=extra)
    if not overwrite:
        kept = _kept_shards((maps_path, frames_path), config_hash, fingerprint, recorded)
        if kept is not None:
            hashes, meta = kept
            extra["images"] = meta.get("images") == "true"
            return LogResult(
                log.log_id,
                log.split,
                "skipped",
                counts=meta["counts"],
                seconds=perf_counter() - start,
                shards=hashes,
                extra=extra,
            )
        if recorded is not None or frames_path.exists():
            warnings.append(
                f"log {log.log_id}: its input or its shards changed since they were written: converted again"
            )
    try:
        log_map = read_log_map(log.path, config.on_bad_element)
        elements = resegment(log_map.static_map)
        pose_ns, city_SE3_ego = read_poses(log.path)
        rig = read_rig(log.path, config.cameras)
        reference_ns = image_timestamps(log.path, REFERENCE_CAMERA)
        if len(reference_ns):
            if not rig:
                raise DataError("camera images but no calibration/ folder", path=log.path / "calibration")
            reference_ns = reference_ns[(reference_ns >= pose_ns[0]) & (reference_ns <= pose_ns[-1])]
            if len(reference_ns) == 0:
                raise DataError("no ring_front_center image within the pose time range", path=log.path / "sensors")
            frame_ns = sample_timestamps(reference_ns, config.rate_hz)
            frame_poses = interpolate_poses(pose_ns, city_SE3_ego, frame_ns)
        else:
            frame_ns = sample_timestamps(pose_ns, config.rate_hz)
            frame_poses = city_SE3_ego[np.searchsorted(pose_ns, frame_ns)]
        crops = crop_to_fov(
            elements, frame_poses, config.fov_x, config.fov_y, config.num_points, config.min_piece_length
        )
        counts = {
            "frames": len(frame_ns),
            "frame_elements": len(crops),
            "elements": len(elements),
            "lanes": int(np.sum(elements.kind == LANE)),
            "ped_crossings": int(np.sum(elements.kind == PED_CROSSING)),
            "av2_lane_segments": len(log_map.static_map.vector_lane_segments),
            "av2_ped_crossings": len(log_map.static_map.vector_pedestrian_crossings),
            "cameras": len(rig),
        }
        cameras = schema.camera_list_array(_camera_records(log, root, rig, frame_ns))
        element_lists = schema.list_per_frame(
            schema.element_struct_array(elements, crops, config.num_points), crops.frame_offsets
        )
        frames = pa.Table.from_arrays(
            [*schema.frame_base_arrays(log.log_id, frame_ns, log_map.city, frame_poses, cameras), element_lists],
            schema=schema.frames_schema(config.num_points),
        )
        maps = schema.maps_table(log.log_id, elements, config.num_points)
        has_images = bool(len(reference_ns))
        metadata = {
            **schema.shard_metadata(config_hash, counts),
            f"{schema.META_PREFIX}input_fingerprint": fingerprint,
            f"{schema.META_PREFIX}images": str(has_images).lower(),
        }
        # Frames last: a log counts as done only when its frames shard exists with this config hash.
        frames_path.unlink(missing_ok=True)
        hashes = {"maps": schema.write_parquet_atomic(maps, maps_path, metadata)}
        hashes["frames"] = schema.write_parquet_atomic(frames, frames_path, metadata)
        extra["images"] = has_images
    except (DataError, OSError) as e:
        if isinstance(e, OSError):
            e = DataError(f"cannot read or write: {e}")
        for path in (frames_path, maps_path):
            path.unlink(missing_ok=True)
        return LogResult(
            log.log_id,
            log.split,
            "failed",
            reason=str(e.with_context(log_id=log.log_id)),
            seconds=perf_counter() - start,
            extra=extra,
        )
    return LogResult(
        log.log_id,
        log.split,
        "ok",
        counts=counts,
        warnings=warnings + log_map.warnings,
        seconds=perf_counter() - start,
        shards=hashes,
        extra=extra,
    )


def prepare(
    root: Path,
    out: Path,
    config: PrepareConfig | None = None,
    workers: int = 1,
    overwrite: bool = False,
    progress: bool = True,
    executor: str = "local",
    ray_address: str | None = None,
) -> PrepareSummary:
    """Convert every log under `root` into a prepared dataset at `out`.

    Args:
        root: a log folder, a split folder of logs, or a dataset root holding `train/ val/ test/`.
        out: the dataset folder to write (`manifest.json`, `maps/`, `frames/`).
        config: conversion settings; `PRESETS["exelmap"]` by default.
        workers: processes working on logs in parallel.
        overwrite: redo logs already converted with the same config.
        progress: show a progress bar over logs.
        executor: "local" (processes on this machine) or "ray" (one Ray task per log).
        ray_address: Ray cluster address (None: a local Ray instance).

    Returns:
        A summary with one result per log; failed logs are listed with their reason, the others are written.

    Raises:
        UsageError: `root` is missing or holds no log, or the config is invalid.
    """
    config = config or PRESETS["exelmap"]
    config.validate()
    check_executor(workers, executor)
    root, out = Path(root).resolve(), Path(out)
    logs = find_logs(root)
    check_output_folder(out, KIND, OUTPUT_NAMES, inputs=[root])
    with writer_lock(out):
        remove_own_temporaries(out, ("", "maps", "frames"))  # left by a killed run; finished shards are kept
        previous = _previous_logs(out, config, overwrite, {log.log_id for log in logs})
        start = perf_counter()
        jobs = [
            (
                log.log_id,
                log.split,
                (log, root, out, config, overwrite, (previous.get(log.log_id) or {}).get("shards")),
            )
            for log in logs
        ]
        results = map_logs(
            prepare_log,
            jobs,
            workers=workers,
            desc="prepare",
            progress=progress,
            executor=executor,
            ray_address=ray_address,
        )
        summary = PrepareSummary(out=out, config=config, results=results, seconds=perf_counter() - start)
        summary.kept = {k: v for k, v in previous.items() if k not in {r.log_id for r in results}}
        schema.write_json_atomic(_manifest(summary), out / MANIFEST)
    return summary


def _previous_logs(out: Path, config: PrepareConfig, overwrite: bool, this_run: set[str]) -> dict[str, Any]:
    """The log entries of the dataset already at `out` (an incremental run adds to them).

    A dataset of another config is refused unless `overwrite`; then its other logs' shards are removed.
    """
    path = out / MANIFEST
    if not path.is_file():
        return {}
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UsageError(f"{path}: unreadable manifest ({e}); remove {out} or choose another --out") from None
    logs = manifest.get("logs") if isinstance(manifest, dict) else None
    if not isinstance(logs, dict):
        raise UsageError(f"{path}: not an exelmap dataset manifest; remove {out} or choose another --out")
    same = manifest.get("config_hash") == config.hash() and manifest.get("schema_version") == schema.SCHEMA_VERSION
    if same:
        return {check_log_id(k, path): v for k, v in logs.items() if isinstance(v, dict)}
    if not overwrite:
        raise UsageError(
            f"{out} was prepared with another config or schema version (config hash {manifest.get('config_hash')}, "
            f"now {config.hash()}): pass --overwrite to replace it, or choose another --out"
        )
    for log_id in logs:
        if check_log_id(log_id, path) not in this_run:
            for shard in shard_paths(out, log_id):
                shard.unlink(missing_ok=True)
    return {}


def _manifest(summary: PrepareSummary) -> dict[str, Any]:
    logs: dict[str, Any] = dict(summary.kept)
    for r in summary.results:
        if r.extra.get("unsafe_id"):
            continue
        entry: dict[str, Any] = {"status": "failed" if r.status == "failed" else "ok", "split": r.split, **r.extra}
        if r.status == "failed":
            entry["reason"] = r.reason
        else:
            entry["counts"] = dict(sorted(r.counts.items()))  # same bytes whether converted now or skipped
            entry["shards"] = r.shards
        if r.warnings:
            entry["warnings"] = r.warnings
        logs[r.log_id] = entry
    logs = dict(sorted(logs.items()))
    ok = [v for v in logs.values() if v["status"] == "ok"]
    keys = ("frames", "frame_elements", "elements", "lanes", "ped_crossings", "av2_lane_segments", "av2_ped_crossings")
    return {
        "kind": KIND,
        "schema_version": schema.SCHEMA_VERSION,
        "exelmap_version": __version__,
        "config": summary.config.to_dict(),
        "config_hash": summary.config.hash(),
        "counts": {
            "logs": len(logs),
            "logs_ok": len(ok),
            "logs_failed": len(logs) - len(ok),
            "logs_map_only": sum(1 for v in ok if not v.get("images")),
            **{k: sum(v["counts"].get(k, 0) for v in ok) for k in keys},
        },
        "logs": logs,
    }


def format_summary(summary: PrepareSummary) -> str:
    """A human-readable summary table of a `prepare` run, failed logs listed one per line."""
    status = [r.status for r in summary.results]
    frames = summary.total("frames")
    rate = frames / summary.seconds if summary.seconds > 0 else 0.0
    rows = [
        (
            "logs",
            f"{len(summary.results)} ({status.count('ok')} converted, {status.count('skipped')} already done, "
            f"{status.count('failed')} failed)" + (f"; {len(summary.kept)} earlier logs kept" if summary.kept else ""),
        ),
        ("frames", f"{frames}"),
        (
            "map only",
            f"{sum(1 for r in summary.results if r.status != 'failed' and not r.extra.get('images'))} logs without "
            "camera images (train and predict need images)",
        ),
        (
            "map elements",
            f"{summary.total('elements')} ({summary.total('lanes')} lanes, "
            f"{summary.total('ped_crossings')} crossings) from {summary.total('av2_lane_segments')} AV2 "
            f"lane segments",
        ),
        ("frame elements", f"{summary.total('frame_elements')}"),
        ("time", f"{summary.seconds:.2f} s ({rate:.0f} frames/s)"),
        ("output", f"{summary.out}"),
    ]
    width = max(len(k) for k, _ in rows)
    lines = [f"{k:<{width}}  {v}" for k, v in rows]
    lines += [f"warning: {w}" for r in summary.results for w in r.warnings]
    lines += [f"failed: {r.reason}" for r in summary.failed]
    return "\n".join(lines)
