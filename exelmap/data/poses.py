"""Ego poses and frame sampling.

Poses come from `city_SE3_egovehicle.feather` (AV2: about 170 Hz): `city_SE3_ego` maps ego-frame points into the
city frame. Frames are sampled at a fixed rate on a source clock (camera or pose timestamps).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
from av2.geometry.geometry import quat_to_mat
from numpy.typing import NDArray
from pyarrow import feather
from scipy.spatial.transform import Rotation, Slerp

from exelmap.errors import DataError

POSE_FILE = "city_SE3_egovehicle.feather"
_POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")


def read_poses(log_dir: Path) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Read a log's ego poses.

    Returns:
        `(N,)` int64 timestamps (ns, strictly increasing) and `(N, 4, 4)` float64 `city_SE3_ego`.

    Raises:
        DataError: missing file or column, non-finite values, bad quaternions, duplicate timestamps.
    """
    path = Path(log_dir) / POSE_FILE
    if not path.is_file():
        raise DataError("missing ego poses", path=path)
    try:
        table = feather.read_table(path)
    except Exception as e:  # pyarrow raises several types for a corrupt file
        raise DataError(f"cannot read feather: {e}", path=path) from None
    for column in _POSE_COLUMNS:
        if column not in table.column_names:
            raise DataError("missing column", path=path, field=column)
    if table.num_rows == 0:
        raise DataError("no poses", path=path)
    try:
        columns = {
            c: table[c].to_numpy().astype(np.float64 if c != "timestamp_ns" else np.int64) for c in _POSE_COLUMNS
        }
    except (pa.ArrowException, ValueError, TypeError) as e:
        raise DataError(f"not numeric or has nulls: {e}", path=path) from None
    for column, values in columns.items():
        if column != "timestamp_ns" and not np.isfinite(values).all():
            row = int(np.argmin(np.isfinite(values)))
            raise DataError(f"non-finite value in row {row}", path=path, field=column)
    timestamps = columns["timestamp_ns"]
    quat_wxyz = np.stack([columns[c] for c in ("qw", "qx", "qy", "qz")], axis=1)
    t_xyz = np.stack([columns[c] for c in ("tx_m", "ty_m", "tz_m")], axis=1)
    norms = np.linalg.norm(quat_wxyz, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-3):
        row = int(np.argmax(np.abs(norms - 1.0)))
        raise DataError(f"quaternion of norm {norms[row]:.4f} in row {row}", path=path, field="qw,qx,qy,qz")
    order = np.argsort(timestamps, kind="stable")
    timestamps, quat_wxyz, t_xyz = timestamps[order], quat_wxyz[order], t_xyz[order]
    if np.any(np.diff(timestamps) == 0):
        raise DataError("duplicate timestamps", path=path, field="timestamp_ns")
    city_SE3_ego = np.tile(np.eye(4), (len(timestamps), 1, 1))
    city_SE3_ego[:, :3, :3] = quat_to_mat(quat_wxyz / norms[order, None])
    city_SE3_ego[:, :3, 3] = t_xyz
    return timestamps, city_SE3_ego


def interpolate_poses(
    timestamps: NDArray[np.int64], city_SE3_ego: NDArray[np.float64], query_ns: NDArray[np.int64]
) -> NDArray[np.float64]:
    """`(Q, 4, 4)` poses at `query_ns` (clamped to the pose range): linear in translation, slerp in rotation."""
    query = np.clip(query_ns, timestamps[0], timestamps[-1])
    out = np.tile(np.eye(4), (len(query), 1, 1))
    if len(timestamps) == 1:
        out[:] = city_SE3_ego[0]
        return out
    times = (timestamps - timestamps[0]).astype(np.float64)
    q = (query - timestamps[0]).astype(np.float64)
    out[:, :3, :3] = Slerp(times, Rotation.from_matrix(city_SE3_ego[:, :3, :3]))(q).as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(q, times, city_SE3_ego[:, k, 3])
    return out


def sample_timestamps(source_ns: NDArray[np.int64], rate_hz: float) -> NDArray[np.int64]:
    """Sample a sorted clock at `rate_hz`: the source timestamp nearest to each `t0 + k / rate_hz` up to the end.

    A log of duration D seconds gives `floor(D * rate_hz) + 1` frames when the source runs faster than the rate
    (fewer, without repeats, when it runs slower).
    """
    if rate_hz <= 0:
        raise ValueError(f"rate must be positive, got {rate_hz}")
    source_ns = np.asarray(source_ns, dtype=np.int64)
    if len(source_ns) <= 1:
        return source_ns.copy()
    period_ns = 1e9 / rate_hz
    num = int(np.floor((source_ns[-1] - source_ns[0]) / period_ns + 1e-9)) + 1
    targets = source_ns[0] + np.round(np.arange(num) * period_ns).astype(np.int64)
    return source_ns[np.unique(nearest_index(source_ns, targets))]


def nearest_index(sorted_ns: NDArray[np.int64], query_ns: NDArray[np.int64]) -> NDArray[np.int64]:
    """Index of the nearest entry of a non-empty sorted clock for each query timestamp (ties go to the earlier)."""
    if len(sorted_ns) == 1:
        return np.zeros(len(query_ns), dtype=np.int64)
    right = np.clip(np.searchsorted(sorted_ns, query_ns), 1, len(sorted_ns) - 1)
    left = right - 1
    return np.where(query_ns - sorted_ns[left] <= sorted_ns[right] - query_ns, left, right)
