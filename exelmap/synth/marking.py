"""Boundary-type (lane-marking) changes: a painted boundary of the map that the world shows with another type.

TbV's synthetic changes flip lane boundaries between dashed and solid; so do these. A boundary is one side of a
lane element. AV2 stores a painted line once per lane that it bounds (the left boundary of one lane is the right
boundary of its neighbour, or the left of an opposite lane), so a change retypes every copy of the line together:
the copies are the boundaries that run along it (within `SHARED_TOLERANCE_M` over at least `SHARED_MIN_LENGTH_M`,
or half the shorter one), closed transitively. A stale map that calls one copy solid and the other dashed would
give the change away without any sensor.

`painted_lines` lists the lines that can flip (all copies solid, or all dashed); `random_flips` draws `per_log` of
the visible ones uniformly; `retype` applies one named boundary and type (GeoJSON edits, `exelmap.synth.edits`).
Both return `LogChanges.stale_types` entries: M is the current map, the stale map gets the other type.
"""

from __future__ import annotations

from typing import Literal

import networkx as nx
import numpy as np
import shapely
from numpy.typing import NDArray

from exelmap.data.change import SIDES
from exelmap.data.elements import LANE, MapElements
from exelmap.data.marks import DASHED, SOLID

SHARED_TOLERANCE_M = 0.05
SHARED_MIN_LENGTH_M = 1.0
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


def painted_lines(elements: MapElements, groups: dict[Boundary, list[Boundary]]) -> list[list[Boundary]]:
    """Each painted line of the map once (its copies, from `shared_copies`), in order of its first boundary: the
    groups whose copies are all solid or all dashed. A mixed mark (solid from one lane, dashed from the other) and
    an unpainted boundary (type 0) have nothing to flip."""
    types = _types(elements)
    lines = {tuple(g) for g in groups.values() if len({int(types[b]) for b in g}) == 1 and int(types[g[0]]) in FLIPPED}
    return [list(line) for line in sorted(lines)]


def random_flips(
    elements: MapElements,
    groups: dict[Boundary, list[Boundary]],
    visible_ids: NDArray[np.int64],
    rng: np.random.Generator,
    per_log: int,
    keep: set[int] = frozenset(),
) -> dict[int, tuple[int, int]]:
    """Flip `per_log` painted lines (solid ↔ dashed, every copy), drawn uniformly among those with a copy on an
    element visible in at least one frame and none on an element id in `keep`.

    The result depends only on the map, the visibility and the generator's state.
    """
    if per_log <= 0:
        return {}
    visible = np.isin(elements.element_id, visible_ids)
    candidates = [
        line
        for line in painted_lines(elements, groups)
        if any(visible[e] for e, _ in line) and not any(int(elements.element_id[e]) in keep for e, _ in line)
    ]
    chosen = rng.choice(len(candidates), size=min(per_log, len(candidates)), replace=False) if candidates else []
    types = _types(elements)
    return _stale_types(elements, {b: FLIPPED[int(types[b])] for k in sorted(chosen) for b in candidates[k]})


def retype(
    elements: MapElements,
    groups: dict[Boundary, list[Boundary]],
    element: int,
    side: Literal["left", "right"],
    stale_type: int,
) -> dict[int, tuple[int, int]]:
    """The stale map calls the `side` boundary of element index `element` `stale_type`, and so its copies of the same
    type (the other side of a mixed mark keeps its own)."""
    start = (element, SIDES.index(side))
    types = _types(elements)
    group = [b for b in groups.get(start, [start]) if types[b] == types[start]]
    return _stale_types(elements, {b: stale_type for b in group})
