"""Where the updated map's crossing AP (i) is lost: every current crossing of the pairs, by what the predictions did.

For each ground-truth crossing of the current map (the target without its deleted elements), its nearest predicted
crossing (the devkit's crossing distance, within the loosest AP threshold) says whether it was kept (a true positive
of (i) unless its nearest prediction is flagged deleted), falsely flagged deleted, or not found; rows are split by
the crossing's distance ahead or behind (|x| of its centre, ego frame). Inserted crossings count as found only when a
prediction lies within that threshold. Beside it the crossing AP (i) of the predictions and of the prior, with the
recall each reaches at each threshold: the devkit's 11-point AP credits no tenth of recall above it, so the AP (i)
that a precision of 1 would give at that recall is its ceiling. Last, what each loss costs: the AP (i) the
predictions would reach with the deletion flags of the unchanged crossings' nearest predictions taken off, with the
inserted crossings' nearest kept predictions moved onto their truth, with both, and with the deleted crossings' stale
elements (kept predictions within `STALE_M` of their geometry) flagged deleted; with the scores and confidence
ranks of those stale elements among the kept crossings.
Then, for the found inserted crossings (their nearest kept prediction within the loosest threshold), the median
error of that prediction's edges (each boundary's mean offset across it, along the road) and ends (each boundary's
extent along the truth's direction), and how many lie under the tightest threshold as predicted and with the edges,
the ends or both set to the truth's (`with_parts`).

    python bench/updated_map_breakdown.py PAIRS PREDICTIONS
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from exelmap.data.change import Change
from exelmap.data.dataset import load_pairs
from exelmap.data.elements import PED_CROSSING
from exelmap.data.predictions import read_predictions
from exelmap.eval.ap import THRESHOLDS, recall_reached
from exelmap.eval.distance import pair_distances
from exelmap.eval.strategies import DetectionAP

BANDS = (0.0, 10.0, 15.0, 20.0, 26.0)
STALE_M = 0.01  # a kept prediction this near a deleted crossing is its stale element


def with_parts(
    pred: NDArray[np.floating], truth: NDArray[np.floating], edges: bool, ends: bool
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Crossings `pred` `(K, 3, P, 3)` with their edges and / or ends set to those of `truth` (same shape), in the
    truth's frame (u along its left boundary, across the road; n its left normal, along the road): ends, each
    boundary's extent along u stretched onto the truth's; edges, each boundary moved along n by its mean offset.
    Returns the crossings, `(K, 2)` the edge offsets left to move after the ends, and `(K, 2, 2)` the end offsets
    (boundary; first, last) of `pred`, metres."""
    out, truth = pred.astype(np.float64), truth.astype(np.float64)
    u = truth[:, 1, -1, :2] - truth[:, 1, 0, :2]
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    n = np.stack([-u[:, 1], u[:, 0]], -1)
    s = np.einsum("kbpi,ki->kbp", out[:, 1:, :, :2], u)  # (K, 2, P) along u
    t = np.einsum("kbpi,ki->kbp", truth[:, 1:, :, :2], u)
    a0, a1, b0, b1 = s.min(2), s.max(2), t.min(2), t.max(2)  # (K, 2)
    end_offsets = np.stack([a0 - b0, a1 - b1], -1)
    if ends:
        moved = b0[..., None] + (s - a0[..., None]) * ((b1 - b0) / np.maximum(a1 - a0, 1e-6))[..., None]
        out[:, 1:, :, :2] += (moved - s)[..., None] * u[:, None, None]
    offset = np.einsum("kbi,ki->kb", truth[:, 1:, :, :2].mean(2) - out[:, 1:, :, :2].mean(2), n)  # (K, 2)
    if edges:
        out[:, 1:, :, :2] += offset[..., None, None] * n[:, None, None]
    out[:, 0] = (out[:, 1] + out[:, 2]) / 2
    return out, offset, end_offsets


def ceiling(reached: NDArray[np.float32]) -> float:
    """The devkit's 11-point AP at a precision of 1 of curves that end at recalls `reached` `(T,)`, averaged."""
    grid = np.arange(0, 1 + 1e-3, 0.1)
    return float(np.mean([(grid <= r).sum() / len(grid) for r in reached]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("pairs", type=Path)
    parser.add_argument("predictions", type=Path)
    args = parser.parse_args()
    data = load_pairs(args.pairs)
    pred = read_predictions(args.predictions, data.frames, data.num_points).elements
    target = data.target
    current = ~target.flagged(Change.DELETED)
    detection_ap = {"prior": DetectionAP(target, data.prior), "predictions": DetectionAP(target, pred)}
    for name, ap_of in detection_ap.items():
        kept = ~ap_of.pred.flagged(Change.DELETED)
        ap = ap_of(current, kept)["ped_crossing"]
        gt_idx, pred_idx, _, pred_frames, pairs = ap_of.index[PED_CROSSING]
        score = ap_of.pred.score[pred_idx]
        reached = recall_reached(
            pairs, current[gt_idx], pred_frames, kept[pred_idx], score, THRESHOLDS[PED_CROSSING], target.num_frames
        )
        print(
            f"(i) AP crossing, {name}: {100 * ap['ap']:.1f} ({ap['predictions']} elements kept), recall reached at "
            + " / ".join(f"{t} m {100 * r:.1f}" for t, r in zip(THRESHOLDS[PED_CROSSING], reached, strict=True))
            + f"; at a precision of 1: {100 * ceiling(reached):.1f}"
        )
    gt_idx, pred_idx, _, _, pairs = detection_ap["predictions"].index[PED_CROSSING]
    # Each gt crossing's nearest predicted crossing within the loosest threshold (-1: none).
    close = pairs.distance < max(THRESHOLDS[PED_CROSSING])
    gt, near = pairs.gt[close], pred_idx[pairs.pred[close]]
    order = np.lexsort((pairs.distance[close], gt))
    first = np.unique(gt[order], return_index=True)[1]
    nearest = np.full(len(gt_idx), -1)
    nearest[gt[order][first]] = near[order][first]
    deleted = pred.flagged(Change.DELETED)
    inserted = target.flagged(Change.INSERTED)[gt_idx]
    ahead = np.abs(target.points[gt_idx, 0].mean(axis=1)[:, 0])
    band = np.digitize(ahead, BANDS[1:-1])
    near_flagged = (nearest >= 0) & deleted[np.maximum(nearest, 0)]  # the gt crossing's nearest is flagged deleted
    kept = ~deleted
    unflagged = kept.copy()
    unflagged[nearest[~inserted & current[gt_idx] & (nearest >= 0)]] = True
    placed = pred.points.copy()
    found_inserted = inserted & (nearest >= 0) & ~near_flagged
    placed[nearest[found_inserted]] = target.points[gt_idx[found_inserted]]
    placed_ap = DetectionAP(target, replace(pred, points=placed))  # the flags only select: one distance pass each
    # The deleted crossings' stale elements: kept predictions on their geometry (the prior's, passed on), to 1 cm.
    on_deleted = (~current[gt_idx][pairs.gt]) & (pairs.distance < STALE_M) & kept[pred_idx[pairs.pred]]
    stale = np.unique(pred_idx[pairs.pred[on_deleted]])
    no_stale = kept.copy()
    no_stale[stale] = False
    what_if = {
        "no unchanged crossing flagged deleted": (detection_ap["predictions"], unflagged),
        "the found inserted crossings placed exactly": (placed_ap, kept),
        "both": (placed_ap, unflagged),
        f"the {len(stale)} deleted crossings' stale elements flagged deleted": (detection_ap["predictions"], no_stale),
    }
    print("\n| (i) AP crossing if | AP |\n|---|---|")
    for label, (ap_of, selected) in what_if.items():
        print(f"| {label} | {100 * ap_of(current, selected)['ped_crossing']['ap']:.1f} |")
    kept_crossings = pred_idx[kept[pred_idx]]
    rank = np.empty(len(kept_crossings), dtype=np.int64)
    rank[np.argsort(-pred.score[kept_crossings], kind="stable")] = np.arange(1, len(kept_crossings) + 1)
    where = np.searchsorted(kept_crossings, stale)
    print(
        "\nstale elements kept: none"
        if not len(stale)
        else f"\nstale elements kept: scores {', '.join(f'{v:.2f}' for v in pred.score[stale])}; confidence ranks "
        f"{', '.join(str(v) for v in rank[where])} of {len(kept_crossings)} kept crossings; |x| "
        f"{', '.join(f'{v:.1f}' for v in np.abs(pred.points[stale, 0].mean(axis=1)[:, 0]))} m"
    )
    print("\n| current crossings | |x| m | count | kept | falsely flagged deleted | not found |")
    print("|---|---|---|---|---|---|")
    for label, rows in (("unchanged", ~inserted), ("inserted", inserted)):
        for b in range(len(BANDS) - 1):
            sel = rows & current[gt_idx] & (band == b)
            found = sel & (nearest >= 0)
            false_deleted = sel & near_flagged
            print(
                f"| {label} | {BANDS[b]:.0f}–{BANDS[b + 1]:.0f} | {sel.sum()} | {(found & ~false_deleted).sum()} | "
                f"{false_deleted.sum()} | {(sel & (nearest < 0)).sum()} |"
            )
    # The found inserted crossings: their nearest kept prediction within the loosest threshold.
    close_kept = close & kept[pred_idx[pairs.pred]]
    gt_k, near_k = pairs.gt[close_kept], pred_idx[pairs.pred[close_kept]]
    order = np.lexsort((pairs.distance[close_kept], gt_k))
    first = np.unique(gt_k[order], return_index=True)[1]
    g, p = gt_k[order][first], near_k[order][first]
    g, p = g[inserted[g]], p[inserted[g]]
    truth = target.points[gt_idx[g]]
    _, edge_offsets, end_offsets = with_parts(pred.points[p], truth, False, False)
    tight, frames = min(THRESHOLDS[PED_CROSSING]), np.arange(len(g))
    print(
        f"\n{len(g)} found inserted crossings: edge error median {np.median(np.abs(edge_offsets)):.2f} m, end error "
        f"median {np.median(np.abs(end_offsets)):.2f} m\n\n| set to the truth | under {tight} m | distance median, m |"
        "\n|---|---|---|"
    )
    for label, edges, ends in (
        ("none", False, False),
        ("edges", True, False),
        ("ends", False, True),
        ("both", True, True),
    ):
        moved = with_parts(pred.points[p], truth, edges, ends)[0]
        d = pair_distances(truth, frames, moved, frames, lanes=False, max_threshold=np.inf)
        d = d.distance[d.gt == d.pred]
        print(f"| {label} | {(d < tight).sum()} | {np.median(d):.2f} |")


if __name__ == "__main__":
    main()
