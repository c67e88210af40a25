"""Baselines that show what a model adds: the pass-through prior, and post-hoc diffing against the prior.

- Pass-through (`exelmap.data.predictions.passthrough`): the stale prior is the prediction (score 1), no change
  flagged. It scores the prior map itself.
- Diff against the prior (`evaluate --diff-prior`): a prior-less prediction (a plain online mapper) is turned into a
  change map after the fact. Per frame and class, predictions with score ≥ `min_score` are matched one-to-one to the
  prior elements by the Hungarian algorithm on the lane-segment distance (crossings: Chamfer), the prior playing
  the ground truth's part; a pair counts as matched below `match_m` (lanes 2 m, crossings 1 m: the middle devkit
  thresholds). Unmatched confident predictions are flagged inserted; unmatched prior elements are added, with
  score 1, flagged deleted; a matched lane whose predicted boundary types differ from its prior element's is
  flagged as a marking change. This is the alternative the paper argues against.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from exelmap.data.dataset import load_pairs
from exelmap.data.elements import LANE, PED_CROSSING
from exelmap.data.predictions import (
    FrameElements,
    check_predictions_out,
    merge_frames,
    passthrough,
    probabilities,
    write_predictions,
)
from exelmap.eval.distance import FAR, pair_distances

MATCH_M = {LANE: 2.0, PED_CROSSING: 1.0}
MIN_SCORE = 0.3


def diff_against_prior(pred: FrameElements, prior: FrameElements, min_score: float = MIN_SCORE) -> FrameElements:
    """Change flags for a prior-less prediction by Hungarian matching against the prior (see module docstring)."""
    p_insert = np.zeros(len(pred), np.float32)
    p_marking = np.zeros(len(pred), np.float32)
    deleted = np.zeros(len(prior), dtype=bool)
    pred_frames, prior_frames = pred.frame_index(), prior.frame_index()
    for kind, match_m in MATCH_M.items():
        cand = np.nonzero((pred.kind == kind) & (pred.score >= min_score))[0]
        ref = np.nonzero(prior.kind == kind)[0]
        pairs = pair_distances(
            prior.points[ref],
            prior_frames[ref],
            pred.points[cand],
            pred_frames[cand],
            lanes=kind == LANE,
            max_threshold=match_m,
        )
        matched_pred = np.zeros(len(cand), dtype=bool)
        matched_ref = np.zeros(len(ref), dtype=bool)
        by_frame = np.argsort(pairs.frame, kind="stable")
        frame_of_pair = pairs.frame[by_frame]
        bounds = np.searchsorted(frame_of_pair, np.arange(pred.num_frames + 1))
        for f in np.nonzero(np.diff(bounds))[0]:
            sel = by_frame[bounds[f] : bounds[f + 1]]
            rows, rinv = np.unique(pairs.gt[sel], return_inverse=True)
            cols, cinv = np.unique(pairs.pred[sel], return_inverse=True)
            cost = np.full((len(rows), len(cols)), FAR)
            cost[rinv, cinv] = pairs.distance[sel]
            r, c = linear_sum_assignment(cost)
            ok = cost[r, c] < match_m
            matched_ref[rows[r[ok]]] = True
            matched_pred[cols[c[ok]]] = True
            a, b = cand[cols[c[ok]]], ref[rows[r[ok]]]
            if kind == LANE:  # crossings have no boundary type
                retyped = (pred.left_type[a] != prior.left_type[b]) | (pred.right_type[a] != prior.right_type[b])
                p_marking[a[retyped]] = 1.0
        p_insert[cand[~matched_pred]] = 1.0
        deleted[ref[~matched_ref]] = True
    n = len(pred)
    flagged = replace(pred, p_change=probabilities(n, p_insert=p_insert, p_marking=p_marking))
    extra = prior.select(deleted)
    n = len(extra)
    extra = replace(extra, score=np.ones(n, np.float32), p_change=probabilities(n, p_delete=1.0))
    return merge_frames(flagged, extra)


def write_passthrough(pairs: Path, out: Path) -> int:
    """`exelmap predict --baseline passthrough`: write the prior of every frame as predictions; returns frames."""

    check_predictions_out(out, [pairs])
    data = load_pairs(pairs)
    write_predictions(out, data.frames, passthrough(data.prior), {"exelmap.baseline": "passthrough"}, data.log_digests)
    return len(data.frames)
