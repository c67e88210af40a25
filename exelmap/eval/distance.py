"""Element distances of the OpenLane-V2 lane-segment metric (devkit 2.1.0), vectorised over element pairs.

- Chamfer(gt, pred) = (mean over pred points of the distance to the nearest gt point + mean over gt points of
  the distance to the nearest pred point) / 2, in 3D; a gt polyline whose first and last points coincide loses its
  last point (the devkit treats it as a closed ring).
- Discrete Fréchet distance (direction-sensitive), 3D.
- Lane segments: 0.5 · (Fréchet(centerline) + Chamfer(left) + Chamfer(right)) · r, with the relaxation
  r = max(0.5, 1 − 0.005 · min‖gt centerline point‖); a pair whose relaxed centerline Chamfer is ≥ 3.0 gets
  `FAR` (1024, never matched), whatever its full distance.
- Areas (pedestrian crossings): Chamfer on their points, the two edges (`left`, `right`) in a row.

`pair_distances` computes these for every (gt, prediction) pair of the same frame, skipping pairs that a cheap
bounding-box lower bound proves can never be matched (≥ the largest threshold): that changes no AP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FAR = 1024.0
LANE_MASK_M = 3.0
FloatArray = NDArray[np.float64]


def point_distances(a: FloatArray, b: FloatArray) -> FloatArray:
    """`(K, Na, Nb)` Euclidean distances between the points of `(K, Na, 3)` and `(K, Nb, 3)`.

    Computed as `sqrt((dx² + dy²) + dz²)` on coordinate differences, in the order scipy's `cdist` sums, so that
    distances exactly at a threshold stay exact (no |a|² + |b|² − 2ab cancellation).
    """
    d2 = np.zeros((a.shape[0], a.shape[1], b.shape[1]))
    for k in range(3):
        diff = a[:, :, None, k] - b[:, None, :, k]
        d2 += diff * diff
    return np.sqrt(d2)


def _norm(v: FloatArray) -> FloatArray:
    """Euclidean norm over the last axis of size 3, summed in order (x² + y²) + z² (faster than a reduce)."""
    return np.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1] + v[..., 2] * v[..., 2])


def _min_last(d: FloatArray) -> FloatArray:
    """`d.min(axis=2)` for a short last axis, as a running minimum (faster than a strided reduce)."""
    m = d[:, :, 0].copy()
    for j in range(1, d.shape[2]):
        np.minimum(m, d[:, :, j], out=m)
    return m


def _min_middle(d: FloatArray) -> FloatArray:
    """`d.min(axis=1)` as a running minimum."""
    m = d[:, 0, :].copy()
    for i in range(1, d.shape[1]):
        np.minimum(m, d[:, i, :], out=m)
    return m


def chamfer(gt: FloatArray, pred: FloatArray, d: FloatArray | None = None) -> FloatArray:
    """`(K,)` devkit Chamfer distance of `(K, N, 3)` gt and `(K, M, 3)` pred polylines.

    `d` may pass in `point_distances(pred, gt)` when it is already known.
    """
    d = point_distances(pred, gt) if d is None else d  # (K, M, N): cdist(pred, gt)
    closed = np.all(gt[:, 0] == gt[:, -1], axis=-1)  # the devkit drops a closed gt's repeated last point
    if not closed.any():
        return (_min_last(d).mean(axis=1) + _min_middle(d).mean(axis=1)) / 2
    valid = np.ones(gt.shape[:2], dtype=bool)
    valid[closed, -1] = False
    to_gt = np.where(valid[:, None, :], d, np.inf).min(axis=2).mean(axis=1)
    to_pred = (d.min(axis=1) * valid).sum(axis=1) / valid.sum(axis=1)
    return (to_gt + to_pred) / 2


def frechet(gt: FloatArray, pred: FloatArray, c: FloatArray | None = None) -> FloatArray:
    """`(K,)` discrete Fréchet distance of `(K, N, 3)` and `(K, M, 3)` polylines (dynamic programme over K).

    `c` may pass in `point_distances(pred, gt)` when it is already known.
    """
    c = point_distances(pred, gt) if c is None else c  # (K, M, N)
    m, n = c.shape[1:]
    ca = np.empty_like(c)
    ca[:, 0, 0] = c[:, 0, 0]
    for i in range(1, m):
        ca[:, i, 0] = np.maximum(ca[:, i - 1, 0], c[:, i, 0])
    for j in range(1, n):
        ca[:, 0, j] = np.maximum(ca[:, 0, j - 1], c[:, 0, j])
    for i in range(1, m):
        for j in range(1, n):
            best = np.minimum(np.minimum(ca[:, i - 1, j], ca[:, i, j - 1]), ca[:, i - 1, j - 1])
            ca[:, i, j] = np.maximum(best, c[:, i, j])
    return ca[:, m - 1, n - 1]


def relaxation(gt_centerline: FloatArray) -> FloatArray:
    """`(G,)` the devkit's distance relaxation of each gt lane from its `(G, N, 3)` centerline."""
    ego_distance = _norm(gt_centerline).min(axis=1)
    return np.maximum(0.5, 1 - 5e-3 * ego_distance)


def lane_distance(gt: FloatArray, pred: FloatArray, r: FloatArray | None = None) -> FloatArray:
    """`(K,)` relaxed lane-segment distance of `(K, 3, N, 3)` gt and pred (centerline, left, right).

    `r` may pass in the gts' `relaxation` when it is already known.
    """
    r = relaxation(gt[:, 0]) if r is None else r
    d_center = point_distances(pred[:, 0], gt[:, 0])
    center = chamfer(gt[:, 0], pred[:, 0], d_center) * r
    out = np.full(len(gt), FAR)
    keep = center < LANE_MASK_M
    if keep.any():
        g, p = gt[keep], pred[keep]
        fd = frechet(g[:, 0], p[:, 0], d_center[keep])
        out[keep] = 0.5 * (fd + chamfer(g[:, 1], p[:, 1]) + chamfer(g[:, 2], p[:, 2])) * r[keep]
    return out


def area_points(points: FloatArray) -> FloatArray:
    """`(K, 2N, 3)` points of crossings from `(K, 3, N, 3)` polylines: the left then the right edge."""
    return np.concatenate([points[:, 1], points[:, 2]], axis=1)


def area_distance(gt: FloatArray, pred: FloatArray) -> FloatArray:
    """`(K,)` Chamfer distance of crossings given as `(K, 3, N, 3)` polylines."""
    return chamfer(area_points(gt), area_points(pred))


@dataclass(frozen=True)
class PairDistances:
    """Distances of the (gt, prediction) pairs of the same frame that could ever be matched.

    Args:
        frame: `(K,)` frame of each pair.
        gt: `(K,)` index of the gt element (into the gt `FrameElements`).
        pred: `(K,)` index of the predicted element.
        distance: `(K,)` metres (`FAR` for lane pairs the devkit masks).
    """

    frame: NDArray[np.int64]
    gt: NDArray[np.int64]
    pred: NDArray[np.int64]
    distance: FloatArray


def _boxes(points: FloatArray) -> FloatArray:
    """`(K, 2, 3)` axis-aligned bounds (min, max) of `(K, N, 3)` point sets."""
    return np.stack([points.min(axis=1), points.max(axis=1)], axis=1)


def _gap(a: FloatArray, b: FloatArray) -> FloatArray:
    """`(K,)` distance between `(K, 2, 3)` boxes: a lower bound of every point-to-point distance."""
    return _norm(np.maximum(a[:, 0] - b[:, 1], 0) + np.maximum(b[:, 0] - a[:, 1], 0))


def _chamfer_lower_bound(a: FloatArray, box_a: FloatArray, b: FloatArray, box_b: FloatArray) -> FloatArray:
    """`(K,)` lower bound of Chamfer(a, b): each point's distance to the other set's box instead of its points."""

    def to_box(points: FloatArray, box: FloatArray) -> FloatArray:
        return _norm(np.maximum(box[:, None, 0] - points, 0) + np.maximum(points - box[:, None, 1], 0)).mean(axis=1)

    return (to_box(a, box_b) + to_box(b, box_a)) / 2


def pair_distances(
    gt_points: FloatArray,
    gt_frames: NDArray[np.int64],
    pred_points: FloatArray,
    pred_frames: NDArray[np.int64],
    lanes: bool,
    max_threshold: float,
    chunk: int = 200_000,
) -> PairDistances:
    """Distances of all same-frame pairs of one class that a lower bound does not rule out.

    Args:
        gt_points: `(G, 3, N, 3)` gt polylines (centerline, left, right); `gt_frames` `(G,)` their frames (sorted).
        pred_points: `(P, 3, N, 3)` predicted polylines; `pred_frames` `(P,)` their frames (sorted).
        lanes: lane-segment distance (else crossing Chamfer).
        max_threshold: the largest matching threshold; pairs proven farther are left out.
        chunk: pairs examined at a time (bounds memory).
    """
    # What the bounds need, per element: the points that decide (centerline / area points) and their boxes.
    gt_key = gt_points[:, 0] if lanes else area_points(gt_points)
    pred_key = pred_points[:, 0] if lanes else area_points(pred_points)
    gt_box, pred_box = _boxes(gt_key), _boxes(pred_key)
    r = relaxation(gt_points[:, 0]) if lanes else np.ones(len(gt_points))
    limit = LANE_MASK_M if lanes else max_threshold

    num_frames = int(max(gt_frames.max(initial=-1), pred_frames.max(initial=-1))) + 1
    g_start = np.searchsorted(gt_frames, np.arange(num_frames))
    g_count = np.bincount(gt_frames, minlength=num_frames)
    p_start = np.searchsorted(pred_frames, np.arange(num_frames))
    p_count = np.bincount(pred_frames, minlength=num_frames)
    per_frame = g_count * p_count
    frame_ends = np.cumsum(per_frame)
    out: list[tuple[np.ndarray, ...]] = []
    first = 0
    while first < num_frames:
        base = frame_ends[first - 1] if first else 0
        last = max(first + 1, int(np.searchsorted(frame_ends, base + chunk, side="right")))
        frames = np.arange(first, min(last, num_frames))
        counts = per_frame[frames]
        k_frame = np.repeat(frames, counts)
        local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        width = np.maximum(p_count[k_frame], 1)
        gi = g_start[k_frame] + local // width
        pj = p_start[k_frame] + local % width
        # Bounds, cheapest first: box gap, then point-to-box Chamfer bound (both scaled like the distance).
        possible = _gap(gt_box[gi], pred_box[pj]) * r[gi] < limit
        gi, pj, k_frame = gi[possible], pj[possible], k_frame[possible]
        possible = _chamfer_lower_bound(gt_key[gi], gt_box[gi], pred_key[pj], pred_box[pj]) * r[gi] < limit
        gi, pj, k_frame = gi[possible], pj[possible], k_frame[possible]
        dist = lane_distance(gt_points[gi], pred_points[pj], r[gi]) if lanes else chamfer(gt_key[gi], pred_key[pj])
        out.append((k_frame, gi, pj, dist))
        first = int(frames[-1]) + 1
    if not out:
        empty = np.zeros(0, np.int64)
        return PairDistances(empty, empty, empty, np.zeros(0))
    return PairDistances(*(np.concatenate(parts) for parts in zip(*out, strict=True)))
