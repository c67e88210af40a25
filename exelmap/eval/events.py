"""Strategy (j), exelmap's own beyond the paper: log-level change events.

`exelmap update` fuses the frame-level predictions of a log into change hypotheses in the city frame; the accepted
ones are matched to the ground-truth change events of the log (`PAIRS/changes.parquet`, one row per changed
element, or the TbV labels it was made from). Per log, change type and class, the fused changes in descending
confidence each take the still unmatched event with the highest polygon IoU, if it reaches `EVENT_IOU` (0.1, the
IoU TbV's own labels are matched with in `synth tbv`): a true positive; else a false positive. Unmatched events are
false negatives. Over all logs: precision, recall, F1 and the localisation error (the mean distance between the
centroids of matched pairs, metres).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import shapely

from exelmap.data.change import ALL, CHANGE_TYPES, DETECTED, Change
from exelmap.data.elements import KIND_NAMES
from exelmap.eval.strategies import ReportRow
from exelmap.update.fusion import FusedChange

EVENT_IOU = 0.1


def truth_events(rows: Iterable[dict[str, Any]]) -> list[tuple[str, Change, int, shapely.Polygon]]:
    """`(log_id, change, kind, polygon)` of each row of `changes.parquet` (polygon: closed ring, x y z)."""
    events = []
    for r in rows:
        ring = np.asarray(r["polygon"], dtype=np.float64).reshape(-1, 3)[:, :2]
        events.append(
            (r["log_id"], Change.from_noun(r["type"]), int(r["kind"]), shapely.make_valid(shapely.Polygon(ring)))
        )
    return events


def _iou(a: shapely.Geometry, b: shapely.Geometry) -> float:
    union = a.union(b).area
    return a.intersection(b).area / union if union > 0 else 0.0


def match_events(
    fused: list[FusedChange], events: list[tuple[str, Change, int, shapely.Polygon]], threshold: float = EVENT_IOU
) -> tuple[list[tuple[FusedChange, int | None, float]], set[int]]:
    """Greedy matching: per fused change (descending confidence) its event index (or None) and the centroid
    distance; and the indices of the matched events."""
    taken: set[int] = set()
    out = []
    for change in sorted(fused, key=lambda c: -c.confidence):
        polygon = shapely.make_valid(change.outline())
        best, best_iou = None, threshold
        for k, (log_id, kind_of_change, kind, truth) in enumerate(events):
            if k in taken or log_id != change.log_id or kind_of_change != change.change or kind != change.kind:
                continue
            iou = _iou(polygon, truth)
            if iou >= best_iou:
                best, best_iou = k, iou
        distance = float("nan")
        if best is not None:
            taken.add(best)
            distance = float(polygon.centroid.distance(events[best][3].centroid))
        out.append((change, best, distance))
    return out, taken


def event_rows(fused: list[FusedChange], events: list[tuple[str, Change, int, shapely.Polygon]]) -> list[ReportRow]:
    """Report rows of strategy (j): per change type (`all` too) and class, precision, recall, F1, localisation
    error, and the counts `tp`, `fp`, `fn` they come from. Only accepted changes count."""
    matched, taken = match_events([c for c in fused if c.accepted], events)
    rows = []
    for change_type in CHANGE_TYPES:
        wanted = set(DETECTED) if change_type == ALL else {Change.from_noun(change_type)}
        for kind, name in enumerate(KIND_NAMES):
            mine = [(c, k, d) for c, k, d in matched if c.change in wanted and c.kind == kind]
            tp = sum(k is not None for _, k, _ in mine)
            fp = len(mine) - tp
            fn = sum(1 for k, e in enumerate(events) if e[1] in wanted and e[2] == kind and k not in taken)
            precision = tp / (tp + fp) if tp + fp else None
            recall = tp / (tp + fn) if tp + fn else None
            f1 = None
            if precision is not None and recall is not None:
                f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
            distances = [d for _, k, d in mine if k is not None]
            metrics = {
                "precision": precision,
                "recall": recall,
                "f1": f1,
                "loc_error_m": float(np.mean(distances)) if distances else None,
                "tp": tp,
                "fp": fp,
                "fn": fn,
            }
            rows.append(ReportRow("j", "log", change_type, name, None, EVENT_IOU, metrics))
    return rows
