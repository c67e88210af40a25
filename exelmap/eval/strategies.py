"""The paper's nine change-detection evaluation strategies (a)–(i); formulas in `docs/metrics.md`.

Inputs are flat per-element arrays over all frames (`FrameElements`): the pairs' targets (ground-truth change
map, labels held one-hot) and the predictions. An element is flagged with a change when its probability is ≥ 0.5.
Every detected change (`exelmap.data.change.DETECTED`) has its rows in (c), (d), (f) and (h); "all" ((a), (b), (e),
(g)) is any of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from exelmap.data.change import ALL, CHANGE_TYPES, Change
from exelmap.data.elements import KIND_NAMES, LANE, PED_CROSSING
from exelmap.data.predictions import FrameElements, outlines
from exelmap.errors import UsageError
from exelmap.eval.ap import THRESHOLDS, average_precision
from exelmap.eval.distance import pair_distances


@dataclass(frozen=True)
class EvalConfig:
    """Configuration of the evaluation.

    Args:
        epsilons: element-score thresholds ε of the frame- and sequence-level accuracies (a)–(d).
        loc_epsilon: the score threshold of the localisation strategies (e), (f).
        thetas: polygon-IoU thresholds θ of (e), (f).
        visible_only: in (a)–(f), count a ground-truth change only where a camera of the frame sees it (TbV's
            frustum test, `exelmap.eval.visibility`); by default every change in the field of view counts.
    """

    epsilons: tuple[float, ...] = (0.2, 0.3, 0.4)
    loc_epsilon: float = 0.3
    thetas: tuple[float, ...] = (0.3, 0.5, 0.8)
    visible_only: bool = False

    def validate(self) -> None:
        """Raise `UsageError` for thresholds that mean nothing: ε outside [0, 1], θ outside (0, 1]."""
        for eps in (*self.epsilons, self.loc_epsilon):
            if not 0.0 <= eps <= 1.0:
                raise UsageError(f"score threshold epsilon must be within [0, 1], got {eps}")
        for theta in self.thetas:
            if not 0.0 < theta <= 1.0:
                raise UsageError(f"IoU threshold theta must be within (0, 1], got {theta}")
        if not self.epsilons or not self.thetas:
            raise UsageError("give at least one epsilon and one theta")


def _flags(e: FrameElements, change: str) -> NDArray[np.bool_]:
    """Elements flagged with `change`, a `CHANGE_TYPES` name ("all": any detected change)."""
    return e.changed if change == ALL else e.flagged(Change.from_noun(change))


def frame_has(e: FrameElements, mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """`(F,)` whether each frame has an element where `mask` holds."""
    return np.bincount(e.frame_index()[mask], minlength=e.num_frames) > 0


BOOTSTRAP_DRAWS = 2000


def accuracies(
    predicted: NDArray[np.bool_], truth: NDArray[np.bool_], unit_log: NDArray[np.int64] | None = None
) -> dict[str, Any]:
    """Acc⁺ over truly changed units, Acc⁻ over truly unchanged units, mAcc their mean (None when undefined), and
    the numbers of changed (`positives`) and unchanged (`negatives`) units they are taken over.

    With `unit_log` (each unit's log), also `macc_ci95`: the 95 % percentile interval of mAcc over
    `BOOTSTRAP_DRAWS` resamples of the logs (with replacement, seed 0), the logs being the independent units of a
    drive; None with fewer than two logs or where mAcc is undefined.
    """
    pos = float(np.mean(predicted[truth])) if truth.any() else None
    neg = float(np.mean(~predicted[~truth])) if (~truth).any() else None
    macc = None if pos is None or neg is None else (pos + neg) / 2
    out: dict[str, Any] = {
        "acc_pos": pos,
        "acc_neg": neg,
        "macc": macc,
        "positives": int(truth.sum()),
        "negatives": int((~truth).sum()),
    }
    if unit_log is not None:
        out["macc_ci95"] = None if macc is None else bootstrap_macc(predicted, truth, unit_log)
    return out


def bootstrap_macc(
    predicted: NDArray[np.bool_], truth: NDArray[np.bool_], unit_log: NDArray[np.int64]
) -> list[float] | None:
    """95 % interval of mAcc with the logs resampled (see `accuracies`); resamples without a changed or an
    unchanged unit are left out."""
    logs, index = np.unique(unit_log, return_inverse=True)
    if len(logs) < 2:
        return None
    n = len(logs)
    per_log = np.stack(
        [np.bincount(index, weights=w, minlength=n) for w in (truth & predicted, truth, ~truth & ~predicted, ~truth)]
    )  # (4, logs): hits among changed, changed, hits among unchanged, unchanged
    draws = np.random.default_rng(0).multinomial(n, np.full(n, 1.0 / n), size=BOOTSTRAP_DRAWS)  # (D, logs)
    tp, p, tn, q = (draws @ per_log.T).T
    ok = (p > 0) & (q > 0)
    if not ok.any():
        return None
    macc = (tp[ok] / p[ok] + tn[ok] / q[ok]) / 2
    return [float(v) for v in np.percentile(macc, [2.5, 97.5])]


def localisation(
    target: FrameElements,
    pred: FrameElements,
    change: str,
    epsilon: float,
    thetas: tuple[float, ...],
    counted: NDArray[np.bool_] | None = None,
) -> dict[float, dict[str, float | None]]:
    """(e)/(f): share of detected changed elements that overlap a ground-truth changed element of the frame.

    A detection is a predicted element with score ≥ ε flagged with the change; it is localised at θ if its polygon
    IoU with a ground-truth changed element of the same frame and class reaches θ. `counted` (default all) selects
    the ground-truth elements that count (e.g. the visible ones).
    """
    truth = _flags(target, change) if counted is None else _flags(target, change) & counted
    det = np.nonzero((pred.score >= epsilon) & _flags(pred, change))[0]
    gt = np.nonzero(truth)[0]
    det_frame, gt_frame = pred.frame_index()[det], target.frame_index()[gt]
    # All (detection, gt) pairs of the same frame and class.
    pairs_det, pairs_gt = [], []
    for f in np.intersect1d(det_frame, gt_frame):
        d, g = det[det_frame == f], gt[gt_frame == f]
        dd, gg = np.meshgrid(d, g, indexing="ij")
        same = pred.kind[dd] == target.kind[gg]
        pairs_det.append(dd[same])
        pairs_gt.append(gg[same])
    best = np.zeros(len(pred))
    if pairs_det:
        pd_, pg = np.concatenate(pairs_det), np.concatenate(pairs_gt)
        a, b = outlines(pred.points[pd_]), outlines(target.points[pg])
        union = shapely.area(shapely.union(a, b))
        iou = np.where(union > 0, shapely.area(shapely.intersection(a, b)) / np.maximum(union, 1e-12), 0.0)
        np.maximum.at(best, pd_, iou)
    changed_frames = frame_has(target, truth)
    in_changed = changed_frames[det_frame]
    out = {}
    for theta in thetas:
        hit = best[det] >= theta
        out[theta] = {
            "acc_loca": float(hit.mean()) if len(det) else None,
            "acc_loca_c": float(hit[in_changed].mean()) if in_changed.any() else None,
            "detections": len(det),
            "detections_in_changed_frames": int(in_changed.sum()),
        }
    return out


class DetectionAP:
    """AP of selected predictions against selected ground truth, per class; pair distances computed once."""

    def __init__(self, target: FrameElements, pred: FrameElements) -> None:
        self.target, self.pred = target, pred
        self.index = {}
        for kind in (LANE, PED_CROSSING):
            gt_idx, pred_idx = np.nonzero(target.kind == kind)[0], np.nonzero(pred.kind == kind)[0]
            gt_frames, pred_frames = target.frame_index()[gt_idx], pred.frame_index()[pred_idx]
            pairs = pair_distances(
                target.points[gt_idx],
                gt_frames,
                pred.points[pred_idx],
                pred_frames,
                lanes=kind == LANE,
                max_threshold=max(THRESHOLDS[kind]),
            )
            self.index[kind] = (gt_idx, pred_idx, gt_frames, pred_frames, pairs)

    def __call__(self, gt_select: NDArray[np.bool_], pred_select: NDArray[np.bool_]) -> dict[str, dict[str, Any]]:
        """Per class name: `ap` (mean over the class's thresholds) and the numbers of `gt` and `predictions` taking
        part (with neither, the devkit's rule gives AP 1)."""
        out = {}
        for kind, (gt_idx, pred_idx, _, pred_frames, pairs) in self.index.items():
            ap = average_precision(
                pairs,
                gt_select[gt_idx],
                pred_frames,
                pred_select[pred_idx],
                self.pred.score[pred_idx],
                THRESHOLDS[kind],
                self.target.num_frames,
            )
            out[KIND_NAMES[kind]] = {
                "ap": float(ap.mean()),
                "gt": int(gt_select[gt_idx].sum()),
                "predictions": int(pred_select[pred_idx].sum()),
            }
        return out


@dataclass(frozen=True)
class ReportRow:
    """One row of an evaluation report (`docs/format.md`, "Evaluation report"; looked up with
    `exelmap.eval.evaluate.pick`).

    Args:
        strategy: "a"–"i" (the paper's), "j" (log-level events).
        modality: "SF" (single frame), "MF" (multi frame, per log), "log" ((j)).
        change: a `CHANGE_TYPES` name ("all", "insertion", ...), or None ((i): the updated map).
        object: the class name of AP and event rows, else None.
        epsilon: the score threshold ε, or None.
        theta: the IoU threshold θ, or None.
        metrics: the row's values (`accuracies`, `localisation`, `DetectionAP` or event metrics).
    """

    strategy: str
    modality: str | None
    change: str | None
    object: str | None
    epsilon: float | None
    theta: float | None
    metrics: dict[str, Any]


def all_strategies(
    target: FrameElements,
    pred: FrameElements,
    log_of_frame: NDArray[np.int64],
    config: EvalConfig,
    visible: NDArray[np.bool_] | None = None,
) -> list[ReportRow]:
    """Every row of the report: strategies (a)–(i).

    Args:
        visible: `(N,)` camera visibility of the target's elements; with `config.visible_only`, (a)–(f) count only
            the visible ground-truth changes.
    """
    if config.visible_only and visible is None:
        raise ValueError("visible_only needs the targets' camera visibility")
    counted = visible if config.visible_only else None
    rows = []
    num_logs = int(log_of_frame.max(initial=-1)) + 1

    def per_log(frame_flags: NDArray[np.bool_]) -> NDArray[np.bool_]:
        return np.bincount(log_of_frame[frame_flags], minlength=num_logs) > 0

    for change in CHANGE_TYPES:
        sf, mf = ("a", "b") if change == ALL else ("c", "d")
        truth = frame_has(target, _flags(target, change) if counted is None else _flags(target, change) & counted)
        for eps in config.epsilons:
            predicted = frame_has(pred, (pred.score >= eps) & _flags(pred, change))
            rows.append(ReportRow(sf, "SF", change, None, eps, None, accuracies(predicted, truth, log_of_frame)))
            logs = np.arange(num_logs)
            rows.append(
                ReportRow(mf, "MF", change, None, eps, None, accuracies(per_log(predicted), per_log(truth), logs))
            )
    for change in CHANGE_TYPES:
        strategy = "e" if change == ALL else "f"
        for theta, metrics in localisation(target, pred, change, config.loc_epsilon, config.thetas, counted).items():
            rows.append(ReportRow(strategy, "SF", change, None, config.loc_epsilon, theta, metrics))
    variants = [
        *(
            ("g" if change == ALL else "h", change, _flags(target, change), _flags(pred, change))
            for change in CHANGE_TYPES
        ),
        (
            "i",
            None,
            ~target.flagged(Change.DELETED),
            ~pred.flagged(Change.DELETED),
        ),  # updated map against the current map
    ]
    detection_ap = DetectionAP(target, pred)
    for strategy, change, gt_select, pred_select in variants:
        for obj, metrics in detection_ap(gt_select, pred_select).items():
            rows.append(ReportRow(strategy, "SF", change, obj, None, None, metrics))
    return rows
