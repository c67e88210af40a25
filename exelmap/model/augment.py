"""Online prior changes: synthetic crossing changes drawn afresh for every training sample.

The pairs hold a few changes per log, so most crossings a model sees in training never change, and the change heads
learn from a handful of examples. For each training sample, each of the pairs' own changes may be undone (chance
`undo`): an inserted element goes back into the prior (unchanged), a deleted one leaves prior and target. The same
images then come with the change and without it, and the share of fake crossings in the priors stays low, as in
real stale maps, so "no evidence" is not learnt to mean "deleted". Then each unchanged crossing of the prior may be:

- dropped (chance `drop`): gone from the prior, so the target marks it inserted (painted, not mapped);
- moved (chance `move`): shifted along its road by 6–20 m either way in the prior, so the target marks the painted
  one inserted and the moved one deleted (mapped, not painted). Only crossings the field of view does not cut are
  moved, and a move is kept only where the moved crossing lies wholly inside the field of view and at least
  `CLEARANCE_M` from every crossing of the frame; moving (not copying) keeps "two crossings close together" from
  telling which is fake.

Both are what a stale map does in reality (TbV's crossing changes), and neither can be told from the prior alone:
only the camera images show where paint is. The draws come from `(seed, epoch, frame)`, so a resumed run sees the
same samples. Evaluation data is never augmented.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import shapely
from numpy.typing import NDArray

from exelmap.data.change import Change
from exelmap.data.elements import PED_CROSSING
from exelmap.data.predictions import outlines

MOVE_M = (6.0, 20.0)
CLEARANCE_M = 1.0
EDGE_M = 1e-3


@dataclass(frozen=True)
class FrameMaps:
    """One frame's prior and target in the ego frame (x forward, y left, z up; metres).

    Args:
        prior_points: `(M, 3, P, 3)` centerline, left, right of the stale-map elements.
        prior_types: `(M, 2)` left / right boundary types.
        prior_kind: `(M,)` element class.
        prior_ids: `(M,)` element ids.
        target_points: `(T, 3, P, 3)` the change map's elements.
        target_types: `(T, 2)`.
        target_kind: `(T,)`.
        target_change: `(T,)` 0 unchanged, 1 inserted, 2 deleted.
        target_ids: `(T,)` element ids (-1 for elements made here).
    """

    prior_points: NDArray[np.float64]
    prior_types: NDArray[np.int64]
    prior_kind: NDArray[np.int8]
    prior_ids: NDArray[np.int64]
    target_points: NDArray[np.float64]
    target_types: NDArray[np.int64]
    target_kind: NDArray[np.int8]
    target_change: NDArray[np.int64]
    target_ids: NDArray[np.int64]


def augment_frame(
    maps: FrameMaps, drop: float, move: float, undo: float, fov: tuple[float, float], rng: np.random.Generator
) -> FrameMaps:
    """Undo the pairs' changes, then drop and move unchanged prior crossings of one frame (see module docstring)."""
    if undo > 0:
        maps = _undo(maps, undo, rng)
    if drop <= 0 and move <= 0:
        return maps
    change_of = dict(zip(maps.target_ids.tolist(), maps.target_change.tolist(), strict=True))
    row_of = {e: k for k, e in enumerate(maps.target_ids.tolist())}
    candidates = [
        i
        for i, (kind, e) in enumerate(zip(maps.prior_kind.tolist(), maps.prior_ids.tolist(), strict=True))
        if kind == PED_CROSSING and change_of.get(e) == Change.UNCHANGED
    ]
    if not candidates:
        return maps
    draws = rng.random(len(candidates))
    keep = np.ones(len(maps.prior_ids), dtype=bool)
    prior_points = maps.prior_points.copy()
    change = maps.target_change.copy()
    new_points = []
    crossings = list(outlines(maps.target_points[maps.target_kind == PED_CROSSING]))
    for i, u in zip(candidates, draws.tolist(), strict=True):
        row = row_of[int(maps.prior_ids[i])]
        if u < drop:
            keep[i] = False
            change[row] = Change.INSERTED
        elif u < drop + move:
            moved = _moved(maps.prior_points[i], crossings, fov, rng)
            if moved is None:
                continue
            prior_points[i] = moved
            change[row] = Change.INSERTED
            new_points.append(moved)
            crossings.append(outlines(moved[None])[0])
    if keep.all() and not new_points:
        return maps
    k = len(new_points)
    return replace(
        maps,
        prior_points=prior_points[keep],
        prior_types=maps.prior_types[keep],
        prior_kind=maps.prior_kind[keep],
        prior_ids=maps.prior_ids[keep],
        target_points=np.concatenate([maps.target_points, np.asarray(new_points).reshape(k, *prior_points.shape[1:])]),
        target_types=np.concatenate([maps.target_types, np.zeros((k, 2), maps.target_types.dtype)]),
        target_kind=np.concatenate([maps.target_kind, np.full(k, PED_CROSSING, maps.target_kind.dtype)]),
        target_change=np.concatenate([change, np.full(k, Change.DELETED, change.dtype)]),
        target_ids=np.concatenate([maps.target_ids, np.full(k, -1, maps.target_ids.dtype)]),
    )


def _undo(maps: FrameMaps, chance: float, rng: np.random.Generator) -> FrameMaps:
    """Each changed element of the target, with `chance`: inserted → put into the prior; deleted → removed."""
    undone = (maps.target_change != Change.UNCHANGED) & (rng.random(len(maps.target_change)) < chance)
    if not undone.any():
        return maps
    restore = undone & (maps.target_change == Change.INSERTED)
    remove = undone & (maps.target_change == Change.DELETED)
    keep_prior = ~np.isin(maps.prior_ids, maps.target_ids[remove])
    change = np.where(restore, Change.UNCHANGED, maps.target_change)
    keep = ~remove
    return FrameMaps(
        prior_points=np.concatenate([maps.prior_points[keep_prior], maps.target_points[restore]]),
        prior_types=np.concatenate([maps.prior_types[keep_prior], maps.target_types[restore]]),
        prior_kind=np.concatenate([maps.prior_kind[keep_prior], maps.target_kind[restore]]),
        prior_ids=np.concatenate([maps.prior_ids[keep_prior], maps.target_ids[restore]]),
        target_points=maps.target_points[keep],
        target_types=maps.target_types[keep],
        target_kind=maps.target_kind[keep],
        target_change=change[keep],
        target_ids=maps.target_ids[keep],
    )


def _moved(
    points: NDArray[np.float64], crossings: list[shapely.Polygon], fov: tuple[float, float], rng: np.random.Generator
) -> NDArray[np.float64] | None:
    """`points` `(3, P, 3)` of a crossing shifted along its road, or None where the shift leaves the field of view
    or comes within `CLEARANCE_M` of one of `crossings` (the frame's crossings, this one's painted place included)."""
    if np.any(np.abs(points[..., 0]) >= fov[0] - EDGE_M) or np.any(np.abs(points[..., 1]) >= fov[1] - EDGE_M):
        return None  # cut by the field of view: moved inside it, the cut would give it away
    along = points[1, :, :2].mean(0) - points[2, :, :2].mean(0)  # the edges' separation runs along the road
    norm = np.linalg.norm(along)
    if norm < 1e-6:
        return None
    moved = points.copy()
    moved[..., :2] += rng.uniform(*MOVE_M) * rng.choice([-1.0, 1.0]) * along / norm
    if np.any(np.abs(moved[..., 0]) > fov[0]) or np.any(np.abs(moved[..., 1]) > fov[1]):
        return None
    if crossings and np.any(shapely.distance(outlines(moved[None])[0], np.asarray(crossings)) < CLEARANCE_M):
        return None
    return moved
