"""Resegmentation: AV2 lane segments and crossings → `MapElements` (city frame, once per log).

Chains of AV2 lane segments are merged into one element while the connectivity is 1-to-1 and the semantic
attributes stay the same. An edge `a → b` of the lane graph (built from `successors` only: AV2 `predecessors`
lists are incomplete, and successors may name lanes outside the local map) is merged when

- `a` has exactly one successor and it is in the map (a successor outside the map makes `a` a fork at the map
  border, so it is a breakpoint too),
- `b` has exactly one in-map predecessor (`a`), and
- `a` and `b` agree on left and right `LaneMarkType`, `is_intersection` and `lane_type`.

Every fork, merge and attribute change is therefore a breakpoint. A cycle of mergeable edges (a ring road with
no forks, or corrupt successors) is cut before its smallest id. Each element keeps its ordered AV2 `source_ids`
and its `successors` (element ids) in the map.
"""

from __future__ import annotations

from collections.abc import Mapping

import networkx as nx
import numpy as np
from av2.map.lane_segment import LaneSegment
from av2.map.map_api import ArgoverseStaticMap
from av2.map.map_primitives import Polyline
from av2.map.pedestrian_crossing import PedestrianCrossing

from exelmap.data.elements import LANE, PED_CROSSING, MapElements
from exelmap.data.geometry import (
    FloatArray,
    IntArray,
    arc_params,
    interp_ragged,
    offsets_from_counts,
    owners,
)
from exelmap.data.marks import boundary_type
from exelmap.errors import DataError

# Rungs closer than this (metres) at a junction of two merged AV2 segments are the same rung.
_JUNCTION_TOL_M = 1e-6
# Normalised arc-length parameters closer than this are one rung.
_SAME_PARAM = 1e-9


def lane_graph(static_map: ArgoverseStaticMap) -> nx.DiGraph:
    """The lane graph: a node per lane segment id, an edge `a → b` per in-map successor `b` of `a`."""
    lanes = static_map.vector_lane_segments
    graph = nx.DiGraph()
    graph.add_nodes_from(sorted(lanes))
    graph.add_edges_from((a, b) for a in sorted(lanes) for b in lanes[a].successors if b in lanes and b != a)
    return graph


def lane_chains(static_map: ArgoverseStaticMap) -> list[list[int]]:
    """Group the map's lane segment ids into maximal mergeable chains, in driving order (see module docstring)."""
    lanes = static_map.vector_lane_segments
    graph = lane_graph(static_map)

    def attributes(lane: LaneSegment) -> tuple:
        return (lane.left_mark_type, lane.right_mark_type, lane.is_intersection, lane.lane_type)

    merge = nx.DiGraph()
    merge.add_nodes_from(graph.nodes)
    for a in graph.nodes:
        successors = lanes[a].successors
        if len(successors) != 1 or successors[0] not in lanes or successors[0] == a:
            continue
        b = successors[0]
        if graph.in_degree(b) == 1 and attributes(lanes[a]) == attributes(lanes[b]):
            merge.add_edge(a, b)

    chains = []
    for component in nx.weakly_connected_components(merge):
        heads = [n for n in component if merge.in_degree(n) == 0]
        # Each node has at most one mergeable edge in and out, so a component is a path or a cycle.
        head = heads[0] if heads else min(component)
        chain = [head]
        while merge.out_degree(chain[-1]) == 1:
            nxt = next(iter(merge.successors(chain[-1])))
            if nxt == head:
                break
            chain.append(nxt)
        chains.append(chain)
    chains.sort(key=lambda c: c[0])
    return chains


def rung_align(
    left: FloatArray, left_offsets: IntArray, right: FloatArray, right_offsets: IntArray
) -> tuple[FloatArray, FloatArray, IntArray]:
    """Rung-align P pairs of boundaries (two ragged batches of P polylines).

    Each pair gets rungs at the union of its two boundaries' vertex parameters (normalised 2D arc length), so
    both boundaries are straight between consecutive rungs and `left[i]`, `right[i]` correspond.

    Returns:
        `(R, 3)` left and right rung points and `(P + 1,)` rung offsets (at least 2 rungs per pair).
    """
    u_left = arc_params(left, left_offsets, normalized=True)
    u_right = arc_params(right, right_offsets, normalized=True)
    owner = np.concatenate([owners(left_offsets), owners(right_offsets)])
    u = np.concatenate([u_left, u_right])
    order = np.lexsort((u, owner))
    owner, u = owner[order], u[order]
    distinct = np.ones(len(u), dtype=bool)
    distinct[1:] = (owner[1:] != owner[:-1]) | (u[1:] - u[:-1] > _SAME_PARAM)
    owner, u = owner[distinct], u[distinct]
    return (
        interp_ragged(left, left_offsets, u_left, owner, u),
        interp_ragged(right, right_offsets, u_right, owner, u),
        offsets_from_counts(np.bincount(owner, minlength=len(left_offsets) - 1)),
    )


def _xyz(line: Polyline) -> FloatArray:
    """`(N, 3)` array of an av2 polyline (faster than `Polyline.xyz`)."""
    return np.asarray([(w.x, w.y, w.z) for w in line.waypoints], dtype=np.float64)


def _ragged(polylines: list[FloatArray]) -> tuple[FloatArray, IntArray]:
    """A ragged batch from a list of `(N_i, 3)` arrays."""
    points = np.concatenate(polylines) if polylines else np.zeros((0, 3))
    return points, offsets_from_counts(np.asarray([len(p) for p in polylines], dtype=np.int64))


def crossing_boundaries(crossing: PedestrianCrossing) -> tuple[FloatArray, FloatArray]:
    """The crossing's two edges as `(left, right)`, consistently oriented.

    edge2 is reversed if it points against edge1; then the edge on the left of the common direction is `left`.
    """
    e1, e2 = _xyz(crossing.edge1), _xyz(crossing.edge2)
    d1 = e1[-1, :2] - e1[0, :2]
    if np.dot(d1, e2[-1, :2] - e2[0, :2]) < 0:
        e2 = e2[::-1]
    offset = e2.mean(axis=0)[:2] - e1.mean(axis=0)[:2]
    edge2_is_left = d1[0] * offset[1] - d1[1] * offset[0] > 0
    return (e2, e1) if edge2_is_left else (e1, e2)


def resegment(static_map: ArgoverseStaticMap) -> MapElements:
    """Convert an av2 map into merged lane elements followed by crossing elements (city frame).

    Args:
        static_map: the log's av2 map; only its vector layers are used.

    Returns:
        The log's `MapElements`: one per mergeable lane chain (ordered by first id), then one per crossing
        (ordered by id).
    """
    lanes = lane_elements(static_map)
    crossings = crossing_elements(static_map.vector_pedestrian_crossings)
    if np.isin(crossings.element_id, lanes.element_id).any():
        raise DataError("a pedestrian crossing id equals a lane segment id", field="pedestrian_crossings")
    return MapElements.concatenate([lanes, crossings])


def lane_elements(static_map: ArgoverseStaticMap) -> MapElements:
    """One element per mergeable chain of the map's lane segments, ordered by the chain's first id."""
    lanes = static_map.vector_lane_segments
    chains = lane_chains(static_map)
    lane_order = [lane_id for chain in chains for lane_id in chain]
    left, left_offsets = _ragged([_xyz(lanes[i].left_lane_boundary) for i in lane_order])
    right, right_offsets = _ragged([_xyz(lanes[i].right_lane_boundary) for i in lane_order])
    rung_left, rung_right, rung_offsets = rung_align(left, left_offsets, right, right_offsets)

    # Merge the rungs of each chain, dropping a segment's first rung where it repeats its predecessor's last.
    element_of_source = np.repeat(np.arange(len(chains)), [len(c) for c in chains])
    continues = np.zeros(len(lane_order), dtype=bool)
    continues[1:] = element_of_source[1:] == element_of_source[:-1]
    junction = rung_offsets[:-1][continues]
    same = (np.abs(rung_left[junction] - rung_left[junction - 1]).max(axis=1) <= _JUNCTION_TOL_M) & (
        np.abs(rung_right[junction] - rung_right[junction - 1]).max(axis=1) <= _JUNCTION_TOL_M
    )
    keep = np.ones(len(rung_left), dtype=bool)
    keep[junction[same]] = False
    rung_element = np.repeat(element_of_source, np.diff(rung_offsets))[keep]

    heads = [lanes[c[0]] for c in chains]
    chain_of = {lane_id: chain[0] for chain in chains for lane_id in chain}
    return MapElements(
        element_id=np.asarray([c[0] for c in chains], dtype=np.int64),
        kind=np.full(len(chains), LANE, dtype=np.int8),
        left_type=np.asarray([boundary_type(h.left_mark_type, "left") for h in heads], np.int8),
        right_type=np.asarray([boundary_type(h.right_mark_type, "right") for h in heads], np.int8),
        is_intersection=np.asarray([h.is_intersection for h in heads], dtype=bool),
        lane_type=np.asarray([h.lane_type.value for h in heads], dtype=object),
        source_ids=[list(c) for c in chains],
        successors=[sorted({chain_of[s] for s in lanes[c[-1]].successors if s in lanes}) for c in chains],
        offsets=offsets_from_counts(np.bincount(rung_element, minlength=len(chains))),
        left=rung_left[keep],
        right=rung_right[keep],
    )


def crossing_elements(crossings: Mapping[int, PedestrianCrossing]) -> MapElements:
    """One element per crossing (ordered by id): its edges as consistently oriented left/right boundaries."""
    ids = sorted(crossings)
    edges = [crossing_boundaries(crossings[i]) for i in ids]
    left, left_offsets = _ragged([e[0] for e in edges])
    right, right_offsets = _ragged([e[1] for e in edges])
    rung_left, rung_right, rung_offsets = rung_align(left, left_offsets, right, right_offsets)
    n = len(ids)
    return MapElements(
        element_id=np.asarray(ids, dtype=np.int64),
        kind=np.full(n, PED_CROSSING, dtype=np.int8),
        left_type=np.zeros(n, dtype=np.int8),
        right_type=np.zeros(n, dtype=np.int8),
        is_intersection=np.zeros(n, dtype=bool),
        lane_type=np.full(n, None, dtype=object),
        source_ids=[[i] for i in ids],
        successors=[[] for _ in ids],
        offsets=rung_offsets,
        left=rung_left,
        right=rung_right,
    )
