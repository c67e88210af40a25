"""The on-disk contract: the Arrow schema of every table exelmap writes (prepare's maps and frames, the pairs'
frames and changes, predictions), their metadata, and atomic, checksummed parquet writes and checked reads.

Every shard is a parquet file whose key-value metadata holds `exelmap.schema_version`, `exelmap.config_hash`,
`exelmap.version` and `exelmap.counts` (JSON). `docs/format.md` documents the schemas; this module is their
single definition. Polylines are flat fixed-size lists of `3 * num_points` float32 values (x, y, z per point).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from exelmap import __version__
from exelmap.data.change import DETECTED, PROB_FIELDS, Change
from exelmap.data.elements import MapElements
from exelmap.data.fov import FrameCrops
from exelmap.data.outputs import file_sha256, temporary_path
from exelmap.errors import DataError

SCHEMA_VERSION = "1.3"  # 1.1: page checksums, `exelmap.num_rows`, shard hashes and input fingerprints;
# 1.2: crossings oriented canonically in each frame (`exelmap.data.fov`); 1.3: boundary-type (marking) changes:
# pairs' `target.changed_sides`, `has_marking`, `changes.changed_sides`, predictions' `p_marking`
META_PREFIX = "exelmap."


def polyline_type(num_points: int) -> pa.DataType:
    """A polyline of `num_points` 3D points, flattened to `3 * num_points` float32."""
    return pa.list_(pa.float32(), 3 * num_points)


def shape_fields(num_points: int) -> list[pa.Field]:
    """The fields every element has, map or prediction: kind, the three polylines, the boundary types."""
    points = polyline_type(num_points)
    return [
        pa.field("kind", pa.int8(), nullable=False),
        pa.field("centerline", points, nullable=False),
        pa.field("left", points, nullable=False),
        pa.field("right", points, nullable=False),
        pa.field("left_type", pa.int8(), nullable=False),
        pa.field("right_type", pa.int8(), nullable=False),
    ]


def element_fields(num_points: int) -> list[pa.Field]:
    """Fields of a map element (ego frame in frames shards, city frame in maps shards)."""
    return [
        pa.field("element_id", pa.int64(), nullable=False),
        *shape_fields(num_points),
        pa.field("is_intersection", pa.bool_(), nullable=False),
    ]


CAMERA_TYPE = pa.struct(
    [
        pa.field("name", pa.string(), nullable=False),
        pa.field("image_path", pa.string()),  # relative to the prepare root; null when the log has no images
        pa.field("timestamp_ns", pa.int64()),  # null when the log has no images
        pa.field("width", pa.int32(), nullable=False),
        pa.field("height", pa.int32(), nullable=False),
        pa.field("K", pa.list_(pa.float64(), 9), nullable=False),
        pa.field("distortion", pa.list_(pa.float64(), 3), nullable=False),
        pa.field("ego_SE3_cam", pa.list_(pa.float64(), 16), nullable=False),
    ]
)


def frame_base_fields() -> list[pa.Field]:
    """Fields every frames shard starts with (prepare and synth alike)."""
    return [
        pa.field("log_id", pa.string(), nullable=False),
        pa.field("timestamp_ns", pa.int64(), nullable=False),
        pa.field("city", pa.string()),
        pa.field("city_SE3_ego", pa.list_(pa.float64(), 16), nullable=False),
        pa.field("cameras", pa.list_(CAMERA_TYPE), nullable=False),
    ]


def frames_schema(num_points: int) -> pa.Schema:
    """Schema of `frames/<log_id>.parquet` written by prepare."""
    return pa.schema([*frame_base_fields(), pa.field("elements", pa.list_(pa.struct(element_fields(num_points))))])


def maps_schema(num_points: int) -> pa.Schema:
    """Schema of `maps/<log_id>.parquet`: one row per element, city frame."""
    return pa.schema(
        [
            pa.field("log_id", pa.string(), nullable=False),
            *element_fields(num_points),
            pa.field("lane_type", pa.string()),
            pa.field("source_ids", pa.list_(pa.int64()), nullable=False),
            pa.field("successors", pa.list_(pa.int64()), nullable=False),
            # Full-resolution rung-aligned boundaries (float64, n_rungs * 3): the geometry every crop is cut from.
            pa.field("left_full", pa.list_(pa.float64()), nullable=False),
            pa.field("right_full", pa.list_(pa.float64()), nullable=False),
        ]
    )


def pairs_frames_schema(num_points: int) -> pa.Schema:
    """Schema of `PAIRS/frames/<log_id>.parquet`."""
    element = pa.struct(element_fields(num_points))
    target = pa.struct(
        [
            *element_fields(num_points),
            pa.field("change", pa.int8(), nullable=False),  # a `Change` label
            pa.field("changed_sides", pa.int8(), nullable=False),  # MARKING: LEFT_SIDE | RIGHT_SIDE bits, else 0
        ]
    )
    return pa.schema(
        [
            *frame_base_fields(),
            pa.field("prior", pa.list_(element)),
            pa.field("target", pa.list_(target)),
            *(pa.field(has_change(c), pa.bool_(), nullable=False) for c in DETECTED),
        ]
    )


def has_change(change: Change) -> str:
    """The pairs' frames column saying whether a frame has an element with `change` (`has_insertion`, ...)."""
    return f"has_{change.noun}"


CHANGES_SCHEMA = pa.schema(
    [
        pa.field("log_id", pa.string(), nullable=False),
        pa.field("element_id", pa.int64(), nullable=False),
        pa.field("type", pa.string(), nullable=False),  # `Change.noun` of the change to detect
        pa.field("changed_sides", pa.int8(), nullable=False),  # "marking": LEFT_SIDE | RIGHT_SIDE bits, else 0
        pa.field("kind", pa.int8(), nullable=False),
        # Element outline, city frame: left boundary then reversed right boundary, closed; flattened x, y, z.
        pa.field("polygon", pa.list_(pa.float64()), nullable=False),
        pa.field("source", pa.string(), nullable=False),  # "random", "manual" or "tbv"
        pa.field("frames_visible", pa.int32(), nullable=False),
    ]
)


def predictions_schema(num_points: int = 10) -> pa.Schema:
    """Schema of `predictions.parquet`."""
    element = pa.struct(
        [
            *shape_fields(num_points),
            pa.field("score", pa.float32(), nullable=False),
            *(pa.field(name, pa.float32(), nullable=False) for name in PROB_FIELDS),
        ]
    )
    return pa.schema(
        [
            pa.field("log_id", pa.string(), nullable=False),
            pa.field("timestamp_ns", pa.int64(), nullable=False),
            pa.field("elements", pa.list_(element), nullable=False),
        ]
    )


def _fixed(values: np.ndarray, width: int, dtype: pa.DataType) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(values).reshape(-1), dtype), width)


def _ragged(values: np.ndarray, offsets: np.ndarray, dtype: pa.DataType) -> pa.ListArray:
    return pa.ListArray.from_arrays(pa.array(offsets.astype(np.int32)), pa.array(values, dtype))


def element_struct_array(
    elements: MapElements, crops: FrameCrops, num_points: int, extra: dict[str, pa.Array] | None = None
) -> pa.StructArray:
    """Struct array of the cropped pieces (ego frame), with attributes from `elements` and optional extra fields."""
    idx = crops.element_index
    arrays = [
        pa.array(elements.element_id[idx], pa.int64()),
        pa.array(elements.kind[idx], pa.int8()),
        _fixed(crops.centerline.astype(np.float32), 3 * num_points, pa.float32()),
        _fixed(crops.left.astype(np.float32), 3 * num_points, pa.float32()),
        _fixed(crops.right.astype(np.float32), 3 * num_points, pa.float32()),
        pa.array(elements.left_type[idx], pa.int8()),
        pa.array(elements.right_type[idx], pa.int8()),
        pa.array(elements.is_intersection[idx], pa.bool_()),
    ]
    fields = element_fields(num_points)
    for name, array in (extra or {}).items():
        fields.append(pa.field(name, array.type, nullable=False))
        arrays.append(array)
    return pa.StructArray.from_arrays(arrays, fields=fields)


def camera_list_array(per_frame: list[list[dict[str, Any]]]) -> pa.ListArray:
    """`cameras` column from per-frame lists of camera dicts (keys as `CAMERA_TYPE`)."""
    return pa.array(per_frame, type=pa.list_(CAMERA_TYPE))


def frame_base_arrays(
    log_id: str, timestamps_ns: np.ndarray, city: str | None, city_SE3_ego: np.ndarray, cameras: pa.ListArray
) -> list[pa.Array]:
    """Arrays for `frame_base_fields`."""
    n = len(timestamps_ns)
    return [
        pa.array([log_id] * n, pa.string()),
        pa.array(timestamps_ns, pa.int64()),
        pa.array([city] * n, pa.string()),
        _fixed(city_SE3_ego.reshape(n, 16), 16, pa.float64()),
        cameras,
    ]


def list_per_frame(values: pa.Array, frame_offsets: np.ndarray) -> pa.ListArray:
    """Group a flat array into one list per frame."""
    return pa.ListArray.from_arrays(pa.array(frame_offsets.astype(np.int32)), values)


def maps_table(log_id: str, elements: MapElements, num_points: int) -> pa.Table:
    """The `maps/` table of one log."""
    center, left, right = elements.fixed_polylines(num_points)
    n = len(elements)
    width = 3 * num_points
    full_offsets = elements.offsets * 3
    columns = [
        pa.array([log_id] * n, pa.string()),
        pa.array(elements.element_id, pa.int64()),
        pa.array(elements.kind, pa.int8()),
        _fixed(center.astype(np.float32), width, pa.float32()),
        _fixed(left.astype(np.float32), width, pa.float32()),
        _fixed(right.astype(np.float32), width, pa.float32()),
        pa.array(elements.left_type, pa.int8()),
        pa.array(elements.right_type, pa.int8()),
        pa.array(elements.is_intersection, pa.bool_()),
        pa.array(list(elements.lane_type), pa.string()),
        pa.array(elements.source_ids, pa.list_(pa.int64())),
        pa.array(elements.successors, pa.list_(pa.int64())),
        _ragged(elements.left.reshape(-1), full_offsets, pa.float64()),
        _ragged(elements.right.reshape(-1), full_offsets, pa.float64()),
    ]
    return pa.Table.from_arrays(columns, schema=maps_schema(num_points))


def map_elements_from_table(table: pa.Table) -> MapElements:
    """Rebuild `MapElements` (full resolution) from a `maps/` table."""

    def full(column: str) -> np.ndarray:
        return table[column].combine_chunks().flatten().to_numpy(zero_copy_only=False).reshape(-1, 3)

    left_full = table["left_full"].combine_chunks()
    counts = np.diff(left_full.offsets.to_numpy()) // 3
    return MapElements(
        element_id=table["element_id"].to_numpy().astype(np.int64),
        kind=table["kind"].to_numpy().astype(np.int8),
        left_type=table["left_type"].to_numpy().astype(np.int8),
        right_type=table["right_type"].to_numpy().astype(np.int8),
        is_intersection=table["is_intersection"].to_numpy().astype(bool),
        lane_type=np.asarray(table["lane_type"].to_pylist(), dtype=object),
        source_ids=table["source_ids"].to_pylist(),
        successors=table["successors"].to_pylist(),
        offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        left=full("left_full"),
        right=full("right_full"),
    )


def shard_metadata(config_hash: str, counts: dict[str, int]) -> dict[str, str]:
    """Key-value metadata stamped on every shard."""
    return {
        f"{META_PREFIX}schema_version": SCHEMA_VERSION,
        f"{META_PREFIX}config_hash": config_hash,
        f"{META_PREFIX}version": __version__,
        f"{META_PREFIX}counts": json.dumps(counts, sort_keys=True),
    }


def read_shard_metadata(path: Path) -> dict[str, Any] | None:
    """The exelmap metadata of a parquet shard (counts decoded), or None if it is missing or unreadable."""
    try:
        raw = pq.read_schema(path).metadata or {}
        meta = {
            k.decode()[len(META_PREFIX) :]: v.decode() for k, v in raw.items() if k.decode().startswith(META_PREFIX)
        }
        if "counts" in meta:
            meta["counts"] = json.loads(meta["counts"])
    except (OSError, pa.ArrowException, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return meta


def read_parquet(
    path: Path, columns: list[str] | None = None, log_id: str | None = None, check_rows: bool = False
) -> pa.Table:
    """Read a parquet file, verifying its page checksums (where it has them).

    Args:
        check_rows: also compare the row count with the `exelmap.num_rows` recorded at writing (for shards, which
            nobody else rewrites; a table filtered by other tools may keep the metadata of its source).

    Raises:
        DataError: unreadable or corrupted file (a failed page checksum, a row count that differs from the one
            recorded at writing), naming the file.
    """
    try:
        table = pq.read_table(path, columns=columns, page_checksum_verification=True)
        raw = table.schema.metadata or {}
    except (OSError, pa.ArrowException) as e:
        message = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise DataError(f"unreadable or corrupted parquet file: {message}", log_id=log_id, path=path) from None
    recorded = raw.get(f"{META_PREFIX}num_rows".encode())
    if check_rows and recorded != str(table.num_rows).encode():
        raise DataError(
            f"{table.num_rows} rows, {recorded.decode(errors='replace') if recorded else 'none'} recorded when it was "
            "written: the file was changed or corrupted",
            log_id=log_id,
            path=path,
            field="exelmap.num_rows",
        )
    return table


def write_parquet_atomic(table: pa.Table, path: Path, metadata: dict[str, str]) -> str:
    """Write `table` to `path` through a temporary file in the same folder and an atomic rename.

    Pages carry CRC checksums (verified by `read_parquet`) and the metadata records the row count.

    Returns:
        The SHA-256 of the file written (hex), for the manifest.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    metadata = {**metadata, f"{META_PREFIX}num_rows": str(table.num_rows)}
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), **metadata})
    try:
        # Dictionary encoding only for the repeated strings: on float geometry it costs time and space.
        pq.write_table(
            table,
            tmp,
            compression="zstd",
            use_dictionary=["log_id", "city", "lane_type"],
            write_page_checksum=True,
        )
        digest = file_sha256(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return digest


def write_text_atomic(text: str, path: Path) -> None:
    """Write UTF-8 text through a temporary file and an atomic rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_json_atomic(obj: Any, path: Path) -> None:
    """Write JSON through a temporary file and an atomic rename."""
    write_text_atomic(json.dumps(obj, indent=2, sort_keys=False) + "\n", path)
