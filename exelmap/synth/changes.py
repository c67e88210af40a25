"""Element-level map changes of one log, and the change map they define.

Vocabulary (the network's view): the **stale** map is the prior the vehicle carries; the **current** map is the
world as it is now. The change map labels every element of either map:

- 0 unchanged: in both maps;
- 1 inserted: in the current map only (the world has it, the prior lacks it: insert it into the map);
- 2 deleted: in the stale map only (the prior has it, the world no longer does: delete it from the map);
- 3 marking: in both maps, with another boundary type on one side or both (repaint it in the map).

A log's prepared map M is one of the two maps and the changes say how the other differs:

| change | source | M is | other map |
|---|---|---|---|
| random crossing deletion | random | current | stale = M − crossing → crossing inserted |
| manual crossing insertion (GeoJSON edit) | manual | current | stale = M + crossing → crossing deleted |
| TbV `insert_crosswalk` | tbv | stale | current = M + polygon → polygon inserted |
| TbV `delete_crosswalk` | tbv | stale | current = M − matched crossing → crossing deleted |
| random boundary flip, solid ↔ dashed (`exelmap.synth.marking`) | random | current | stale = M retyped → marking |
| manual boundary retype (GeoJSON edit) | manual | current | stale = M retyped → marking |

All changes are applied in the city frame, so every frame of the log sees the same stale map.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace

import numpy as np
import shapely
from av2.map.map_primitives import Polyline
from av2.map.pedestrian_crossing import PedestrianCrossing
from numpy.typing import NDArray

from exelmap.data.change import LEFT_SIDE, RIGHT_SIDE, Change
from exelmap.data.elements import PED_CROSSING, MapElements
from exelmap.data.resegment import crossing_elements


@dataclass
class LogChanges:
    """How the other map differs from the log's prepared map M.

    Args:
        remove_from_stale: ids of M's elements missing from the stale map (labelled inserted).
        remove_from_current: ids of M's elements missing from the current map (labelled deleted).
        add_to_stale: new elements only in the stale map (labelled deleted).
        add_to_current: new elements only in the current map (labelled inserted).
        stale_types: id of an element of M → its `(left, right)` boundary types in the stale map (labelled marking
            where they differ from M's).
        source: element id → "random", "manual" or "tbv".
    """

    remove_from_stale: list[int] = field(default_factory=list)
    remove_from_current: list[int] = field(default_factory=list)
    add_to_stale: list[MapElements] = field(default_factory=list)
    add_to_current: list[MapElements] = field(default_factory=list)
    stale_types: dict[int, tuple[int, int]] = field(default_factory=dict)
    source: dict[int, str] = field(default_factory=dict)


@dataclass(frozen=True)
class ChangeMap:
    """The union of the stale and current maps with a change label per element.

    Args:
        elements: all elements of either map (city frame), with their current boundary types: M first, then the
            added ones.
        change: `(U,)` int8 `Change` labels.
        stale_left_type, stale_right_type: `(U,)` int8 boundary types in the stale map (those of `elements` except
            on MARKING elements).
    """

    elements: MapElements
    change: NDArray[np.int8]
    stale_left_type: NDArray[np.int8]
    stale_right_type: NDArray[np.int8]

    @property
    def in_stale(self) -> NDArray[np.bool_]:
        """Elements of the stale map (the prior)."""
        return self.change != Change.INSERTED

    @property
    def changed_sides(self) -> NDArray[np.int8]:
        """`(U,)` int8 which boundaries changed type (`LEFT_SIDE` | `RIGHT_SIDE` bits; 0 unless MARKING)."""
        left = (self.stale_left_type != self.elements.left_type) * LEFT_SIDE
        right = (self.stale_right_type != self.elements.right_type) * RIGHT_SIDE
        return (left | right).astype(np.int8)

    def stale_typed(self) -> MapElements:
        """All elements with their stale-map boundary types."""
        return replace(self.elements, left_type=self.stale_left_type, right_type=self.stale_right_type)

    def stale_map(self) -> MapElements:
        return self.stale_typed().take(np.nonzero(self.in_stale)[0])


def apply_changes(prepared: MapElements, changes: LogChanges) -> ChangeMap:
    """Combine a log's prepared map and its changes into the change map (see module docstring)."""
    added = [*changes.add_to_stale, *changes.add_to_current]
    union = MapElements.concatenate([prepared, *added]) if added else prepared
    change = np.zeros(len(union), dtype=np.int8)
    change[np.isin(union.element_id, changes.remove_from_stale)] = Change.INSERTED
    change[np.isin(union.element_id, changes.remove_from_current)] = Change.DELETED
    for part, label in [(p, Change.DELETED) for p in changes.add_to_stale] + [
        (p, Change.INSERTED) for p in changes.add_to_current
    ]:
        change[np.isin(union.element_id, part.element_id)] = label
    stale_left, stale_right = union.left_type.copy(), union.right_type.copy()
    if changes.stale_types:
        position = {int(e): i for i, e in enumerate(union.element_id)}
        unknown = [e for e in changes.stale_types if e not in position]
        if unknown:
            raise ValueError(f"retyped element {unknown[0]} is not in the map")
        index = np.asarray([position[e] for e in changes.stale_types], np.int64)
        if (change[index] != Change.UNCHANGED).any():
            raise ValueError(f"element {union.element_id[index][change[index] != 0][0]} is retyped and also changed")
        types = np.asarray(list(changes.stale_types.values()), np.int8).reshape(-1, 2)
        stale_left[index], stale_right[index] = types[:, 0], types[:, 1]
        retyped = (stale_left != union.left_type) | (stale_right != union.right_type)
        change[retyped] = Change.MARKING
    return ChangeMap(elements=union, change=change, stale_left_type=stale_left, stale_right_type=stale_right)


def choose_deletions(
    elements: MapElements,
    visible_ids: NDArray[np.int64],
    rng: np.random.Generator,
    rate: float | None,
    per_log: int | None,
) -> list[int]:
    """Crossings to delete at random, only among those visible in at least one frame.

    With `rate`, each visible crossing is chosen with that probability; with `per_log`, exactly
    `min(per_log, n_visible)` of them are chosen. Candidates are taken in id order, so the result depends only on
    the map, the visibility and the generator's state.
    """
    candidates = np.sort(
        elements.element_id[(elements.kind == PED_CROSSING) & np.isin(elements.element_id, visible_ids)]
    )
    if rate is not None:
        return candidates[rng.random(len(candidates)) < rate].tolist()
    k = min(per_log or 0, len(candidates))
    return np.sort(rng.choice(candidates, size=k, replace=False)).tolist() if k else []


def polygon_crossing(corners: NDArray[np.float64], element_id: int) -> MapElements:
    """A crossing element from a `(4, 3)` city-frame polygon; its two longer opposite sides are the edges."""
    c = np.asarray(corners, dtype=np.float64)
    sides = np.linalg.norm(np.roll(c[:, :2], -1, axis=0) - c[:, :2], axis=1)  # c0c1, c1c2, c2c3, c3c0
    if sides[0] + sides[2] >= sides[1] + sides[3]:
        edge1, edge2 = c[[0, 1]], c[[3, 2]]
    else:
        edge1, edge2 = c[[1, 2]], c[[0, 3]]
    crossing = PedestrianCrossing(id=element_id, edge1=Polyline.from_array(edge1), edge2=Polyline.from_array(edge2))
    return crossing_elements({element_id: crossing})


def polygon_iou(a: shapely.Geometry, b: shapely.Geometry) -> float:
    """Intersection over union of two polygons (0 when either is empty)."""
    union = shapely.area(shapely.union(a, b))
    return float(shapely.area(shapely.intersection(a, b)) / union) if union > 0 else 0.0


def log_rng(seed: int, log_id: str) -> np.random.Generator:
    """A generator that depends only on the seed and the log, not on the order logs are processed in."""
    digest = int.from_bytes(hashlib.sha256(log_id.encode()).digest()[:8], "little")
    return np.random.default_rng([seed, digest])


def new_element_ids(existing: NDArray[np.int64], count: int) -> list[int]:
    """`count` ids above every existing id (added elements never collide with AV2 ids)."""
    start = int(existing.max(initial=0)) + 1
    return list(range(start, start + count))
