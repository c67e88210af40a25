"""Where the updated map's crossing AP (i) is lost: every current crossing of the pairs, by what the predictions did.

For each ground-truth crossing of the current map (the target without its deleted elements), its nearest predicted
crossing (the devkit's crossing distance, within the loosest AP threshold) says whether it was kept (a true positive
of (i) unless its nearest prediction is flagged deleted), falsely flagged deleted, or not found; rows are split by
the crossing's distance ahead or behind (|x| of its centre, ego frame). Inserted crossings count as found only when a
prediction lies within that threshold. Beside it the crossing AP (i) of the predictions and of the prior, with the
recall each reaches at each threshold: the devkit's 11-point AP credits no tenth of recall above it. Last, what each
loss costs: the AP (i) the predictions would reach with the deletion flags of the unchanged crossings' nearest
predictions taken off, with the inserted crossings' nearest kept predictions moved onto their truth, and with both.

    python bench/updated_map_breakdown.py PAIRS PREDICTIONS
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from exelmap.data.change import Change
from exelmap.data.dataset import load_pairs
from exelmap.data.elements import PED_CROSSING
from exelmap.data.predictions import read_predictions
from exelmap.eval.ap import THRESHOLDS, recall_reached
from exelmap.eval.strategies import DetectionAP

BANDS = (0.0, 10.0, 15.0, 20.0, 26.0)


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
    what_if = {
        "no unchanged crossing flagged deleted": (detection_ap["predictions"], unflagged),
        "the found inserted crossings placed exactly": (placed_ap, kept),
        "both": (placed_ap, unflagged),
    }
    print("\n| (i) AP crossing if | AP |\n|---|---|")
    for label, (ap_of, selected) in what_if.items():
        print(f"| {label} | {100 * ap_of(current, selected)['ped_crossing']['ap']:.1f} |")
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


if __name__ == "__main__":
    main()
