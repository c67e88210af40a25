"""Vectorised polyline operations on ragged batches.

A ragged batch of polylines is one `(V, 3)` point array plus `(P + 1,)` int64 offsets: polyline `p` is
`points[offsets[p]:offsets[p + 1]]`. Every function here works on a whole batch with numpy array operations,
with no Python loop over polylines or points.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def ragged_indices(starts: IntArray, counts: IntArray) -> IntArray:
    """Concatenate `arange(starts[i], starts[i] + counts[i])` over all i, without a Python loop."""
    counts = np.asarray(counts, dtype=np.int64)
    first = np.cumsum(counts) - counts  # position of each group's first index in the output
    return np.arange(int(counts.sum()), dtype=np.int64) + np.repeat(np.asarray(starts, dtype=np.int64) - first, counts)


def arc_length_2d(points: FloatArray, offsets: IntArray) -> FloatArray:
    """Return the `(P,)` 2D length of each polyline of a ragged batch."""
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*(points[1:, :2] - points[:-1, :2]).T))])
    return cum[offsets[1:] - 1] - cum[offsets[:-1]]


def resample_polylines(points: FloatArray, offsets: IntArray, num_points: int) -> FloatArray:
    """Resample every polyline of a ragged batch at `num_points` points of equal 2D arc length.

    z is interpolated linearly along with x and y. The first and last points are kept exactly.

    Args:
        points: `(V, 3)` vertices.
        offsets: `(P + 1,)` offsets; every polyline has at least 2 vertices.
        num_points: points per output polyline.

    Returns:
        `(P, num_points, 3)` resampled polylines.
    """
    starts, ends = offsets[:-1], offsets[1:]
    if len(starts) == 0:
        return np.zeros((0, num_points, points.shape[1]))
    seg = np.hypot(*(points[1:, :2] - points[:-1, :2]).T)
    seg[ends[:-1] - 1] = 0.0  # the step from one polyline's last vertex to the next polyline's first
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s0, s1 = cum[starts], cum[ends - 1]
    targets = s0[:, None] + (s1 - s0)[:, None] * np.linspace(0.0, 1.0, num_points)[None, :]
    idx = np.searchsorted(cum, targets, side="right") - 1
    idx = np.clip(idx, starts[:, None], ends[:, None] - 2)
    denom = cum[idx + 1] - cum[idx]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(denom > 0, (targets - cum[idx]) / denom, 0.0)
    frac = np.clip(frac, 0.0, 1.0)[..., None]
    out = points[idx] + frac * (points[idx + 1] - points[idx])
    out[:, 0] = points[starts]
    out[:, -1] = points[ends - 1]
    return out


def normalized_arc_params(points: FloatArray) -> FloatArray:
    """Return `(N,)` 2D arc length of each vertex of one polyline, divided by its length (0 ... 1).

    A polyline of zero 2D length gets evenly spaced parameters.
    """
    seg = np.hypot(*(points[1:, :2] - points[:-1, :2]).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= 0.0:
        return np.linspace(0.0, 1.0, len(points))
    return cum / cum[-1]


def clip_segments_to_box(a: FloatArray, b: FloatArray, half_x: float, half_y: float) -> tuple[FloatArray, FloatArray]:
    """Liang–Barsky: the parameter interval of each segment `a + t (b - a)` inside `|x| ≤ half_x, |y| ≤ half_y`.

    Args:
        a, b: `(..., 2+)` segment end points (only x and y are used).

    Returns:
        `t0, t1` of shape `(...)`: the segment is inside for `t0 ≤ t ≤ t1`; empty where `t0 > t1`.
    """
    d = b[..., :2] - a[..., :2]
    t0 = np.zeros(d.shape[:-1])
    t1 = np.ones(d.shape[:-1])
    half = (half_x, half_y)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in (0, 1):
            for p, q in ((-d[..., axis], a[..., axis] + half[axis]), (d[..., axis], half[axis] - a[..., axis])):
                r = q / p
                t0 = np.where(p < 0, np.maximum(t0, r), t0)
                t1 = np.where(p > 0, np.minimum(t1, r), t1)
                t1 = np.where((p == 0) & (q < 0), -1.0, t1)  # parallel to this edge and outside it
    return t0, t1
