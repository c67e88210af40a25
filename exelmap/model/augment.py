"""Online prior changes: synthetic crossing and boundary-type changes drawn afresh for every training sample.

The pairs hold a few changes per log, so most crossings a model sees in training never change, and the change heads
learn from a handful of examples. For each training sample, each of the pairs' own changes may be undone (chance
`undo`): an inserted element goes back into the prior (unchanged), a deleted one leaves prior and target, a retyped
one gets its current types back in the prior. The same
images then come with the change and without it, and the share of fake crossings in the priors stays low, as in
real stale maps, so "no evidence" is not learnt to mean "deleted". Then:

- each unchanged crossing of the prior may be dropped (chance `drop`): gone from the prior, so the target marks it
  inserted (painted, not mapped);
- each fake candidate of the frame may be added (chance `fake`): a crossing placed by the rule of crossing
  proposals (`exelmap.synth.propose.place_crossings`, the rule the demo world's own crossings follow too), clear
  of every crossing of the log and cropped to the field of view as `prepare` crops. It enters the prior, and the
  target marks it deleted (mapped, not painted);
- each painted line of the frame's prior may be flipped (chance `flip`), solid ↔ dashed, on every copy of it (the
  groups of `exelmap.synth.marking.shared_copies` of the log's stale map, all of whose elements are unchanged):
  the prior has the other type, the target marks those elements as a marking change.

All are what a stale map does in reality (TbV's crossing changes), and neither can be told from the prior alone:
a fake is drawn from the distribution real crossings are drawn from, so only the camera images show where paint
is. The draws come from `(seed, epoch, frame)`, so a resumed run sees the same samples. Evaluation data is never
augmented.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from exelmap.data.change import Change
from exelmap.data.elements import PED_CROSSING
from exelmap.data.marks import DASHED, SOLID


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
        target_change: `(T,)` `Change` labels.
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


FlipGroup = tuple[NDArray[np.int64], NDArray[np.int64]]  # element ids and sides (0 left, 1 right) of one line


def augment_frame(
    maps: FrameMaps,
    drop: float,
    fake: float,
    undo: float,
    flip: float,
    fakes: NDArray[np.float64],
    lines: list[FlipGroup],
    rng: np.random.Generator,
) -> FrameMaps:
    """Undo the pairs' changes, drop unchanged prior crossings, flip painted lines and add fake crossings to one
    frame (module docstring).

    Args:
        fakes: `(K, 3, P, 3)` the frame's fake candidates (ego frame), clear of every crossing of the log.
        lines: the painted lines of the log that may be flipped, each its copies.
    """
    if undo > 0:
        maps = _undo(maps, undo, rng)
    if flip > 0 and lines:
        maps = _flip(maps, flip, lines, rng)
    keep = np.ones(len(maps.prior_ids), dtype=bool)
    change = maps.target_change
    if drop > 0:
        change_of = dict(zip(maps.target_ids.tolist(), maps.target_change.tolist(), strict=True))
        row_of = {e: k for k, e in enumerate(maps.target_ids.tolist())}
        candidates = [
            i
            for i, (kind, e) in enumerate(zip(maps.prior_kind.tolist(), maps.prior_ids.tolist(), strict=True))
            if kind == PED_CROSSING and change_of.get(e) == Change.UNCHANGED
        ]
        dropped = [i for i, u in zip(candidates, rng.random(len(candidates)).tolist(), strict=True) if u < drop]
        if dropped:
            keep[dropped] = False
            change = change.copy()
            change[[row_of[int(maps.prior_ids[i])] for i in dropped]] = Change.INSERTED
    added = fakes[rng.random(len(fakes)) < fake] if fake > 0 and len(fakes) else fakes[:0]
    if keep.all() and not len(added) and change is maps.target_change:
        return maps
    k = len(added)
    return FrameMaps(
        prior_points=np.concatenate([maps.prior_points[keep], added]),
        prior_types=np.concatenate([maps.prior_types[keep], np.zeros((k, 2), maps.prior_types.dtype)]),
        prior_kind=np.concatenate([maps.prior_kind[keep], np.full(k, PED_CROSSING, maps.prior_kind.dtype)]),
        prior_ids=np.concatenate([maps.prior_ids[keep], np.full(k, -1, maps.prior_ids.dtype)]),
        target_points=np.concatenate([maps.target_points, added]),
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
    retyped = undone & (maps.target_change == Change.MARKING)
    keep_prior = ~np.isin(maps.prior_ids, maps.target_ids[remove])
    change = np.where(restore | retyped, Change.UNCHANGED, maps.target_change)
    keep = ~remove
    # A retyped element's prior pieces get the target's (current) types back: pieces of one element share them.
    prior_types = maps.prior_types.copy()
    ids, types = maps.target_ids[retyped], maps.target_types[retyped]
    back = np.isin(maps.prior_ids, ids)
    prior_types[back] = types[np.searchsorted(ids, maps.prior_ids[back], sorter=np.argsort(ids))]
    return FrameMaps(
        prior_points=np.concatenate([maps.prior_points[keep_prior], maps.target_points[restore]]),
        prior_types=np.concatenate([prior_types[keep_prior], maps.target_types[restore]]),
        prior_kind=np.concatenate([maps.prior_kind[keep_prior], maps.target_kind[restore]]),
        prior_ids=np.concatenate([maps.prior_ids[keep_prior], maps.target_ids[restore]]),
        target_points=maps.target_points[keep],
        target_types=maps.target_types[keep],
        target_kind=maps.target_kind[keep],
        target_change=change[keep],
        target_ids=maps.target_ids[keep],
    )


def _flip(maps: FrameMaps, chance: float, lines: list[FlipGroup], rng: np.random.Generator) -> FrameMaps:
    """Each line with an element in the prior and none changed by the pairs, with `chance`: solid ↔ dashed on every
    copy in the prior, the target's elements of the line marked MARKING."""
    chosen = [line for line, u in zip(lines, rng.random(len(lines)).tolist(), strict=True) if u < chance]
    changed = maps.target_ids[maps.target_change != Change.UNCHANGED]
    chosen = [
        (ids, sides) for ids, sides in chosen if np.isin(maps.prior_ids, ids).any() and not np.isin(ids, changed).any()
    ]
    if not chosen:
        return maps
    prior_types, change = maps.prior_types.copy(), maps.target_change.copy()
    for ids, sides in chosen:
        for side in (0, 1):
            at = np.isin(maps.prior_ids, ids[sides == side])
            prior_types[at, side] = np.where(prior_types[at, side] == SOLID, DASHED, SOLID)
        change[np.isin(maps.target_ids, ids)] = Change.MARKING
    return replace(maps, prior_types=prior_types, target_change=change)
