"""The predictions interchange format (`predictions.parquet`): any model's output, scored by `exelmap evaluate`.

One row per frame: `log_id` (string), `timestamp_ns` (int64) and `elements`, a list of structs
{`kind` int8 (0 lane, 1 ped_crossing), `centerline`, `left`, `right` (each `3 · num_points` float32, ego frame),
`left_type`, `right_type` int8, `score` float32 (element confidence), and one float32 change probability per
detected change (`exelmap.data.change.PROB_FIELDS`: `p_insert`, `p_delete`, `p_marking`)}. An element is flagged
with a change when its probability is ≥ 0.5. The updated map is the predicted elements not flagged deleted. A frame
of the pairs without a row has no predictions (reported).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely
from numpy.typing import NDArray

from exelmap.data.change import CHANGE_VALUES, DETECTED, LEFT_SIDE, PROB_FIELDS, RIGHT_SIDE, Change
from exelmap.data.elements import LANE, PED_CROSSING
from exelmap.data.marks import BOUNDARY_TYPES
from exelmap.data.outputs import check_output_file
from exelmap.data.schema import predictions_schema, read_parquet, read_shard_metadata, write_parquet_atomic
from exelmap.errors import DataError

FLAG_THRESHOLD = 0.5
MAX_ELEMENTS_PER_FRAME = 1000  # predictions with more elements in a frame are refused (memory and time bound)
MAX_EGO_DISTANCE_M = 1000.0  # ego-frame coordinates beyond this are refused (a city-frame mix-up, or corruption)
_ELEMENT_ARRAYS = ("kind", "points", "left_type", "right_type", "score", "p_change", "changed_sides")
PREDICTION_FIELDS = ("kind", "centerline", "left", "right", "left_type", "right_type", "score", *PROB_FIELDS)


@dataclass(frozen=True)
class FrameElements:
    """Elements of many frames as flat arrays (predictions, or the pairs' prior / target).

    Args:
        frame_offsets: `(F + 1,)` frame f owns elements `frame_offsets[f]:frame_offsets[f + 1]`.
        kind: `(N,)` int8.
        points: `(N, 3, P, 3)` float64 polylines: centerline, left, right; ego frame.
        left_type, right_type: `(N,)` int8.
        score: `(N,)` float32 confidence (1 for ground truth).
        p_change: `(N, len(DETECTED))` float32 probability of each detected change, columns in `DETECTED` order
            (`Change.column`). Ground truth holds its labels one-hot (`one_hot`): every label but UNCHANGED has a
            column, so `change` gives them back exactly.
        changed_sides: `(N,)` int8 which boundaries a MARKING change concerns (`LEFT_SIDE` | `RIGHT_SIDE` bits);
            ground truth only, 0 elsewhere.
    """

    frame_offsets: NDArray[np.int64]
    kind: NDArray[np.int8]
    points: NDArray[np.float64]
    left_type: NDArray[np.int8]
    right_type: NDArray[np.int8]
    score: NDArray[np.float32]
    p_change: NDArray[np.float32]
    changed_sides: NDArray[np.int8]

    def __len__(self) -> int:
        return len(self.kind)

    @property
    def num_frames(self) -> int:
        return len(self.frame_offsets) - 1

    def frame_index(self) -> NDArray[np.int64]:
        """`(N,)` frame of each element."""
        return np.repeat(np.arange(self.num_frames), np.diff(self.frame_offsets))

    def flagged(self, change: Change) -> NDArray[np.bool_]:
        """`(N,)` elements flagged with `change` (its probability ≥ `FLAG_THRESHOLD`)."""
        return self.p_change[:, change.column] >= FLAG_THRESHOLD

    @property
    def changed(self) -> NDArray[np.bool_]:
        """`(N,)` elements flagged with any detected change."""
        return (self.p_change >= FLAG_THRESHOLD).any(axis=1)

    @property
    def change(self) -> NDArray[np.int8]:
        """`(N,)` `Change` labels: the most probable flagged change, UNCHANGED where none is (ground truth exactly)."""
        best = self.p_change.argmax(axis=1) if len(self) else np.zeros(0, np.int64)
        labels = np.asarray([int(c) for c in DETECTED], np.int8)[best]
        return np.where(self.changed, labels, np.int8(Change.UNCHANGED)).astype(np.int8)

    def take(self, index: NDArray[np.int64], frame_counts: NDArray[np.int64]) -> FrameElements:
        """The elements at `index`, in that order, grouped into frames of `frame_counts` elements."""
        return FrameElements(
            frame_offsets=np.concatenate([[0], np.cumsum(frame_counts)]).astype(np.int64),
            **{name: getattr(self, name)[index] for name in _ELEMENT_ARRAYS},
        )

    def select(self, mask: NDArray[np.bool_]) -> FrameElements:
        """The elements where `mask` is true, frames kept."""
        return self.take(np.nonzero(mask)[0], np.bincount(self.frame_index()[mask], minlength=self.num_frames))

    @staticmethod
    def concatenate_frames(parts: list[FrameElements]) -> FrameElements:
        """Frames of `parts` one after the other."""
        offsets = [np.zeros(1, np.int64)]
        total = 0
        for p in parts:
            offsets.append(p.frame_offsets[1:] + total)
            total += len(p)
        return FrameElements(
            frame_offsets=np.concatenate(offsets),
            **{name: np.concatenate([getattr(p, name) for p in parts]) for name in _ELEMENT_ARRAYS},
        )


def one_hot(change: NDArray[np.integer]) -> NDArray[np.float32]:
    """`(N, len(DETECTED))` float32 0/1 probabilities of `(N,)` `Change` labels (UNCHANGED: a row of zeros)."""
    return (np.asarray(change)[:, None] == np.asarray([int(c) for c in DETECTED])[None, :]).astype(np.float32)


def probabilities(n: int, **p: NDArray | float) -> NDArray[np.float32]:
    """`(n, len(DETECTED))` float32 change probabilities: the columns named by `prob_field` (`p_insert=...`), 0 else."""
    out = np.zeros((n, len(DETECTED)), np.float32)
    for name, values in p.items():
        out[:, PROB_FIELDS.index(name)] = values
    return out


def passthrough(prior: FrameElements) -> FrameElements:
    """Elements as a prediction that judges nothing: score 1, no change flagged (the pass-through baseline of
    `exelmap.eval.baselines`, and the prior elements a network did not see)."""
    n = len(prior)
    return replace(prior, score=np.ones(n, np.float32), p_change=probabilities(n), changed_sides=np.zeros(n, np.int8))


def merge_frames(a: FrameElements, b: FrameElements) -> FrameElements:
    """Per frame, the elements of `a` followed by those of `b` (same frames)."""
    frame = np.concatenate([a.frame_index(), b.frame_index()])
    both = FrameElements.concatenate_frames([a, b])
    return both.take(np.argsort(frame, kind="stable"), np.bincount(frame, minlength=a.num_frames))


def outlines(points: NDArray[np.float64]) -> NDArray[np.object_]:
    """Element polygons (left boundary + reversed right boundary) from `(N, 3, P, 3)` polylines, made valid."""
    rings = np.concatenate([points[:, 1, :, :2], points[:, 2, ::-1, :2], points[:, 1, :1, :2]], axis=1)
    if len(rings) == 0:
        return np.zeros(0, dtype=object)
    polygons = shapely.polygons(rings)
    invalid = ~shapely.is_valid(polygons)  # make_valid only where needed: it is the costly part
    polygons[invalid] = shapely.make_valid(polygons[invalid])
    return polygons


def _first(mask: NDArray[np.bool_]) -> int:
    return int(np.argmax(mask))


def _values(struct: pa.StructArray, name: str, where: str, integer: bool) -> NDArray:
    """A numeric element field as numpy in its own dtype, refused if it has nulls or a non-numeric type."""
    column = struct.field(name)
    ok = pa.types.is_integer(column.type) or (not integer and pa.types.is_floating(column.type))
    if not ok:
        expected = "an integer" if integer else "a number"
        raise DataError(f"is {column.type}, expected {expected}", path=where, field=f"elements.{name}")
    if column.null_count:
        bad = _first(column.is_null().to_numpy(zero_copy_only=False))
        raise DataError(f"null value (element {bad}, flat index)", path=where, field=f"elements.{name}")
    return column.to_numpy(zero_copy_only=False)


def _polylines(struct: pa.StructArray, name: str, width: int, where: str) -> NDArray[np.float64]:
    column = struct.field(name)
    field = f"elements.{name}"
    if not isinstance(column.type, pa.ListType | pa.FixedSizeListType | pa.LargeListType):
        raise DataError(f"is {column.type}, expected a list of {width} floats", path=where, field=field)
    if not (pa.types.is_floating(column.type.value_type) or pa.types.is_integer(column.type.value_type)):
        raise DataError(f"is {column.type}, expected a list of {width} floats", path=where, field=field)
    if column.null_count:
        bad = _first(column.is_null().to_numpy(zero_copy_only=False))
        raise DataError(f"null polyline (element {bad}, flat index)", path=where, field=field)
    if isinstance(column.type, pa.FixedSizeListType):
        if column.type.list_size != width:
            raise DataError(
                f"has {column.type.list_size} values per element, expected {width}", path=where, field=field
            )
    else:
        lengths = np.diff(column.offsets.to_numpy())
        if np.any(lengths != width):
            bad = _first(lengths != width)
            raise DataError(
                f"element {bad} (flat index) has {lengths[bad]} values, expected {width}", path=where, field=field
            )
    values = column.flatten()
    if values.null_count:
        bad = _first(values.is_null().to_numpy(zero_copy_only=False)) // width
        raise DataError(f"null coordinate (element {bad}, flat index)", path=where, field=field)
    return values.to_numpy(zero_copy_only=False).astype(np.float64).reshape(-1, width // 3, 3)


def _refuse(bad: NDArray[np.bool_], values: NDArray, problem: str, where: str, field: str) -> None:
    """Raise for the first element where `bad` holds: its value, `problem`, its flat index."""
    if bad.any():
        i = _first(bad)
        raise DataError(
            f"value {values[i].item()!r} {problem} (element {i}, flat index)", path=where, field=f"elements.{field}"
        )


def _in_range(values: NDArray, allowed: tuple[int, ...], where: str, field: str) -> None:
    """Refuse values outside `allowed`, checked in the column's own dtype (before any narrowing cast)."""
    _refuse(~np.isin(values, allowed), values, f"not one of {', '.join(map(str, allowed))}", where, field)


def element_ids(elements: pa.ListArray | pa.ChunkedArray, where: str) -> NDArray[np.int64]:
    """`(N,)` the `element_id` of every element of a `list<element struct>` column (pairs' prior / target), frame
    after frame, as `frame_elements_from_lists` flattens them; refused if nulls or not integers (`where`: the file)."""
    elements = elements.combine_chunks() if isinstance(elements, pa.ChunkedArray) else elements
    return _values(elements.flatten(), "element_id", where, integer=True).astype(np.int64)


def frame_elements_from_lists(elements: pa.ListArray, num_points: int, where: str, truth: bool) -> FrameElements:
    """Flatten a `list<element struct>` column into `FrameElements`, validating raw values before any cast.

    Args:
        elements: one list of element structs per frame (prediction structs, or pairs' prior / target structs).
        num_points: points per polyline.
        where: file name for messages.
        truth: the structs are ground truth (no score; `change` gives the labels, `changed_sides` the sides).

    Raises:
        DataError: a column of another type, a null frame, element or value, more than `MAX_ELEMENTS_PER_FRAME`
            elements in a frame, polylines of the wrong length, or a kind / boundary type out of range.
    """
    elements = elements.combine_chunks() if isinstance(elements, pa.ChunkedArray) else elements
    if not isinstance(elements.type, pa.ListType | pa.LargeListType) or not pa.types.is_struct(
        elements.type.value_type
    ):
        raise DataError(f"is {elements.type}, expected a list of element structs", path=where, field="elements")
    if elements.null_count:
        raise DataError(
            f"null element list (row {_first(elements.is_null().to_numpy(zero_copy_only=False))})",
            path=where,
            field="elements",
        )
    offsets = elements.offsets.to_numpy().astype(np.int64)
    offsets = offsets - offsets[0]
    sizes = np.diff(offsets)
    if len(sizes) and sizes.max() > MAX_ELEMENTS_PER_FRAME:
        raise DataError(
            f"row {_first(sizes > MAX_ELEMENTS_PER_FRAME)} has {sizes.max()} elements, at most "
            f"{MAX_ELEMENTS_PER_FRAME} per frame are accepted",
            path=where,
            field="elements",
        )
    struct = elements.flatten()
    if struct.null_count:
        bad = _first(struct.is_null().to_numpy(zero_copy_only=False))
        raise DataError(f"null element (element {bad}, flat index)", path=where, field="elements")
    width = 3 * num_points
    points = np.stack([_polylines(struct, n, width, where) for n in ("centerline", "left", "right")], axis=1)
    kind = _values(struct, "kind", where, integer=True)
    _in_range(kind, (LANE, PED_CROSSING), where, "kind")
    types = {}
    for name in ("left_type", "right_type"):
        types[name] = _values(struct, name, where, integer=True)
        _in_range(types[name], BOUNDARY_TYPES, where, name)
    n = len(struct)
    names = struct.type.names
    sides = np.zeros(n, np.int8)
    if truth:
        change = _values(struct, "change", where, integer=True) if "change" in names else np.zeros(n, int)
        _in_range(change, CHANGE_VALUES, where, "change")
        if "changed_sides" in names:
            raw = _values(struct, "changed_sides", where, integer=True)
            _in_range(raw, (0, LEFT_SIDE, RIGHT_SIDE, LEFT_SIDE | RIGHT_SIDE), where, "changed_sides")
            _refuse(
                (raw != 0) != (change == Change.MARKING), raw, "disagrees with the change label", where, "changed_sides"
            )
            sides = raw.astype(np.int8)
        score, p_change = np.ones(n, np.float32), one_hot(change)
    else:
        score = _values(struct, "score", where, integer=False).astype(np.float64)
        columns = [_values(struct, k, where, integer=False).astype(np.float64) for k in PROB_FIELDS]
        for name, values in zip(("score", *PROB_FIELDS), (score, *columns), strict=True):
            bad = ~np.isfinite(values) | (values < 0) | (values > 1)
            _refuse(bad, values, "is not a probability in [0, 1]", where, name)
        score = score.astype(np.float32)
        p_change = np.stack(columns, axis=1).astype(np.float32).reshape(n, len(PROB_FIELDS))
    return FrameElements(
        frame_offsets=offsets,
        kind=kind.astype(np.int8),
        points=points,
        left_type=types["left_type"].astype(np.int8),
        right_type=types["right_type"].astype(np.int8),
        score=score,
        p_change=p_change,
        changed_sides=sides,
    )


@dataclass(frozen=True)
class Predictions:
    """Predictions aligned to a list of frames.

    Args:
        elements: the predicted elements of every frame, in the order of the frames asked for.
        missing: `(log_id, timestamp_ns)` of frames without a prediction row (they get no elements).
    """

    elements: FrameElements
    missing: list[tuple[str, int]]


def read_predictions(
    path: Path,
    frames: list[tuple[str, int]],
    num_points: int = 10,
    ignore_unknown: bool = False,
    log_digests: Mapping[str, str] | None = None,
) -> Predictions:
    """Read `predictions.parquet` and align it to `frames` (`(log_id, timestamp_ns)` pairs, in order).

    With `ignore_unknown`, rows for other frames are skipped (e.g. to show one log of a larger file). With
    `log_digests` (`PairsDataset.log_digests` of the pairs that `frames` come from), a file stamped with the pairs
    it was predicted from (`PAIRS_KEY`) is refused if any of its logs was predicted from other pairs, or from
    this log before it was made again: the same frames with another prior or target. A file without the stamp
    (from another tool) is read as it is.

    Raises:
        DataError: unreadable file, missing columns, predictions for frames not in `frames`, duplicate frames,
            predictions from other pairs, polylines of the wrong length, non-finite coordinates or scores,
            probabilities outside [0, 1], unknown kinds or boundary types — each naming the file, the frame and
            the field.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError("no such predictions file", path=path)
    table = read_parquet(path)
    for name, check in (("log_id", pa.types.is_string), ("timestamp_ns", pa.types.is_integer), ("elements", None)):
        if name not in table.column_names:
            raise DataError("missing column", path=path, field=name)
        if check is not None and not check(table.schema.field(name).type):
            raise DataError(f"is {table.schema.field(name).type}", path=path, field=name)
        if table[name].null_count:
            raise DataError("null value", path=path, field=name)
    elements_type = table.schema.field("elements").type
    if not isinstance(elements_type, pa.ListType | pa.LargeListType) or not pa.types.is_struct(
        elements_type.value_type
    ):
        raise DataError(f"is {elements_type}, expected a list of element structs", path=path, field="elements")
    for name in PREDICTION_FIELDS:
        if name not in elements_type.value_type.names:
            raise DataError("missing element field", path=path, field=f"elements.{name}")
    keys = list(zip(table["log_id"].to_pylist(), table["timestamp_ns"].to_pylist(), strict=True))
    if len(set(keys)) != len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        raise DataError(f"frame {dup[0]} @ {dup[1]} appears more than once", path=path)
    wanted = {k: i for i, k in enumerate(frames)}
    if ignore_unknown:
        rows = [i for i, k in enumerate(keys) if k in wanted]
        table, keys = table.take(rows), [keys[i] for i in rows]
    unknown = [k for k in keys if k not in wanted]
    if unknown:
        raise DataError(
            f"{len(unknown)} prediction rows for frames not in the pairs, e.g. log {unknown[0][0]} "
            f"timestamp {unknown[0][1]}",
            path=path,
        )
    if log_digests is not None:
        _check_pairs(path, table.schema.metadata, {log_id for log_id, _ in keys}, log_digests)
    read = frame_elements_from_lists(table["elements"], num_points, str(path), truth=False)
    row_of_element = read.frame_index()
    _check_values(read, row_of_element, keys, path)
    # Reorder rows to the frames' order; frames without a row get no elements.
    position = np.array([wanted[k] for k in keys], dtype=np.int64)
    counts = np.zeros(len(frames), dtype=np.int64)
    counts[position] = np.diff(read.frame_offsets)
    aligned = read.take(np.argsort(position[row_of_element], kind="stable"), counts)
    present = set(keys)
    return Predictions(elements=aligned, missing=[k for k in frames if k not in present])


def _check_pairs(
    path: Path, metadata: Mapping[bytes, bytes] | None, logs: set[str], log_digests: Mapping[str, str]
) -> None:
    raw = (metadata or {}).get(PAIRS_KEY.encode())
    if raw is None:
        return
    try:
        stamped = json.loads(raw)
        if not isinstance(stamped, dict):
            raise ValueError
    except ValueError:
        raise DataError("is not a JSON object of log ids and digests", path=path, field=PAIRS_KEY) from None
    for log_id in sorted(logs):
        if stamped.get(log_id) != log_digests.get(log_id):
            raise DataError(
                f"log {log_id} was predicted from other pairs, or from this log before its pairs were made again "
                "(its prior, target or stale map differ): predict again on these pairs",
                path=path,
                field=PAIRS_KEY,
            )


def _check_values(e: FrameElements, row: NDArray[np.int64], keys: list[tuple[str, int]], path: Path) -> None:
    def fail(mask: NDArray[np.bool_], field: str, problem: str) -> None:
        i = int(np.argmax(mask))
        first = e.frame_offsets[row[i]]
        log_id, ts = keys[row[i]]
        raise DataError(
            f"{problem} (log {log_id}, timestamp {ts}, element {i - first})", path=path, field=f"elements.{field}"
        )

    for k, name in enumerate(("centerline", "left", "right")):
        bad = ~np.isfinite(e.points[:, k]).all(axis=(1, 2))
        if bad.any():
            fail(bad, name, "non-finite coordinate")
        far = np.abs(e.points[:, k]).max(axis=(1, 2)) > MAX_EGO_DISTANCE_M
        if far.any():
            fail(
                far,
                name,
                f"coordinate more than {MAX_EGO_DISTANCE_M:g} m from the ego: predictions are in the ego frame "
                "(x forward, y left), not the city frame",
            )


PREDICTIONS_KIND = "predictions"
PAIRS_KEY = "exelmap.pairs"  # metadata: JSON {log_id: the digest of the pairs' log predicted from}


def check_predictions_out(out: Path, inputs: list[Path]) -> None:
    """Refuse a predictions output that is a folder, an input or inside one, or an existing file not of this kind."""
    out = Path(out)
    meta = read_shard_metadata(out) if out.is_file() else None
    check_output_file(out, inputs, is_ours=meta is not None and meta.get("kind") == PREDICTIONS_KIND)


def write_predictions(
    path: Path,
    frames: list[tuple[str, int]],
    elements: FrameElements,
    metadata: dict[str, str] | None = None,
    log_digests: Mapping[str, str] | None = None,
) -> None:
    """Write `elements` (aligned to `frames`) as `predictions.parquet`, atomically, stamped with the
    `log_digests` of the pairs the frames come from (`PairsDataset.log_digests`; `read_predictions` checks them)."""

    num_points = elements.points.shape[2]
    width = 3 * num_points

    def fixed(values: NDArray) -> pa.Array:
        return pa.FixedSizeListArray.from_arrays(pa.array(values.astype(np.float32).reshape(-1), pa.float32()), width)

    schema = predictions_schema(num_points)
    struct = pa.StructArray.from_arrays(
        [
            pa.array(elements.kind, pa.int8()),
            fixed(elements.points[:, 0]),
            fixed(elements.points[:, 1]),
            fixed(elements.points[:, 2]),
            pa.array(elements.left_type, pa.int8()),
            pa.array(elements.right_type, pa.int8()),
            pa.array(elements.score, pa.float32()),
            *(pa.array(elements.p_change[:, k], pa.float32()) for k in range(len(PROB_FIELDS))),
        ],
        fields=list(schema.field("elements").type.value_type),
    )
    table = pa.Table.from_arrays(
        [
            pa.array([f[0] for f in frames], pa.string()),
            pa.array([f[1] for f in frames], pa.int64()),
            pa.ListArray.from_arrays(pa.array(elements.frame_offsets.astype(np.int32)), struct),
        ],
        schema=schema,
    )
    meta = {"exelmap.kind": PREDICTIONS_KIND, **(metadata or {})}
    if log_digests is not None:
        meta[PAIRS_KEY] = pairs_stamp(log_digests, {log_id for log_id, _ in frames})
    write_parquet_atomic(table, Path(path), meta)


def pairs_stamp(log_digests: Mapping[str, str], logs: set[str]) -> str:
    """The `PAIRS_KEY` metadata value for predictions of `logs`."""
    return json.dumps({log_id: log_digests[log_id] for log_id in sorted(logs)})
