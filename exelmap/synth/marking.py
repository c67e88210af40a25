"""Boundary-type (lane-marking) changes: a painted boundary of the map that the world shows with another type.

TbV's synthetic changes flip lane boundaries between dashed and solid; so do these. A boundary is one side of a
lane element. AV2 stores a painted line once per lane that it bounds (the left boundary of one lane is the right
boundary of its neighbour, or the left of an opposite lane), so a change retypes every copy of the line together:
the copies are the boundaries that run along it (within `SHARED_TOLERANCE_M` over at least `SHARED_MIN_LENGTH_M`,
or half the shorter one), closed transitively. A stale map that calls one copy solid and the other dashed would
give the change away without any sensor.

`random_flips` draws `per_log` flips among the visible solid and dashed lane boundaries (a boundary without paint,
type 0, has nothing to flip, and a mixed mark, seen solid from one lane and dashed from the other, is left alone);
`retype` applies one named boundary and type (GeoJSON edits, `exelmap.synth.edits`). Both return
`LogChanges.stale_types` entries: M is the current map, the stale map gets the other type.
"""

from __future__ import annotations

from typing import Literal

import networkx as nx
import numpy as np
import shapely
from numpy.typing import NDArray

from exelmap.data.elements import LANE, MapElements
from exelmap.data.marks import DASHED, SOLID

SHARED_TOLERANCE_M = 0.05
SHARED_MIN_LENGTH_M = 1.0
SIDES: tuple[str, ...] = ("left", "right")
FLIPPED = {SOLID: DASHED, DASHED: SOLID}

Boundary = tuple[int, int]  # (element index, side index 0 left / 1 right)


def _boundary_lines(elements: MapElements, lanes: NDArray[np.int64]) -> list[shapely.LineString]:
    """Left then right boundary of each lane in `lanes`, 2D."""
    bounds = [elements.left, elements.right]
    return [
        shapely.LineString(bounds[side][elements.offsets[e] : elements.offsets[e + 1], :2])
        for side in (0, 1)
        for e in lanes
    ]


def shared_copies(elements: MapElements) -> dict[Boundary, list[Boundary]]:
    """Every lane boundary → the boundaries that are copies of the same painted line (itself included)."""
    lanes = np.nonzero(elements.kind == LANE)[0]
    boundaries = [(int(e), side) for side in (0, 1) for e in lanes]
    lines = _boundary_lines(elements, lanes)
    if not lines:
        return {}
    tree = shapely.STRtree(lines)
    a, b = tree.query(lines, predicate="dwithin", distance=SHARED_TOLERANCE_M)
    keep = a < b
    a, b = a[keep], b[keep]
    geometries = np.asarray(lines, dtype=object)
    overlap = shapely.length(shapely.intersection(geometries[b], shapely.buffer(geometries[a], SHARED_TOLERANCE_M)))
    shorter = np.minimum(shapely.length(geometries[a]), shapely.length(geometries[b]))
    shared = overlap >= np.minimum(SHARED_MIN_LENGTH_M, 0.5 * shorter)
    graph = nx.Graph()
    graph.add_nodes_from(range(len(lines)))
    graph.add_edges_from(zip(a[shared].tolist(), b[shared].tolist(), strict=True))
    groups: dict[Boundary, list[Boundary]] = {}
    for component in nx.connected_components(graph):
        members = sorted(boundaries[k] for k in component)
        for k in component:
            groups[boundaries[k]] = members
    return groups


def _types(elements: MapElements) -> NDArray[np.int8]:
    return np.stack([elements.left_type, elements.right_type], axis=1)


def _stale_types(elements: MapElements, changed: dict[Boundary, int]) -> dict[int, tuple[int, int]]:
    """`LogChanges.stale_types` entries for boundaries given their stale-map type."""
    types = _types(elements).astype(np.int64)
    for (e, side), new in changed.items():
        types[e, side] = new
    return {int(elements.element_id[e]): (int(types[e, 0]), int(types[e, 1])) for e in sorted({e for e, _ in changed})}


def random_flips(
    elements: MapElements, visible_ids: NDArray[np.int64], rng: np.random.Generator, per_log: int
) -> dict[int, tuple[int, int]]:
    """Flip `per_log` painted lane boundaries (solid ↔ dashed) visible in at least one frame, with their copies.

    Candidates are taken in (element id, side) order, and a boundary whose copies are already flipped is skipped,
    so the result depends only on the map, the visibility and the generator's state.
    """
    if per_log <= 0:
        return {}
    types = _types(elements)
    groups = shared_copies(elements)
    visible = np.isin(elements.element_id, visible_ids)
    candidates = sorted(
        (b for b in groups if visible[b[0]] and types[b] in FLIPPED),
        key=lambda b: (int(elements.element_id[b[0]]), b[1]),
    )
    changed: dict[Boundary, int] = {}
    flips = 0
    for k in rng.permutation(len(candidates)):
        if flips == per_log:
            break
        group = groups[candidates[k]]
        if group[0] in changed or len({int(types[b]) for b in group}) > 1:
            continue  # flipped already, or a mixed mark (solid from one lane, dashed from the other): left alone
        changed |= {b: FLIPPED[int(types[b])] for b in group}
        flips += 1
    return _stale_types(elements, changed)


def retype(
    elements: MapElements, element: int, side: Literal["left", "right"], stale_type: int
) -> dict[int, tuple[int, int]]:
    """The stale map calls the `side` boundary of element index `element` `stale_type`, and so its copies of the same
    type (the other side of a mixed mark keeps its own)."""
    start = (element, SIDES.index(side))
    types = _types(elements)
    group = [b for b in shared_copies(elements).get(start, [start]) if types[b] == types[start]]
    return _stale_types(elements, {b: stale_type for b in group})
