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


def twin_rows(frames: list[tuple[str, int]]) -> NDArray[np.int64]:
    """`(F,)` per `(log_id, timestamp_ns)` frame, the row of the same frame in the other log of its pair (a log
    with real changes and its unchanged twin, `twin_log_id`), or -1 where the pair is not among the frames."""
    row = {key: f for f, key in enumerate(frames)}
    logs = {log for log, _ in frames}
    changed_of = {twin_log_id(log): log for log in logs}
    other = {log: twin_log_id(log) if twin_log_id(log) in logs else changed_of.get(log) for log in logs}
    return np.array([row.get((other[log], t), -1) for log, t in frames], dtype=np.int64)


def twin_accuracy(
    pairs: Path, predictions: dict[str, Path], epsilon: float = 0.3
) -> dict[str, dict[str, dict[str, float | int | list[float] | None]]]:
    """Paired accuracy of each predictions file on the matched logs of `pairs` (see module docstring), by name and
    change noun: `{"acc": share of pairs won, "pairs": how many, "acc_ci95": [lo, hi]}`, the interval over
    `BOOTSTRAP_DRAWS` resamples of the drives (seed 0; None with one drive). Changes without a pair are left out."""
    data = load_pairs(pairs)
    partner = twin_rows(data.frames)
    rows = {c: np.nonzero(frame_has(data.target, data.target.flagged(c)) & (partner >= 0))[0] for c in PAIRED}
    out: dict[str, dict[str, dict[str, float | int | list[float] | None]]] = {}
    for name, path in predictions.items():
        predicted = read_predictions(path, data.frames, data.num_points, log_digests=data.log_digests).elements
        out[name] = {}
        for change, f in rows.items():
            if len(f):
                score = frame_scores(predicted, change, epsilon)
                d = score[f] - score[partner[f]]
                wins = np.where(np.abs(d) <= TIE, 0.5, (d > 0).astype(np.float64))
                out[name][change.noun] = {
                    "acc": float(wins.mean()),
                    "pairs": len(f),
                    "acc_ci95": _bootstrap(wins, data.log_of_frame[f]),
                }
    return out


def _bootstrap(wins: NDArray[np.float64], drive: NDArray[np.int64]) -> list[float] | None:
    """95 % percentile interval of the mean win with the drives resampled (as `bootstrap_macc` resamples logs)."""
    _, index = np.unique(drive, return_inverse=True)
    n = int(index.max()) + 1
    if n < 2:
        return None
    sums, counts = np.bincount(index, weights=wins, minlength=n), np.bincount(index, minlength=n)
    draws = np.random.default_rng(0).multinomial(n, np.full(n, 1.0 / n), size=BOOTSTRAP_DRAWS)  # (D, drives)
    return [float(v) for v in np.percentile((draws @ sums) / (draws @ counts), [2.5, 97.5])]
