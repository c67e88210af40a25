"""Vectorised polyline operations on ragged batches.

A ragged batch of polylines is one `(V, 3)` point array plus `(P + 1,)` int64 offsets: polyline `p` is
`points[offsets[p]:offsets[p + 1]]`, with at least 2 vertices. Every function here works on a whole batch with
numpy array operations, with no Python loop over polylines or points.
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


def offsets_from_counts(counts: IntArray) -> IntArray:
    """`(P + 1,)` offsets of groups of the given sizes."""
    return np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]).astype(np.int64)


def owners(offsets: IntArray) -> IntArray:
    """`(V,)` index of the polyline each vertex belongs to."""
    return np.repeat(np.arange(len(offsets) - 1, dtype=np.int64), np.diff(offsets))


def arc_params(points: FloatArray, offsets: IntArray, normalized: bool = False) -> FloatArray:
    """`(V,)` cumulative 2D arc length of each vertex from its polyline's start.

    With `normalized`, divided by the polyline's length (0 ... 1); a polyline of zero 2D length then gets evenly
    spaced parameters.
    """
    seg = np.hypot(*(points[1:, :2] - points[:-1, :2]).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    starts, ends = offsets[:-1], offsets[1:] - 1
    params = cum - np.repeat(cum[starts], np.diff(offsets))
    if not normalized:
        return params
    length = np.repeat(cum[ends] - cum[starts], np.diff(offsets))
    rank = np.arange(len(points)) - np.repeat(starts, np.diff(offsets))
    even = rank / np.repeat(np.maximum(ends - starts, 1), np.diff(offsets))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(length > 0, params / length, even)


def arc_length_2d(points: FloatArray, offsets: IntArray) -> FloatArray:
    """`(P,)` 2D length of each polyline."""
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*(points[1:, :2] - points[:-1, :2]).T))])
    return cum[offsets[1:] - 1] - cum[offsets[:-1]]


def interp_ragged(
    points: FloatArray, offsets: IntArray, params: FloatArray, owner: IntArray, query: FloatArray
) -> FloatArray:
    """Points of polyline `owner[q]` at parameter `query[q]`, linearly interpolated.

    Args:
        points: `(V, 3)` vertices of a ragged batch.
        offsets: `(P + 1,)` offsets.
        params: `(V,)` parameter of each vertex, non-decreasing within each polyline, in `[0, span]`.
        owner: `(...)` polyline of each query.
        query: `(...)` parameter of each query (clamped to the polyline's range).

    Returns:
        `(..., 3)` interpolated points.
    """
    span = float(params.max(initial=0.0)) + 1.0
    key = owners(offsets) * span + params  # strictly separates polylines, non-decreasing overall
    starts, ends = offsets[:-1][owner], offsets[1:][owner]
    idx = np.searchsorted(key, owner * span + query, side="right") - 1
    idx = np.clip(idx, starts, ends - 2)
    p0, p1 = params.take(idx), params.take(idx + 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(p1 > p0, (query - p0) / (p1 - p0), 0.0)
    frac = np.clip(frac, 0.0, 1.0)[..., None]
    a = points.take(idx, axis=0)  # np.take gathers rows several times faster than fancy indexing
    return a + frac * (points.take(idx + 1, axis=0) - a)


def resample_polylines(points: FloatArray, offsets: IntArray, num_points: int) -> FloatArray:
    """Resample every polyline at `num_points` points of equal 2D arc length (z interpolated along).

    Returns:
        `(P, num_points, 3)`; first and last points are the polyline's end points.
    """
    num = len(offsets) - 1
    if num == 0:
        return np.zeros((0, num_points, points.shape[1]))
    params = arc_params(points, offsets)
    length = params[offsets[1:] - 1]
    query = length[:, None] * np.linspace(0.0, 1.0, num_points)[None, :]
    owner = np.broadcast_to(np.arange(num)[:, None], query.shape)
    out = interp_ragged(points, offsets, params, owner, query)
    out[:, 0] = points[offsets[:-1]]
    out[:, -1] = points[offsets[1:] - 1]
    return out


def clip_segments_to_box(a: FloatArray, b: FloatArray, half_x: float, half_y: float) -> tuple[FloatArray, FloatArray]:
    """Liang–Barsky: the parameter interval of each segment `a + t (b - a)`, `0 ≤ t ≤ 1`, inside the box
    `|x| ≤ half_x, |y| ≤ half_y`.

    Args:
        a, b: `(..., 2+)` segment end points (only x and y are used).

    Returns:
        `t0, t1` of shape `(...)`: the segment is inside for `t0 ≤ t ≤ t1`; empty where `t0 ≥ t1`.
    """
    t0 = np.zeros(a.shape[:-1])
    t1 = np.ones(a.shape[:-1])
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for axis, half in ((0, half_x), (1, half_y)):
            d = b[..., axis] - a[..., axis]
            # Parameters where the segment's line meets the two edges. A segment parallel to the edges is inside
            # for all t (-inf, inf) or for none (inf, inf).
            parallel = d == 0
            inside = np.abs(a[..., axis]) <= half
            ta = np.where(parallel, np.where(inside, -np.inf, np.inf), (-half - a[..., axis]) / d)
            tb = np.where(parallel, np.inf, (half - a[..., axis]) / d)
            t0 = np.maximum(t0, np.minimum(ta, tb))
            t1 = np.minimum(t1, np.maximum(ta, tb))
    return t0, t1
