"""Export to the OpenLane-V2 devkit's dict format (`exelmap export openlanev2`), so its own evaluation can be run.

The devkit (`openlanev2.lanesegment.evaluation.evaluate(ground_truth, predictions)`) takes dicts keyed by a frame
token `(split, segment_id, timestamp)`:

    ground_truth[token]["annotation"] = {"lane_segment": [...], "area": [...], "traffic_element": [],
                                         "topology_lsls": (N, N), "topology_lste": (N, 0)}
    predictions["results"][token]["predictions"] = the same, each element with a float32 "confidence"

A lane segment is `{"id", "centerline", "left_laneline", "right_laneline"}` ((10, 3) arrays each, plus
`left_laneline_type`, `right_laneline_type`, `is_intersection_or_connector`); a crossing is an area
`{"id", "category": 1, "points"}` whose points are its two edges (left then right), 10 points each.
The export holds the updated map (predicted elements not flagged deleted) against the current map (target elements
that are not deletions): the devkit's mAP is then strategy (i). The pickle is
`{"ground_truth": ..., "predictions": ... or None}`.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from exelmap.data.change import Change
from exelmap.data.dataset import PairsDataset, load_pairs
from exelmap.data.elements import LANE
from exelmap.data.outputs import check_output_file, temporary_path
from exelmap.data.predictions import FrameElements, read_predictions
from exelmap.eval.distance import area_points


def devkit_annotations(
    tokens: list[tuple[str, str, str]], e: FrameElements, select: NDArray[np.bool_], confidence: bool
) -> dict[tuple[str, str, str], dict[str, Any]]:
    """Per token, the devkit annotation dict of the selected elements (with `confidence` for predictions)."""
    out = {}
    for f, token in enumerate(tokens):
        lanes, areas = [], []
        for i in range(e.frame_offsets[f], e.frame_offsets[f + 1]):
            if not select[i]:
                continue
            if e.kind[i] == LANE:
                item = {
                    "id": len(lanes),
                    "centerline": e.points[i, 0],
                    "left_laneline": e.points[i, 1],
                    "right_laneline": e.points[i, 2],
                    "left_laneline_type": int(e.left_type[i]),
                    "right_laneline_type": int(e.right_type[i]),
                    "is_intersection_or_connector": False,
                }
                lanes.append(item)
            else:
                item = {"id": len(areas), "category": 1, "points": area_points(e.points[i : i + 1])[0]}
                areas.append(item)
            if confidence:
                item["confidence"] = np.float32(e.score[i])
        out[token] = {
            "lane_segment": lanes,
            "area": areas,
            "traffic_element": [],
            "topology_lsls": np.zeros((len(lanes), len(lanes)), dtype=np.float32),
            "topology_lste": np.zeros((len(lanes), 0), dtype=np.float32),
        }
    return out


def devkit_dicts(
    tokens: list[tuple[str, str, str]],
    target: FrameElements,
    target_select: NDArray[np.bool_],
    pred: FrameElements | None,
    pred_select: NDArray[np.bool_] | None,
) -> tuple[dict[Any, Any], dict[str, Any] | None]:
    """`(ground_truth, predictions)` in the devkit's format."""
    gt = {t: {"annotation": a} for t, a in devkit_annotations(tokens, target, target_select, False).items()}
    if pred is None:
        return gt, None
    results = {t: {"predictions": a} for t, a in devkit_annotations(tokens, pred, pred_select, True).items()}
    return gt, {"results": results}


def export_openlanev2(pairs: Path, out: Path, predictions: Path | None = None) -> int:
    """Write the pairs' current map (and the predictions' updated map) as a devkit pickle; returns frames.

    Raises:
        UsageError: an `out` that is an input, inside one, or an existing file other than a `.pkl` pickle.
    """
    out = Path(out)
    check_output_file(out, [pairs, predictions], is_ours=out.suffix == ".pkl")
    data = load_pairs(pairs)
    dataset = PairsDataset(pairs)
    tokens = [(dataset.split(log_id) or "val", log_id, str(ts)) for log_id, ts in data.frames]
    pred = (
        read_predictions(predictions, data.frames, data.num_points, log_digests=data.log_digests).elements
        if predictions
        else None
    )
    gt, preds = devkit_dicts(
        tokens,
        data.target,
        ~data.target.flagged(Change.DELETED),
        pred,
        None if pred is None else ~pred.flagged(Change.DELETED),
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(out)
    try:
        with tmp.open("wb") as f:
            pickle.dump({"ground_truth": gt, "predictions": preds}, f)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return len(tokens)
