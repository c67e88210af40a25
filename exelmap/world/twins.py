"""Paired accuracy on matched logs: the part of a score that only the images can earn.

Each val and test drive of the demo is written twice (`WorldConfig.twin`): with real changes, and as its unchanged
twin, the same drive, map and rig painted as mapped. A frame with a change and the same frame of the twin have the
same prior, poses and timestamp; only the paint of the changed crossings differs in their images. For each change
type, the paired accuracy is the share of such frame pairs in which the predictions score the changed frame above
its twin (ties, within `TIE`, count half). A frame's score for a change is the highest probability of that change
among its predicted elements with score σ ≥ ε (0 without one).

A model that does not read the images gives both frames of a pair the same score, so it scores exactly 50 %, whatever
it reads off the prior: the number of crossings in view, their geometry or anything else. The frame-level accuracies
(a)–(d) do not have this property: a frame whose prior holds more crossings is more likely to hold a deleted one
(`bench/count_cue.py`), and a prior-only model may use that.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from exelmap.data.change import Change
from exelmap.data.dataset import load_pairs
from exelmap.data.predictions import FrameElements, read_predictions
from exelmap.eval.strategies import BOOTSTRAP_DRAWS, frame_has
from exelmap.world.town import twin_log_id

PAIRED = (Change.INSERTED, Change.DELETED)
"""The changes the demo's real-change logs hold (the twins' paint differs only in crossings)."""
TIE = 1e-6
"""Scores this close are a tie: the same input can come out a few ulps apart in another batch."""


def frame_scores(elements: FrameElements, change: Change, epsilon: float) -> NDArray[np.float64]:
    """`(F,)` per frame: the highest probability of `change` among its elements with score ≥ `epsilon`, else 0."""
    p = np.where(elements.score >= epsilon, elements.p_change[:, change.column], 0.0)
    out = np.zeros(elements.num_frames)
    np.maximum.at(out, elements.frame_index(), p)
    return out


def twin_accuracy(
    pairs: Path, predictions: Path, epsilon: float = 0.3
) -> dict[str, dict[str, float | int | list[float]]]:
    """Paired accuracy of `predictions` on the matched logs of `pairs` (see module docstring), per change noun:
    `{"acc": share of pairs won, "pairs": how many, "acc_ci95": [lo, hi]}`, the interval by bootstrap over drives
    (seeded). Changes without any pair are left out."""
    data = load_pairs(pairs)
    predicted = read_predictions(predictions, data.frames, data.num_points).elements
    row = {key: f for f, key in enumerate(data.frames)}
    out: dict[str, dict[str, float | int | list[float]]] = {}
    for change in PAIRED:
        score = frame_scores(predicted, change, epsilon)
        truth = frame_has(data.target, data.target.flagged(change))
        wins: dict[str, list[float]] = {}
        for f in np.nonzero(truth)[0].tolist():
            log_id, timestamp = data.frames[f]
            g = row.get((twin_log_id(log_id), timestamp))
            if g is not None:
                d = score[f] - score[g]
                wins.setdefault(log_id, []).append(0.5 if abs(d) <= TIE else float(d > 0))
        if not wins:
            continue
        per_drive = list(wins.values())
        rng = np.random.default_rng(0)
        draws = [
            np.mean(np.concatenate([per_drive[i] for i in rng.integers(0, len(per_drive), len(per_drive))]))
            for _ in range(BOOTSTRAP_DRAWS)
        ]
        out[change.noun] = {
            "acc": float(np.mean(np.concatenate(per_drive))),
            "pairs": int(sum(len(w) for w in per_drive)),
            "acc_ci95": [float(np.percentile(draws, 2.5)), float(np.percentile(draws, 97.5))],
        }
    return out
