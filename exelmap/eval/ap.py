"""Average precision exactly as the OpenLane-V2 devkit 2.1.0 computes it (`openlanev2.lanesegment.evaluation`).

Per frame, predictions are taken by descending confidence (`np.argsort(-confidence)`, as the devkit does, so ties
break the same way); each looks only at its nearest gt, and is a true positive if that distance is below the
threshold (strictly) and the gt is still free, else a false positive. Over all frames, the predictions are sorted by
confidence again, cumulative true and false positives give recall (in float32, which matters at recall 0.3, 0.6
and 0.7 of the 11-point grid) and precision, and AP is the 11-point interpolated precision over
`np.arange(0, 1.001, 0.1)`. No gt and no prediction gives AP 1.

Matching needs only, for each prediction, the distance to and index of its nearest gt; those come from the sparse
`PairDistances`, which hold every pair that could be matched.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from exelmap.data.elements import LANE, PED_CROSSING
from exelmap.eval.distance import PairDistances

THRESHOLDS: dict[int, tuple[float, ...]] = {LANE: (1.0, 2.0, 3.0), PED_CROSSING: (0.5, 1.0, 1.5)}


def _pr_curve(recalls: np.ndarray, precisions: np.ndarray) -> np.float32:
    ap = np.float32(0)
    for thr in np.arange(0, 1 + 1e-3, 0.1):
        precs = precisions[recalls >= thr]
        ap += precs.max() if precs.size > 0 else 0
    return np.float32(ap / 11)


def nearest_gt(
    pairs: PairDistances, gt_select: NDArray[np.bool_], pred_select: NDArray[np.bool_]
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """For every prediction: distance to and index of the nearest selected gt (inf / -1 when none is close)."""
    keep = gt_select[pairs.gt] & pred_select[pairs.pred]
    pred, gt, dist = pairs.pred[keep], pairs.gt[keep], pairs.distance[keep]
    order = np.lexsort((gt, dist, pred))  # per prediction: smallest distance first, then lowest gt index
    pred, gt, dist = pred[order], gt[order], dist[order]
    first = np.ones(len(pred), dtype=bool)
    first[1:] = pred[1:] != pred[:-1]
    dist_min = np.full(len(pred_select), np.inf)
    dist_idx = np.full(len(pred_select), -1, dtype=np.int64)
    dist_min[pred[first]] = dist[first]
    dist_idx[pred[first]] = gt[first]
    return dist_min, dist_idx


def _true_positives(
    pairs: PairDistances,
    gt_select: NDArray[np.bool_],
    pred_frames: NDArray[np.int64],
    pred_select: NDArray[np.bool_],
    confidence: NDArray[np.float32],
    thresholds: tuple[float, ...],
    num_frames: int,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """`(tp (T, S), conf (S,))`: for each threshold, which of the S selected predictions (frame-major, original
    order: the devkit's hstack order) are true positives, and their float32 confidences."""
    dist_min, dist_idx = nearest_gt(pairs, gt_select, pred_select)
    selected = np.nonzero(pred_select)[0]
    conf = np.asarray(confidence, dtype=np.float32)[selected]
    frames_of = pred_frames[selected]
    bounds = np.searchsorted(frames_of, np.arange(num_frames + 1))
    # The devkit's per-frame visiting order, with its tie-breaking.
    rank = np.empty(len(selected), dtype=np.int64)
    for f in np.nonzero(np.diff(bounds))[0]:
        a, b = bounds[f], bounds[f + 1]
        rank[a + np.argsort(-conf[a:b])] = np.arange(a, b)
    by_rank = np.argsort(rank)
    tp = np.zeros((len(thresholds), len(selected)), dtype=np.float32)
    for t, threshold in enumerate(thresholds):
        candidate = dist_min[selected] < threshold
        # A candidate is a true positive when it is the first (in visiting order) to claim its nearest gt.
        claims = by_rank[candidate[by_rank]]
        _, first = np.unique(dist_idx[selected][claims], return_index=True)
        tp[t, claims[first]] = 1
    return tp, conf


def average_precision(
    pairs: PairDistances,
    gt_select: NDArray[np.bool_],
    pred_frames: NDArray[np.int64],
    pred_select: NDArray[np.bool_],
    confidence: NDArray[np.float32],
    thresholds: tuple[float, ...],
    num_frames: int,
) -> NDArray[np.float32]:
    """AP at each threshold for the selected gts and predictions of one class (devkit-identical).

    Args:
        pairs: distances of the class's (gt, prediction) pairs.
        gt_select: `(G,)` which gts take part (the gts' frames are in `pairs`).
        pred_frames: `(P,)` frame of each prediction (sorted); `pred_select` `(P,)` which take part.
        confidence: `(P,)` float32 prediction confidences.
        thresholds: distance thresholds.
        num_frames: number of frames evaluated.

    Returns:
        `(T,)` float32 AP per threshold.
    """
    tp_all, conf = _true_positives(pairs, gt_select, pred_frames, pred_select, confidence, thresholds, num_frames)
    num_gts = int(np.count_nonzero(gt_select))
    eps = np.finfo(np.float32).eps
    global_order = np.argsort(-conf)
    aps = []
    for tp in tp_all:
        if len(conf) == num_gts == 0:
            aps.append(np.float32(1))
            continue
        fp = (1 - tp).astype(np.float32)
        tps = np.cumsum(tp[global_order], axis=0)
        fps = np.cumsum(fp[global_order], axis=0)
        recalls = tps / np.maximum(num_gts, eps)
        precisions = tps / np.maximum((tps + fps), eps)
        aps.append(_pr_curve(recalls, precisions))
    return np.asarray(aps, dtype=np.float32)


def recall_reached(
    pairs: PairDistances,
    gt_select: NDArray[np.bool_],
    pred_frames: NDArray[np.int64],
    pred_select: NDArray[np.bool_],
    confidence: NDArray[np.float32],
    thresholds: tuple[float, ...],
    num_frames: int,
) -> NDArray[np.float32]:
    """`(T,)` the recall at the end of each threshold's precision-recall curve, in float32 as the devkit has it
    (NaN without selected gts): the 11-point AP credits no recall point above it, so a recall just under a tenth
    (0.79) loses that whole point."""
    tp, _ = _true_positives(pairs, gt_select, pred_frames, pred_select, confidence, thresholds, num_frames)
    num_gts = int(np.count_nonzero(gt_select))
    if not num_gts:
        return np.full(len(thresholds), np.nan, dtype=np.float32)
    return tp.sum(axis=1) / np.float32(num_gts)
