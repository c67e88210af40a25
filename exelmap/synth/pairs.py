"""`exelmap synth`: stale/current map pairs with element-level change labels, written as `PAIRS/`.

Per log: the prepared map M and its changes (`exelmap.synth.changes`) give the change map, the union of the stale
and current maps with a label per element. It is cropped once per frame with the same field-of-view code and
settings as `prepare` (`exelmap.data.fov`). The prior of a frame is the pieces of stale-map elements; the target is
all pieces, each with its label, so an unchanged target element is identical to its prior element.

    PAIRS/manifest.json
    PAIRS/maps/<log_id>.parquet     the stale map, city frame (same schema as prepare's maps/)
    PAIRS/frames/<log_id>.parquet   one row per frame: prior, target (with `change`, `changed_sides`), and
                                    has_insertion, has_deletion, has_marking
    PAIRS/changes.parquet           one row per changed element
    PAIRS/tbv_report.json           (synth tbv) what became of every TbV event
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from time import perf_counter
from typing import Any

import numpy as np
import pyarrow as pa

from exelmap import __version__
from exelmap.data import schema
from exelmap.data.change import DETECTED, Change
from exelmap.data.dataset import LogView, PreparedDataset
from exelmap.data.elements import MapElements
from exelmap.data.fov import FrameCrops, crop_to_fov
from exelmap.data.outputs import MANIFEST, check_output_folder, remove_own_temporaries, writer_lock
from exelmap.errors import DataError, UsageError
from exelmap.parallel import LogResult, RunSummary, check_executor, map_logs
from exelmap.synth.changes import (
    ChangeMap,
    LogChanges,
    apply_changes,
    choose_deletions,
    log_rng,
    new_element_ids,
    polygon_crossing,
)
from exelmap.synth.edits import BoundaryEdit, CrossingEdit, read_edits
from exelmap.synth.marking import random_flips, retype, shared_copies
from exelmap.synth.tbv import CROSSWALK_EVENTS, TbvEvent, read_tbv_annotations, tbv_log_changes, tbv_log_ids

KIND = "exelmap.pairs"
CHANGES = "changes.parquet"
TBV_REPORT = "tbv_report.json"
OUTPUT_NAMES = (MANIFEST, "maps", "frames", CHANGES, TBV_REPORT)


@dataclass(frozen=True)
class SynthConfig:
    """Configuration of `synth`.

    Args:
        seed: seed of the random changes; each log draws from `(seed, log_id)`, so results do not depend on the
            order or the number of workers.
        delete_rate: each crossing visible in at least one frame is deleted with this probability.
        deletions_per_log: or exactly this many visible crossings per log are deleted (default 1).
        flips_per_log: painted lane boundaries per log, visible in at least one frame, whose type the stale map
            flips (solid ↔ dashed, with every copy of the line: `exelmap.synth.marking`); default 0.
        edits: SHA-256 of each GeoJSON edit file applied (their content is part of the configuration).
        tbv_annotations: SHA-256 of the TbV annotation file (`synth tbv`), else None.
    """

    seed: int = 0
    delete_rate: float | None = None
    deletions_per_log: int | None = 1
    flips_per_log: int = 0
    edits: tuple[str, ...] = ()
    tbv_annotations: str | None = None

    def hash(self, data_config_hash: str) -> str:
        """16-hex-digit hash of this config, the prepared data's config hash and the schema version."""
        payload = json.dumps(
            {"config": asdict(self), "data": data_config_hash, "schema_version": schema.SCHEMA_VERSION},
            sort_keys=True,
        )
        return hashlib.sha256(payload.encode()).hexdigest()[:16]


ChangeBuilder = Callable[[PreparedDataset, str, MapElements, np.ndarray], tuple[LogChanges, list[dict[str, Any]]]]


def synthetic_changes(
    dataset: PreparedDataset,
    log_id: str,
    elements: MapElements,
    visible_ids: np.ndarray,
    *,
    config: SynthConfig,
    edits: list[CrossingEdit | BoundaryEdit],
) -> tuple[LogChanges, list[dict[str, Any]]]:
    """Random crossing deletions and boundary flips, plus the log's manual edits."""
    rng = log_rng(config.seed, log_id)
    changes = LogChanges()
    for element_id in choose_deletions(elements, visible_ids, rng, config.delete_rate, config.deletions_per_log):
        changes.remove_from_stale.append(element_id)
        changes.source[element_id] = "random"
    crossings = [e for e in edits if isinstance(e, CrossingEdit)]
    for element_id, edit in zip(new_element_ids(elements.element_id, len(crossings)), crossings, strict=True):
        changes.add_to_stale.append(polygon_crossing(edit.corners, element_id))
        changes.source[element_id] = "manual"
    retypes = [e for e in edits if isinstance(e, BoundaryEdit)]
    if not retypes and config.flips_per_log == 0:
        return changes, []
    groups = shared_copies(elements)  # the copies of every painted line, found once per log
    for edit in retypes:
        index = int(np.nonzero(elements.element_id == edit.element_id)[0][0])
        retyped = retype(elements, groups, index, edit.side, edit.stale_type)
        changes.stale_types |= retyped
        changes.source |= dict.fromkeys(retyped, "manual")
    # Random flips leave alone every line a manual retype touched.
    flips = random_flips(elements, groups, visible_ids, rng, config.flips_per_log, keep=set(changes.stale_types))
    changes.stale_types |= flips
    changes.source |= dict.fromkeys(flips, "random")
    return changes, []


def tbv_changes(
    dataset: PreparedDataset, log_id: str, elements: MapElements, visible_ids: np.ndarray, *, events: list[TbvEvent]
) -> tuple[LogChanges, list[dict[str, Any]]]:
    """The log's labelled TbV crosswalk changes (the prepared map is the stale map)."""
    log = LogView(dataset, log_id)
    return tbv_log_changes(events, elements, lambda xy: log.heights(xy, f"{dataset.log_dir(log_id)}: TbV polygon"))


def _frames_table(base: pa.Table, change_map: ChangeMap, crops: FrameCrops, num_points: int) -> pa.Table:
    """The pairs' frames of one log: the base columns, prior (stale types), target (labels, sides), `has_*`."""
    label = change_map.change[crops.element_index]
    sides = change_map.changed_sides[crops.element_index]
    prior = crops.select(label != Change.INSERTED)
    frame_of_piece = crops.frame_of_piece()
    extra = {"change": pa.array(label, pa.int8()), "changed_sides": pa.array(sides, pa.int8())}
    return pa.Table.from_arrays(
        [
            *[base[c].combine_chunks() for c in ("log_id", "timestamp_ns", "city", "city_SE3_ego", "cameras")],
            schema.list_per_frame(
                schema.element_struct_array(change_map.stale_typed(), prior, num_points), prior.frame_offsets
            ),
            schema.list_per_frame(
                schema.element_struct_array(change_map.elements, crops, num_points, extra=extra), crops.frame_offsets
            ),
            *(pa.array(np.bincount(frame_of_piece[label == c], minlength=base.num_rows) > 0) for c in DETECTED),
        ],
        schema=schema.pairs_frames_schema(num_points),
    )


def _change_rows(log_id: str, change_map: ChangeMap, crops: FrameCrops, source: dict[int, str]) -> list[dict]:
    """One `changes.parquet` row per changed element of the log."""
    frame_of_piece = crops.frame_of_piece()
    changed = np.nonzero(change_map.change != Change.UNCHANGED)[0]
    polygons = change_map.elements.take(changed)
    rows = []
    for k, e in enumerate(changed.tolist()):
        a, b = polygons.offsets[k], polygons.offsets[k + 1]
        ring = np.concatenate([polygons.left[a:b], polygons.right[a:b][::-1], polygons.left[a : a + 1]])
        element_id = int(change_map.elements.element_id[e])
        rows.append(
            {
                "log_id": log_id,
                "element_id": element_id,
                "type": Change(int(change_map.change[e])).noun,
                "changed_sides": int(change_map.changed_sides[e]),
                "kind": int(change_map.elements.kind[e]),
                "polygon": ring.reshape(-1).tolist(),
                "source": source[element_id],
                "frames_visible": len(np.unique(frame_of_piece[crops.element_index == e])),
            }
        )
    return rows


def synth_log(data: Path, log_id: str, out: Path, config_hash: str, build: ChangeBuilder) -> LogResult:
    """Write one log's stale map and frames; never raises for bad data (a "failed" result instead)."""
    start = perf_counter()
    dataset = PreparedDataset(data)
    maps_path, frames_path = out / "maps" / f"{log_id}.parquet", out / "frames" / f"{log_id}.parquet"
    try:
        elements = dataset.map_elements(log_id)
        base = dataset.frames(log_id, ["log_id", "timestamp_ns", "city", "city_SE3_ego", "cameras", "elements"])
        visible = np.unique(base["elements"].combine_chunks().flatten().field("element_id").to_numpy())
        changes, report = build(dataset, log_id, elements, visible)
        change_map = apply_changes(elements, changes)
        cfg = dataset.config
        poses = base["city_SE3_ego"].combine_chunks().flatten().to_numpy().reshape(-1, 4, 4)
        crops = crop_to_fov(change_map.elements, poses, cfg.fov_x, cfg.fov_y, cfg.num_points, cfg.min_piece_length)
        frames = _frames_table(base, change_map, crops, cfg.num_points)
        rows = _change_rows(log_id, change_map, crops, changes.source)
        counts = {
            "frames": base.num_rows,
            "insertions": int(np.sum(change_map.change == Change.INSERTED)),
            "deletions": int(np.sum(change_map.change == Change.DELETED)),
            "markings": int(np.sum(change_map.change == Change.MARKING)),
            **{f"frames_with_{c.noun}": int(frames[schema.has_change(c)].to_numpy().sum()) for c in DETECTED},
            "prior_elements": int(np.sum(change_map.in_stale[crops.element_index])),
            "target_elements": len(crops),
        }
        metadata = schema.shard_metadata(config_hash, counts)
        frames_path.unlink(missing_ok=True)
        hashes = {
            "maps": schema.write_parquet_atomic(
                schema.maps_table(log_id, change_map.stale_map(), cfg.num_points), maps_path, metadata
            )
        }
        hashes["frames"] = schema.write_parquet_atomic(frames, frames_path, metadata)
    except (DataError, OSError) as e:
        if isinstance(e, OSError):
            e = DataError(f"cannot read or write: {e}")
        for path in (frames_path, maps_path):
            path.unlink(missing_ok=True)
        return LogResult(
            log_id, None, "failed", reason=str(e.with_context(log_id=log_id)), seconds=perf_counter() - start
        )
    return LogResult(
        log_id,
        dataset.split(log_id),
        "ok",
        counts=counts,
        seconds=perf_counter() - start,
        records={"changes": rows, "report": report},
        shards=hashes,
    )


@dataclass
class SynthSummary(RunSummary):
    """What `synth` did; `report` lists what became of every TbV event (`synth tbv`)."""

    report: list[dict[str, Any]] = field(default_factory=list)


def _sha256(path: Path) -> str:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError as e:
        raise UsageError(f"{path}: cannot read: {e}") from None


def _run(
    dataset: PreparedDataset,
    out: Path,
    config: SynthConfig,
    builders: dict[str, ChangeBuilder],
    workers: int,
    progress: bool,
    extra_report: list[dict[str, Any]] | None = None,
    executor: str = "local",
    ray_address: str | None = None,
) -> SynthSummary:
    start = perf_counter()
    out = Path(out)
    check_executor(workers, executor)
    if not builders:
        raise UsageError(f"{dataset.path}: no converted log to make pairs from (every log failed in prepare)")
    check_output_folder(out, KIND, OUTPUT_NAMES, inputs=[dataset.path, *dataset_roots(dataset)])
    config_hash = config.hash(dataset.config_hash)
    with writer_lock(out):
        remove_own_temporaries(out, ("", "maps", "frames"))
        # A synth run writes the whole folder: logs of an earlier run that this one does not write are removed.
        for folder in ("maps", "frames"):
            for shard in (out / folder).glob("*.parquet") if (out / folder).is_dir() else []:
                if shard.stem not in builders:
                    shard.unlink()
        jobs = [
            (log_id, dataset.split(log_id), (dataset.path, log_id, out, config_hash, b))
            for log_id, b in builders.items()
        ]
        results = map_logs(
            synth_log,
            jobs,
            workers=workers,
            desc="synth",
            progress=progress,
            executor=executor,
            ray_address=ray_address,
        )
        summary = SynthSummary(out=out, results=results, seconds=perf_counter() - start)
        summary.report = summary.collected("report") + (extra_report or [])
        rows = summary.collected("changes")
        changes = pa.Table.from_pylist(rows, schema=schema.CHANGES_SCHEMA)
        digest = schema.write_parquet_atomic(
            changes, out / CHANGES, schema.shard_metadata(config_hash, {"changes": len(rows)})
        )
        if config.tbv_annotations is not None:
            schema.write_json_atomic(summary.report, out / TBV_REPORT)
        schema.write_json_atomic(_manifest(dataset, config, config_hash, summary, digest), out / MANIFEST)
    return summary


def dataset_roots(dataset: PreparedDataset) -> list[Path]:
    """The raw log folders a prepared dataset was converted from (inputs that no output may touch)."""
    return sorted({dataset.log_root(log_id) for log_id in dataset.log_ids()})


def synthesize(
    data: Path,
    out: Path,
    config: SynthConfig | None = None,
    edits: list[Path] = (),
    workers: int = 1,
    progress: bool = True,
    executor: str = "local",
    ray_address: str | None = None,
) -> SynthSummary:
    """Make stale/current pairs from a prepared dataset: random crossing deletions plus GeoJSON insertions.

    Args:
        data: a `prepare` output folder.
        out: the `PAIRS` folder to write.
        config: seed and deletion settings (`edits` hashes are filled in from `edits`).
        edits: GeoJSON edit files (`exelmap.synth.edits`), validated before any log is written.
        workers: processes working on logs in parallel.
        progress: show a progress bar.
        executor, ray_address: as for `prepare` ("local" or "ray").

    Raises:
        UsageError: `data` is not a prepared dataset, or the options conflict.
        DataError: an invalid edit, naming the file and the feature index.
    """
    config = config or SynthConfig()
    if config.delete_rate is not None and config.deletions_per_log is not None:
        raise UsageError("give either a delete rate or a number of deletions per log, not both")
    if config.delete_rate is not None and not 0.0 <= config.delete_rate <= 1.0:
        raise UsageError(f"delete rate must be within [0, 1], got {config.delete_rate}")
    if config.deletions_per_log is not None and config.deletions_per_log < 0:
        raise UsageError(f"deletions per log must be >= 0, got {config.deletions_per_log}")
    if config.flips_per_log < 0:
        raise UsageError(f"boundary flips per log must be >= 0, got {config.flips_per_log}")
    dataset = PreparedDataset(data)
    config = SynthConfig(**{**asdict(config), "edits": tuple(_sha256(p) for p in edits)})
    all_edits = read_edits(list(edits), dataset)
    builders: dict[str, ChangeBuilder] = {
        log_id: partial(synthetic_changes, config=config, edits=[e for e in all_edits if e.log_id == log_id])
        for log_id in dataset.log_ids()
    }
    return _run(dataset, out, config, builders, workers, progress, executor=executor, ray_address=ray_address)


NO_CHANGE_LOGS = ("all", "summer2020", "none")


def synthesize_tbv(
    data: Path,
    annotations: Path,
    out: Path,
    workers: int = 1,
    progress: bool = True,
    no_change_logs: str = "all",
) -> SynthSummary:
    """Build the real-change evaluation set from TbV's labelled crosswalk changes (`exelmap.synth.tbv`).

    Logs of the dataset with at least one crosswalk event are written, and the annotated logs without any event
    (no change at all) as negatives, so that sequence-level Acc⁻ is defined. The TbV val split has 6 such logs; the
    paper evaluates on "all four sequences with no change" without naming them. `no_change_logs` chooses: "all"
    (the 6), "summer2020" (the 4 of them captured in summer 2020; the other two are from autumn 2020 and winter
    2021 — the only split of the 6 into 4 and 2 the data suggests, a guess the paper does not confirm) or "none".
    Every event is reported in `tbv_report.json` (labelled, unmatched, not labelled, or its log not in the dataset).
    """
    if no_change_logs not in NO_CHANGE_LOGS:
        raise UsageError(f"no_change_logs must be one of {', '.join(NO_CHANGE_LOGS)}, got {no_change_logs!r}")
    dataset = PreparedDataset(data)
    events = read_tbv_annotations(annotations)
    config = SynthConfig(deletions_per_log=None, tbv_annotations=_sha256(annotations))
    logs = set(dataset.log_ids())
    by_log: dict[str, list[TbvEvent]] = {log_id: [] for log_id in tbv_log_ids(annotations)}
    for event in events:
        by_log[event.log_id].append(event)
    with_crossings = {log_id for log_id, v in by_log.items() if any(e.change_type in CROSSWALK_EVENTS for e in v)}
    without_change = {log_id for log_id, v in by_log.items() if not v}
    if no_change_logs == "summer2020":
        without_change = {log_id for log_id in without_change if log_id.endswith("__Summer_2020")}
    elif no_change_logs == "none":
        without_change = set()
    builders: dict[str, ChangeBuilder] = {
        log_id: partial(tbv_changes, events=by_log[log_id])
        for log_id in sorted((with_crossings | without_change) & logs)
    }
    missing = [
        {"log_id": e.log_id, "event": e.index, "change_type": e.change_type, "status": "log not in the dataset"}
        for e in events
        if e.log_id not in logs
    ]
    if not builders:
        raise UsageError(
            f"{data}: none of the {len(with_crossings)} annotated TbV logs with crosswalk changes is in it"
        )
    return _run(dataset, out, config, builders, workers, progress, extra_report=missing)


def _manifest(
    dataset: PreparedDataset, config: SynthConfig, config_hash: str, summary: SynthSummary, changes_sha256: str
) -> dict[str, Any]:
    insertions, deletions = summary.total("insertions"), summary.total("deletions")
    ratio = f"{insertions / deletions:.2f}:1" if deletions else None  # undefined without deletions
    logs: dict[str, Any] = {}
    for r in summary.results:
        entry: dict[str, Any] = {"status": "failed" if r.status == "failed" else "ok", "split": r.split}
        if r.status == "failed":
            entry["reason"] = r.reason
        else:
            entry |= {"counts": dict(sorted(r.counts.items())), "shards": r.shards}
        logs[r.log_id] = entry
    keys = (
        "frames",
        "insertions",
        "deletions",
        "markings",
        "frames_with_insertion",
        "frames_with_deletion",
        "frames_with_marking",
        "prior_elements",
        "target_elements",
    )
    return {
        "kind": KIND,
        "schema_version": schema.SCHEMA_VERSION,
        "exelmap_version": __version__,
        "data": str(dataset.path.resolve()),
        "data_config_hash": dataset.config_hash,
        "prepare_config": dataset.manifest["config"],
        "config": asdict(config),
        "config_hash": config_hash,
        "counts": {
            "logs": len(summary.results),
            "logs_ok": len(summary.results) - len(summary.failed),
            "logs_failed": len(summary.failed),
            **{k: summary.total(k) for k in keys},
            "insertion_to_deletion": ratio,
        },
        "shards": {"changes": changes_sha256},
        "logs": logs,
    }


def format_summary(summary: SynthSummary) -> str:
    """A human-readable summary of a `synth` run."""
    ins, dels = summary.total("insertions"), summary.total("deletions")
    frames = summary.total("frames")
    rows = [
        (
            "logs",
            f"{len(summary.results)} ({len(summary.results) - len(summary.failed)} written, "
            f"{len(summary.failed)} failed)",
        ),
        (
            "frames",
            f"{frames} ({summary.total('frames_with_insertion')} with an insertion, "
            f"{summary.total('frames_with_deletion')} with a deletion)",
        ),
        (
            "changes",
            f"{ins} insertions, {dels} deletions"
            + (f" (ratio {ins / dels:.1f}:1)" if dels else "")
            + f", {summary.total('markings')} boundary-type changes",
        ),
        ("time", f"{summary.seconds:.2f} s ({frames / max(summary.seconds, 1e-9):.0f} frames/s)"),
        ("output", str(summary.out)),
    ]
    if summary.report:
        statuses: dict[str, int] = {}
        for row in summary.report:
            key = row["status"].split(":")[0]
            statuses[key] = statuses.get(key, 0) + 1
        rows.append(("TbV events", ", ".join(f"{v} {k}" for k, v in sorted(statuses.items()))))
    width = max(len(k) for k, _ in rows)
    return "\n".join([f"{k:<{width}}  {v}" for k, v in rows] + [f"failed: {r.reason}" for r in summary.failed])
