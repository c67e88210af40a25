"""The updated map seen from every frame: a log's accepted changes, cropped back into each frame's field of view.

`exelmap update` decides each change once per log, from every frame that sees the element. Written in the
predictions interchange format (`UPDATE_DIR/predictions.parquet`), that one answer per element becomes a frame-level
prediction that `evaluate` scores with the strategies (a)–(i), beside the network's own frame-level output:

- Every piece of the frame's stale map (the pairs' `prior`) is kept with score 1, as the pass-through baseline
  keeps it; a piece of an element whose deletion is accepted is flagged deleted (p_delete 1), one whose marking
  change is accepted is flagged (p_marking 1) with its new boundary types, as are the copies of that painted line
  in the neighbouring lanes that the updated AV2 map retypes with it.
- Every accepted insertion is cropped from the city frame into each frame with prepare's own field-of-view code
  (`exelmap.data.fov.crop_to_fov`: the same clipping, resampling, minimum length and crossing orientation as the
  ground truth), flagged inserted (p_insert 1), with its fused confidence as its score.
- Lane insertions and deletions are in the frames too, though the updated AV2 map only reports them.

So a log without accepted changes gives exactly the pass-through prediction, and the updated map's AP (i) ranks
the new elements after the stale ones, by their confidence.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from exelmap.data.change import Change
from exelmap.data.elements import MapElements
from exelmap.data.fov import crop_to_fov
from exelmap.data.predictions import FrameElements, merge_frames, passthrough, probabilities
from exelmap.update.fusion import FusedChange


def inserted_elements(insertions: list[FusedChange]) -> MapElements:
    """Fused insertions as city-frame `MapElements`, one rung per fused point (ids: the updated map's)."""
    n = len(insertions)
    points = np.asarray([c.points for c in insertions], np.float64).reshape(n, 3, -1, 3)
    rungs = points.shape[2]
    return MapElements(
        element_id=np.asarray([c.element_id for c in insertions], np.int64),
        kind=np.asarray([c.kind for c in insertions], np.int8),
        left_type=np.zeros(n, np.int8),
        right_type=np.zeros(n, np.int8),
        is_intersection=np.zeros(n, bool),
        lane_type=np.full(n, None, dtype=object),
        source_ids=[[] for _ in range(n)],
        successors=[[] for _ in range(n)],
        offsets=np.arange(n + 1, dtype=np.int64) * rungs,
        left=points[:, 1].reshape(-1, 3),
        right=points[:, 2].reshape(-1, 3),
    )


def updated_frames(
    prior: FrameElements,
    prior_ids: NDArray[np.int64],
    city_SE3_ego: NDArray[np.float64],
    accepted: list[FusedChange],
    retyped: dict[tuple[int, int], int],
    stale_ids: NDArray[np.int64],
    fov: tuple[float, float],
    min_length: float,
) -> FrameElements:
    """One log's updated map per frame, as predictions (module docstring).

    Args:
        prior: the log's frames' stale-map pieces (ego frame); `prior_ids` `(N,)` their stale element ids.
        city_SE3_ego: `(F, 4, 4)` poses of the same frames.
        accepted: the log's accepted fused changes (insertions with their updated-map ids).
        retyped: `(stale row, side index)` → new boundary type, every boundary the accepted marking changes
            retype (`exelmap.update.update.marking_boundaries`); `stale_ids` `(E,)` the stale element id of each row.
        fov: `(fov_x, fov_y)` half extents of the field of view; `min_length` prepare's shortest piece.
    """
    kept = passthrough(prior)
    deleted = np.isin(prior_ids, [c.element_id for c in accepted if c.change == Change.DELETED])
    types = np.stack([kept.left_type, kept.right_type], axis=1)  # (N, 2), copied
    marked = np.zeros(len(prior), bool)
    for (row, side), new_type in retyped.items():
        pieces = prior_ids == stale_ids[row]
        types[pieces, side] = new_type
        marked |= pieces
    kept = replace(
        kept,
        left_type=types[:, 0].copy(),
        right_type=types[:, 1].copy(),
        p_change=probabilities(len(kept), p_delete=deleted.astype(np.float32), p_marking=marked.astype(np.float32)),
        changed_sides=np.zeros(len(kept), np.int8),
    )
    insertions = [c for c in accepted if c.change == Change.INSERTED]
    if not insertions:
        return kept
    new = inserted_elements(insertions)
    crops = crop_to_fov(new, city_SE3_ego, fov[0], fov[1], prior.points.shape[2], min_length)
    n = len(crops)
    confidence = np.asarray([c.confidence for c in insertions], np.float32)
    added = FrameElements(
        frame_offsets=crops.frame_offsets,
        kind=new.kind[crops.element_index],
        points=np.stack([crops.centerline, crops.left, crops.right], axis=1),
        left_type=np.zeros(n, np.int8),
        right_type=np.zeros(n, np.int8),
        score=confidence[crops.element_index],
        p_change=probabilities(n, p_insert=1.0),
        changed_sides=np.zeros(n, np.int8),
    )
    return merge_frames(kept, added)
