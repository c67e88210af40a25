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
    """`(K, Na, Nb)` Euclidean distances between the points of `(K, Na, 3)` and `(K, Nb, 3)`."""
    return np.sqrt(((a[:, :, None, :] - b[:, None, :, :]) ** 2).sum(-1))


def chamfer(gt: FloatArray, pred: FloatArray) -> FloatArray:
    """`(K,)` devkit Chamfer distance of `(K, N, 3)` gt and `(K, M, 3)` pred polylines."""
    d = point_distances(pred, gt)  # (K, M, N): cdist(pred, gt)
    closed = np.all(gt[:, 0] == gt[:, -1], axis=-1)  # the devkit drops a closed gt's repeated last point
    valid = np.ones(gt.shape[:2], dtype=bool)
    valid[closed, -1] = False
    to_gt = np.where(valid[:, None, :], d, np.inf).min(axis=2).mean(axis=1)
    to_pred = (d.min(axis=1) * valid).sum(axis=1) / valid.sum(axis=1)
    return (to_gt + to_pred) / 2


def frechet(gt: FloatArray, pred: FloatArray) -> FloatArray:
    """`(K,)` discrete Fréchet distance of `(K, N, 3)` and `(K, M, 3)` polylines (dynamic programme over K)."""
    c = point_distances(pred, gt)  # (K, M, N)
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
    ego_distance = np.sqrt((gt_centerline**2).sum(-1)).min(axis=1)
    return np.maximum(0.5, 1 - 5e-3 * ego_distance)


def lane_distance(gt: FloatArray, pred: FloatArray) -> FloatArray:
    """`(K,)` relaxed lane-segment distance of `(K, 3, N, 3)` gt and pred (centerline, left, right)."""
    r = relaxation(gt[:, 0])
    center = chamfer(gt[:, 0], pred[:, 0]) * r
    out = np.full(len(gt), FAR)
    keep = center < LANE_MASK_M
    if keep.any():
        g, p = gt[keep], pred[keep]
        out[keep] = 0.5 * (frechet(g[:, 0], p[:, 0]) + chamfer(g[:, 1], p[:, 1]) + chamfer(g[:, 2], p[:, 2])) * r[keep]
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


def _bbox_gap(a: FloatArray, b: FloatArray) -> FloatArray:
    """Lower bound of any point-to-point distance: the gap between axis-aligned boxes of `(K, N, 3)` point sets."""
    gap = np.maximum(a.min(1) - b.max(1), 0) + np.maximum(b.min(1) - a.max(1), 0)
    return np.sqrt((gap**2).sum(-1))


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
    """
    num_frames = int(max(gt_frames.max(initial=-1), pred_frames.max(initial=-1))) + 1
    g_start = np.searchsorted(gt_frames, np.arange(num_frames))
    g_count = np.bincount(gt_frames, minlength=num_frames)
    p_start = np.searchsorted(pred_frames, np.arange(num_frames))
    p_count = np.bincount(pred_frames, minlength=num_frames)
    per_frame = g_count * p_count
    out: list[tuple[np.ndarray, ...]] = []
    frame_ends = np.cumsum(per_frame)
    first = 0
    while first < num_frames:
        # Frames whose pairs fit in one chunk (at least one frame).
        base = frame_ends[first - 1] if first else 0
        last = max(first + 1, int(np.searchsorted(frame_ends, base + chunk, side="right")))
        frames = np.arange(first, min(last, num_frames))
        counts = per_frame[frames]
        k_frame = np.repeat(frames, counts)
        local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        gi = g_start[k_frame] + local // np.maximum(p_count[k_frame], 1)
        pj = p_start[k_frame] + local % np.maximum(p_count[k_frame], 1)
        if lanes:
            r = relaxation(gt_points[gi, 0])
            possible = _bbox_gap(gt_points[gi, 0], pred_points[pj, 0]) * r < LANE_MASK_M
        else:
            possible = _bbox_gap(area_points(gt_points[gi]), area_points(pred_points[pj])) < max_threshold
        gi, pj, k_frame = gi[possible], pj[possible], k_frame[possible]
        dist = lane_distance(gt_points[gi], pred_points[pj]) if lanes else area_distance(gt_points[gi], pred_points[pj])
        out.append((k_frame, gi, pj, dist))
        first = int(frames[-1]) + 1
    if not out:
        empty = np.zeros(0, np.int64)
        return PairDistances(empty, empty, empty, np.zeros(0))
    return PairDistances(*(np.concatenate(parts) for parts in zip(*out, strict=True)))
