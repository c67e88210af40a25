"""`exelmap update`: frame-level predictions → per-log fused changes, a GeoJSON change report, an updated AV2 map.

    UPDATE_DIR/changes.geojson              accepted changes, WGS84 (RFC 7946), one Feature each
    UPDATE_DIR/maps/<log_id>/<map file>     the stale AV2 map with the accepted changes applied
    UPDATE_DIR/predictions.parquet          the updated map seen from every frame, for `evaluate` (`.frames`)
    UPDATE_DIR/logs/<log_id>.json           every hypothesis of the log with its votes (resumable, atomic per log)
    UPDATE_DIR/logs/<log_id>.parquet        the log's part of predictions.parquet
    UPDATE_DIR/update.json, update.md       per log: the changes, and the frames that argued for and against each

Fusion rules: `exelmap.update.fusion`; file formats: `docs/format.md`. Per log, on prepare's executors; a rerun
skips logs fused from the same inputs with the same config.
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
from numpy.typing import NDArray

from exelmap import __version__
from exelmap.data import schema
from exelmap.data.change import DETECTED, SIDE_BITS, SIDES, Change
from exelmap.data.checks import read_json
from exelmap.data.dataset import PairsDataset, load_pairs
from exelmap.data.elements import KIND_NAMES, PED_CROSSING, MapElements
from exelmap.data.marks import BOUNDARY_TYPE_NAMES
from exelmap.data.outputs import check_log_id, check_output_folder, remove_own_temporaries, writer_lock
from exelmap.data.predictions import (
    PAIRS_KEY,
    PREDICTIONS_KIND,
    FrameElements,
    element_ids,
    frame_elements_from_lists,
    pairs_stamp,
    read_predictions,
    write_predictions,
)
from exelmap.errors import DataError, UsageError
from exelmap.parallel import LogResult, RunSummary, check_executor, map_logs
from exelmap.synth.edits import city_to_wgs84
from exelmap.synth.marking import shared_copies
from exelmap.update.av2_map import Retype, apply_map_changes, max_id, read_map_text
from exelmap.update.frames import updated_frames
from exelmap.update.fusion import FusedChange, FusionConfig, Rigs, RoadSurface, fuse_log, road_surface

KIND = "exelmap.update"
OUTPUT_NAMES = ("changes.geojson", "update.json", "update.md", "predictions.parquet", "maps", "logs")
RECORD_VERSION = "6"  # of `logs/<log_id>.json` and the fusion rules: a record of another version is fused again


@dataclass
class UpdateSummary(RunSummary):
    """What `update` did: per log its result; `changes` every hypothesis (accepted or not)."""

    changes: list[FusedChange] = field(default_factory=list)


def stale_map_text(
    pairs: PairsDataset, log_id: str, changes: list[dict[str, Any]] | None = None
) -> tuple[str, str, dict[str, Any]]:
    """`(file name, text, parsed)` of the log's stale AV2 map.

    The raw map of the log is the one it was prepared from. For synthetic changes it is the current map: the
    stale map lacks the crossings the pairs label inserted, holds those labelled deleted, and has the stale
    boundary types where the pairs label a marking change (`changes.parquet`, sources `random` and `manual`). For
    TbV (source `tbv`) it is the stale map itself.

    Args:
        changes: the rows of `changes.parquet` (read from `pairs` when not given).
    """
    path, text, doc = read_map_text(pairs.data().log_dir(log_id))
    rows = pairs.changes().to_pylist() if changes is None else changes
    changes = [r for r in rows if r["log_id"] == log_id and r["source"] != "tbv"]
    remove = [r["element_id"] for r in changes if r["type"] == Change.INSERTED.noun]
    added = [r["element_id"] for r in changes if r["type"] == Change.DELETED.noun]
    retyped = [(r["element_id"], r["changed_sides"]) for r in changes if r["type"] == Change.MARKING.noun]
    if not remove and not added and not retyped:
        return path.name, text, doc
    stale = schema.map_elements_from_table(pairs.map_table(log_id))
    rows = {int(e): k for k, e in enumerate(stale.element_id.tolist())}
    add = []
    for element_id in added:
        center, left, right = stale.take(np.array([rows[element_id]])).fixed_polylines(2)
        add.append((element_id, np.stack([center[0], left[0], right[0]])))
    types = np.stack([stale.left_type, stale.right_type], axis=1)  # (E, 2): the stale map's types
    changed = [(rows[e], side) for e, sides in retyped for side, bit in enumerate(SIDE_BITS) if sides & bit]
    retype = segment_retypes(stale, {(k, side): int(types[k, side]) for k, side in changed})
    text = apply_map_changes(text, doc, path, remove, add, retype)
    return path.name, text, json.loads(text)


def marking_boundaries(stale: MapElements, accepted: list[FusedChange]) -> dict[tuple[int, int], int]:
    """`(stale row, side index)` → new boundary type, for every boundary the accepted marking changes retype: the
    element's changed sides and every copy of that painted line in the neighbouring lanes
    (`exelmap.synth.marking.shared_copies`), so the updated map never calls one copy solid and another dashed."""
    marking = [c for c in accepted if c.change == Change.MARKING and c.changed_sides and c.new_types is not None]
    if not marking:
        return {}
    rows = {int(e): k for k, e in enumerate(stale.element_id.tolist())}
    copies = shared_copies(stale)
    new_type: dict[tuple[int, int], int] = {}
    for c in marking:
        for side, bit in enumerate(SIDE_BITS):
            if c.changed_sides & bit:
                for boundary in copies.get((rows[c.element_id], side), [(rows[c.element_id], side)]):
                    new_type[boundary] = c.new_types[side]
    return new_type


def segment_retypes(stale: MapElements, new_type: dict[tuple[int, int], int]) -> list[Retype]:
    """`(element row, side index)` → boundary type, as the retypes of every AV2 lane segment of those elements."""
    return [(lane_id, SIDES[side], t) for (e, side), t in sorted(new_type.items()) for lane_id in stale.source_ids[e]]


def update_log(
    pairs_path: Path,
    log_id: str,
    out: Path,
    pred: FrameElements,
    config: FusionConfig,
    fingerprint: str,
    changes: list[dict[str, Any]],
) -> LogResult:
    """Fuse one log's predictions and write its updated map and its `logs/<log_id>.json`; never raises for data."""
    start = perf_counter()
    record_path = out / "logs" / f"{log_id}.json"
    frames_path = record_path.with_suffix(".parquet")
    if record_path.is_file() and frames_path.is_file():
        try:
            done = json.loads(record_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            done = {}
        if done.get("fingerprint") == fingerprint:
            return LogResult(log_id, None, "skipped", counts=done["counts"], records={"changes": done["changes"]})
    try:
        pairs = PairsDataset(pairs_path)
        table = pairs.frames(log_id, ["timestamp_ns", "city", "city_SE3_ego", "prior", "cameras"])
        if table.num_rows == 0:
            raise DataError("the log has no frames (no poses)", log_id=log_id)
        poses = table["city_SE3_ego"].combine_chunks().flatten().to_numpy().reshape(-1, 4, 4)
        where = str(pairs.path / "frames" / f"{log_id}.parquet")
        prior = frame_elements_from_lists(table["prior"], pairs.num_points, where, truth=True)
        stale = schema.map_elements_from_table(pairs.map_table(log_id))
        cfg = pairs.manifest["prepare_config"]
        timestamps, prior_ids = table["timestamp_ns"].to_numpy(), element_ids(table["prior"], where)
        fov = (float(cfg["fov_x"]), float(cfg["fov_y"]))
        rigs = Rigs.from_records(table["cameras"].to_pylist())
        surface = road_surface(stale)
        fused = fuse_log(log_id, timestamps, poses, prior, prior_ids, pred, stale, fov, config, rigs, surface)
        name, text, doc = stale_map_text(pairs, log_id, changes)
        next_id = max_id(doc) + 1
        accepted = [c for c in fused if c.accepted]
        for c in accepted:
            if c.change == Change.INSERTED and c.kind == PED_CROSSING:
                c.element_id, next_id = next_id, next_id + 1
        remove = [c.element_id for c in accepted if c.change == Change.DELETED and c.kind == PED_CROSSING]
        add = [(c.element_id, c.points) for c in accepted if c.change == Change.INSERTED and c.kind == PED_CROSSING]
        retyped = marking_boundaries(stale, accepted)
        retype = segment_retypes(stale, retyped)
        updated = apply_map_changes(text, doc, name, remove, add, retype)
        min_length = float(cfg["min_piece_length"])
        if config.online:
            frames = online_frames(
                log_id,
                timestamps,
                poses,
                prior,
                prior_ids,
                pred,
                stale,
                fov,
                config,
                rigs,
                min_length,
                surface=surface,
                whole=accepted,
            )
        else:
            frames = updated_frames(prior, prior_ids, poses, accepted, retyped, stale.element_id, fov, min_length)
        city = table["city"][0].as_py()
        counts = {
            "frames": table.num_rows,
            "hypotheses": len(fused),
            "insertions": sum(c.change == Change.INSERTED for c in accepted),
            "deletions": sum(c.change == Change.DELETED for c in accepted),
            "markings": sum(c.change == Change.MARKING for c in accepted),
            "crossings_written": len(remove) + len(add),
            "boundaries_written": len(retype),
        }
        rows = [{**c.to_record(), "city": city} for c in fused]
        schema.write_text_atomic(updated, out / "maps" / log_id / name)
        write_predictions(
            frames_path, [(log_id, int(t)) for t in timestamps], frames, {"exelmap.source": KIND}, pairs.log_digests()
        )
        schema.write_json_atomic({"fingerprint": fingerprint, "counts": counts, "changes": rows}, record_path)
    except (DataError, OSError) as e:
        error = e if isinstance(e, DataError) else DataError(f"cannot read or write: {e}")
        return LogResult(log_id, None, "failed", reason=str(error.with_context(log_id=log_id)))
    return LogResult(log_id, None, "ok", counts=counts, records={"changes": rows}, seconds=perf_counter() - start)


def online_frames(
    log_id: str,
    timestamps: NDArray[np.int64],
    city_SE3_ego: NDArray[np.float64],
    prior: FrameElements,
    prior_ids: NDArray[np.int64],
    pred: FrameElements,
    stale: MapElements,
    fov: tuple[float, float],
    config: FusionConfig,
    rigs: Rigs | None,
    min_length: float,
    surface: RoadSurface | None = None,
    whole: list[FusedChange] | None = None,
) -> FrameElements:
    """One log's updated map per frame, each fused from its frame and the frames before it only (`fuse_log` on
    frames 0..t, its accepted changes cropped into frame t by `updated_frames`): what a vehicle driving the log
    would know at each frame. The last frame's is the whole log's answer. Arguments as for `fuse_log`, with
    `min_length` prepare's shortest piece, `surface` `road_surface(stale)` (None: made here) and `whole` the
    whole log's accepted changes where the caller has them (the last frame's; None: fused here); F fusions of up
    to F frames per log.
    """
    parts, surface = [], surface or road_surface(stale)
    last = len(timestamps) - 1
    for t in range(len(timestamps)):
        if t == last and whole is not None:
            accepted = whole
        else:
            seen = np.arange(t + 1)
            fused = fuse_log(
                log_id,
                timestamps[seen],
                city_SE3_ego[seen],
                _frames(prior, 0, t + 1),
                prior_ids[: prior.frame_offsets[t + 1]],
                _frames(pred, 0, t + 1),
                stale,
                fov,
                config,
                rigs.take(seen) if rigs is not None else None,
                surface,
            )
            accepted = [c for c in fused if c.accepted]
        retyped = marking_boundaries(stale, accepted)
        here = slice(prior.frame_offsets[t], prior.frame_offsets[t + 1])
        parts.append(
            updated_frames(
                _frames(prior, t, t + 1),
                prior_ids[here],
                city_SE3_ego[t : t + 1],
                accepted,
                retyped,
                stale.element_id,
                fov,
                min_length,
            )
        )
    return FrameElements.concatenate_frames(parts)


def _frames(e: FrameElements, start: int, stop: int) -> FrameElements:
    """The elements of frames `start`..`stop - 1`."""
    a, b = e.frame_offsets[start], e.frame_offsets[stop]
    return e.take(np.arange(a, b), np.diff(e.frame_offsets[start : stop + 1]))


def _fingerprint(pairs: PairsDataset, log_id: str, pred: FrameElements, config: FusionConfig) -> str:
    h = hashlib.sha256()
    h.update(json.dumps([pairs.manifest["logs"][log_id]["shards"], pairs.manifest.get("shards")]).encode())
    h.update(config.hash().encode())
    h.update(RECORD_VERSION.encode())
    for name in ("frame_offsets", "kind", "points", "left_type", "right_type", "score", "p_change"):
        h.update(np.ascontiguousarray(getattr(pred, name)).tobytes())
    return h.hexdigest()[:16]


def update(
    pairs: Path,
    predictions: Path,
    out: Path,
    config: FusionConfig | None = None,
    workers: int = 1,
    progress: bool = True,
    executor: str = "local",
    ray_address: str | None = None,
) -> UpdateSummary:
    """Fuse frame-level predictions per log and write the change report and the updated AV2 maps (module doc).

    Args:
        pairs: the `synth` PAIRS folder the predictions are for.
        predictions: predictions in the interchange format, for frames of `pairs`.
        out: the UPDATE_DIR to write.
        config: fusion settings (`FusionConfig`).
        workers, executor, ray_address: as for `prepare`.
        progress: show a progress bar.

    Raises:
        UsageError: an invalid config, or an `out` that is an input or another folder.
        DataError: predictions for frames not in `pairs`, or a predictions file without any row.
    """
    config = config or FusionConfig()
    config.validate()
    check_executor(workers, executor)
    out = Path(out)
    check_output_folder(out, None, OUTPUT_NAMES, inputs=[pairs, predictions])
    start = perf_counter()
    dataset = PairsDataset(pairs)
    data = load_pairs(pairs)
    read = read_predictions(predictions, data.frames, data.num_points, log_digests=data.log_digests)
    if len(read.missing) == len(data.frames):
        raise DataError("no prediction for any frame of the pairs (an empty predictions file?)", path=predictions)
    missing_logs = {log_id for log_id, _ in read.missing}
    changes = dataset.changes().to_pylist()  # read once, each log takes its rows
    jobs = []
    results_missing = []
    for i, log_id in enumerate(data.log_ids):
        frames = np.nonzero(data.log_of_frame == i)[0]
        if log_id in missing_logs:
            n = sum(1 for k, _ in read.missing if k == log_id)
            reason = f"log {log_id}: {n} of its {len(frames)} frames have no predictions row in {predictions}"
            results_missing.append(LogResult(log_id, dataset.split(log_id), "failed", reason=reason))
            continue
        counts = np.diff(read.elements.frame_offsets)[frames]
        a = read.elements.frame_offsets[frames[0]]
        pred = read.elements.take(np.arange(a, a + counts.sum()), counts)
        fingerprint = _fingerprint(dataset, log_id, pred, config)
        jobs.append(
            (
                check_log_id(log_id),
                dataset.split(log_id),
                (dataset.path, log_id, out, pred, config, fingerprint, [r for r in changes if r["log_id"] == log_id]),
            )
        )
    with writer_lock(out):
        remove_own_temporaries(out, ("", "logs", *(f"maps/{log_id}" for log_id in data.log_ids)))
        # An update writes the whole folder: what an earlier run wrote for logs not in these pairs is removed.
        for record in (out / "logs").glob("*.json") if (out / "logs").is_dir() else []:
            if record.stem not in data.log_ids:
                for old_map in (out / "maps" / record.stem).glob("log_map_archive_*.json"):
                    old_map.unlink()
                record.with_suffix(".parquet").unlink(missing_ok=True)
                record.unlink()
        results = map_logs(
            update_log,
            jobs,
            workers=workers,
            desc="update",
            progress=progress,
            executor=executor,
            ray_address=ray_address,
        )
        results = sorted(results + results_missing, key=lambda r: r.log_id)
        for r in results:
            r.split = dataset.split(r.log_id)
        summary = UpdateSummary(out=out, results=results, seconds=perf_counter() - start)
        rows = summary.collected("changes")
        summary.changes = [FusedChange.from_record(r) for r in rows]
        cities = {r["log_id"]: r["city"] for r in rows}
        schema.write_json_atomic(_geojson(summary.changes, cities), out / "changes.geojson")
        _write_frames(out, [r.log_id for r in results if r.status != "failed"], config, dataset.log_digests())
        report = _report(summary, dataset, predictions, config)
        schema.write_json_atomic(report, out / "update.json")
        schema.write_text_atomic(format_update(report) + "\n", out / "update.md")
    return summary


def _write_frames(out: Path, log_ids: list[str], config: FusionConfig, log_digests: dict[str, str]) -> None:
    """`predictions.parquet`: the logs' parts (`logs/<log_id>.parquet`) one after the other; the failed logs have
    none, so `evaluate` reports their frames as missing."""
    parts = [
        schema.read_parquet(out / "logs" / f"{log_id}.parquet").replace_schema_metadata(None) for log_id in log_ids
    ]
    table = pa.concat_tables(parts) if parts else schema.predictions_schema().empty_table()
    meta = {
        "exelmap.kind": PREDICTIONS_KIND,
        "exelmap.source": KIND,
        "exelmap.fusion_config_hash": config.hash(),
        PAIRS_KEY: pairs_stamp(log_digests, set(log_ids)),
    }
    schema.write_parquet_atomic(table.replace_schema_metadata(None), out / "predictions.parquet", meta)


def read_update_report(update_dir: Path) -> dict[str, Any]:
    """`update.json` of an UPDATE_DIR, checked to be one.

    Raises:
        UsageError: no `update.json` of kind "exelmap.update" there.
    """
    path = Path(update_dir) / "update.json"
    doc = read_json(path, "update report") if path.is_file() else None
    if not isinstance(doc, dict) or doc.get("kind") != KIND or not isinstance(doc.get("logs"), dict):
        raise UsageError(f"{update_dir}: not an exelmap update output (no update.json of kind {KIND!r})")
    for log_id in doc["logs"]:
        check_log_id(log_id, path)
    return doc


def change_feature(change: FusedChange, city: str | None) -> dict[str, Any]:
    """A GeoJSON Feature (WGS84) of a fused change; crossings as their 4 corners, lanes as their outline."""
    left, right = change.points[1], change.points[2]
    if change.kind == PED_CROSSING:
        left, right = left[[0, -1]], right[[0, -1]]
    xy = np.concatenate([left, right[::-1]])[:, :2]
    signed = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
    if signed < 0:  # RFC 7946: exterior rings counterclockwise
        xy = xy[::-1]
    if city is None:
        raise DataError("the log's city is unknown, so WGS84 cannot be written", log_id=change.log_id)
    lonlat = city_to_wgs84(xy, city)
    coords = [[round(x, 9), round(y, 9)] for x, y in np.concatenate([lonlat, lonlat[:1]]).tolist()]
    seen = change.seen_timestamps()
    return {
        "type": "Feature",
        "properties": {
            "log_id": change.log_id,
            "change": change.change.name.lower(),
            "kind": KIND_NAMES[change.kind],
            "element_id": change.element_id if change.element_id >= 0 else None,
            "confidence": round(change.confidence, 4),
            "frames_seen": change.frames_seen,
            "frames_visible": change.frames_visible,
            "first_timestamp_ns": seen[0] if seen else None,
            "last_timestamp_ns": seen[-1] if seen else None,
            "retyped": retyped_text(change.to_record()) if change.change == Change.MARKING else None,
        },
        "geometry": {"type": "Polygon", "coordinates": [coords]},
    }


def retyped_text(record: dict[str, Any]) -> str:
    """A marking change's sides and new types in words ("left → dashed"), from its `update.json` record."""
    sides = [i for i, bit in enumerate(SIDE_BITS) if record["changed_sides"] & bit]
    if not sides or record["new_types"] is None:
        return "side unknown, not written"
    return ", ".join(f"{SIDES[i]} → {BOUNDARY_TYPE_NAMES[record['new_types'][i]]}" for i in sides)


def _geojson(changes: list[FusedChange], cities: dict[str, str | None]) -> dict[str, Any]:
    features = [change_feature(c, cities[c.log_id]) for c in changes if c.accepted]
    return {"type": "FeatureCollection", "features": features}


def _report(summary: UpdateSummary, dataset: PairsDataset, predictions: Path, config: FusionConfig) -> dict[str, Any]:
    logs: dict[str, Any] = {}
    for r in summary.results:
        entry: dict[str, Any] = {"status": "failed" if r.status == "failed" else "ok", "split": r.split}
        entry |= {"reason": r.reason} if r.status == "failed" else {"counts": r.counts}
        entry["changes"] = r.records.get("changes", [])
        logs[r.log_id] = entry
    return {
        "kind": KIND,
        "exelmap_version": __version__,
        "pairs": str(dataset.path.resolve()),
        "pairs_config_hash": dataset.config_hash,
        "predictions": str(Path(predictions).resolve()),
        "config": asdict(config),
        "counts": {
            "logs": len(summary.results),
            "logs_failed": len(summary.failed),
            "hypotheses": len(summary.changes),
            "insertions": sum(c.accepted and c.change == Change.INSERTED for c in summary.changes),
            "deletions": sum(c.accepted and c.change == Change.DELETED for c in summary.changes),
            "markings": sum(c.accepted and c.change == Change.MARKING for c in summary.changes),
        },
        "logs": logs,
    }


def format_update(report: dict[str, Any]) -> str:
    """`update.md`: per log its accepted changes and the frames for and against each, then the rejected ones."""
    c = report["counts"]
    weighed = "weighted " if report["config"].get("weigh_by_view") else ""
    lines = [
        "# exelmap update",
        "",
        f"{c['logs']} logs ({c['logs_failed']} failed): {c['insertions']} insertions, {c['deletions']} deletions and "
        f"{c['markings']} marking changes accepted of {c['hypotheses']} hypotheses (rules: at least "
        f"{report['config']['min_frames']} frames flag it, {weighed}mean vote ≥ {report['config']['min_confidence']}).",
    ]
    if report["config"].get("online"):
        lines += [
            "",
            "`predictions.parquet` is online: each frame's updated map is fused from it and the frames before.",
        ]
    for log_id, entry in report["logs"].items():
        lines += ["", f"## {log_id}", ""]
        if entry["status"] == "failed":
            lines.append(f"failed: {entry['reason']}")
            continue
        if not entry["changes"]:
            lines.append("no change hypothesis: the map is confirmed as it is.")
            continue
        lines += [
            "| change | kind | element | confidence | frames for / visible | first – last frame (ns) | accepted |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in sorted(entry["changes"], key=lambda r: (not r["accepted"], -r["confidence"])):
            span = "–" if r["first_timestamp_ns"] is None else f"{r['first_timestamp_ns']} – {r['last_timestamp_ns']}"
            element = r["element_id"] if r["element_id"] >= 0 else "new"
            what = r["change"] + (f" ({retyped_text(r)})" if r["change"] == "marking" else "")
            lines.append(
                f"| {what} | {KIND_NAMES[r['kind']]} | {element} | {r['confidence']:.2f} | "
                f"{r['frames_seen']} / {r['frames_visible']} | {span} | {'yes' if r['accepted'] else 'no'} |"
            )
    return "\n".join(lines)


def format_summary(summary: UpdateSummary) -> str:
    """A one-screen summary of an `update` run."""
    accepted = [c.change for c in summary.changes if c.accepted]
    counts = ", ".join(f"{accepted.count(c)} {c.noun}s" for c in DETECTED)
    lines = [
        f"logs     {len(summary.results)} ({len(summary.failed)} failed, "
        f"{sum(r.status == 'skipped' for r in summary.results)} already fused)",
        f"changes  {counts} accepted of {len(summary.changes)} hypotheses",
        f"output   {summary.out}/changes.geojson, update.md, maps/, predictions.parquet",
        f"time     {summary.seconds:.2f} s",
    ]
    return "\n".join(lines + [f"failed: {r.reason}" for r in summary.failed])
