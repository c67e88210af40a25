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

import networkx as nx
import numpy as np
from av2.map.lane_segment import LaneSegment
from av2.map.map_api import ArgoverseStaticMap
from av2.map.pedestrian_crossing import PedestrianCrossing

from exelmap.data.elements import LANE, PED_CROSSING, MapElements
from exelmap.data.geometry import FloatArray, normalized_arc_params
from exelmap.data.marks import boundary_type
from exelmap.errors import DataError

# Rungs closer than this (metres) at a junction of two merged AV2 segments are the same rung.
_JUNCTION_TOL_M = 1e-6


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


def boundary_rungs(left: FloatArray, right: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rung-align two boundaries of one segment: `(K, 3)` left and right points at the union of their vertices'
    normalised 2D arc-length parameters, so that both are straight between consecutive rungs."""
    u_left, u_right = normalized_arc_params(left), normalized_arc_params(right)
    u = np.unique(np.round(np.concatenate([u_left, u_right]), 12))
    left_r = np.stack([np.interp(u, u_left, left[:, k]) for k in range(3)], axis=1)
    right_r = np.stack([np.interp(u, u_right, right[:, k]) for k in range(3)], axis=1)
    return left_r, right_r


def crossing_boundaries(crossing: PedestrianCrossing) -> tuple[FloatArray, FloatArray]:
    """The crossing's two edges as `(left, right)`, consistently oriented.

    edge2 is reversed if it points against edge1; then the edge on the left of the common direction is `left`.
    """
    e1, e2 = crossing.edge1.xyz, crossing.edge2.xyz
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
        The log's `MapElements`: one per mergeable lane chain, then one per crossing (sorted by id).
    """
    lanes = static_map.vector_lane_segments
    chains = lane_chains(static_map)
    chain_of = {lane_id: chain[0] for chain in chains for lane_id in chain}

    lefts, rights, counts = [], [], []
    element_id, kind, left_type, right_type, is_intersection, lane_type, source_ids, successors = (
        [], [], [], [], [], [], [], []
    )
    for chain in chains:
        chain_left, chain_right = [], []
        for lane_id in chain:
            lane = lanes[lane_id]
            left, right = boundary_rungs(lane.left_lane_boundary.xyz, lane.right_lane_boundary.xyz)
            if chain_left and np.allclose(chain_left[-1][-1], left[0], atol=_JUNCTION_TOL_M) and np.allclose(
                chain_right[-1][-1], right[0], atol=_JUNCTION_TOL_M
            ):
                left, right = left[1:], right[1:]
            chain_left.append(left)
            chain_right.append(right)
        lefts.append(np.concatenate(chain_left))
        rights.append(np.concatenate(chain_right))
        counts.append(len(lefts[-1]))
        first, last = lanes[chain[0]], lanes[chain[-1]]
        element_id.append(chain[0])
        kind.append(LANE)
        left_type.append(boundary_type(first.left_mark_type, "left"))
        right_type.append(boundary_type(first.right_mark_type, "right"))
        is_intersection.append(first.is_intersection)
        lane_type.append(first.lane_type.value)
        source_ids.append(list(chain))
        successors.append(sorted({chain_of[s] for s in last.successors if s in lanes}))

    for crossing_id in sorted(static_map.vector_pedestrian_crossings):
        left, right = boundary_rungs(*crossing_boundaries(static_map.vector_pedestrian_crossings[crossing_id]))
        lefts.append(left)
        rights.append(right)
        counts.append(len(left))
        element_id.append(crossing_id)
        kind.append(PED_CROSSING)
        left_type.append(0)
        right_type.append(0)
        is_intersection.append(False)
        lane_type.append(None)
        source_ids.append([crossing_id])
        successors.append([])

    if len(set(element_id)) != len(element_id):
        raise DataError("a pedestrian crossing id equals a lane segment id", field="pedestrian_crossings")
    return MapElements(
        element_id=np.asarray(element_id, dtype=np.int64),
        kind=np.asarray(kind, dtype=np.int8),
        left_type=np.asarray(left_type, dtype=np.int8),
        right_type=np.asarray(right_type, dtype=np.int8),
        is_intersection=np.asarray(is_intersection, dtype=bool),
        lane_type=np.asarray(lane_type, dtype=object),
        source_ids=source_ids,
        successors=successors,
        offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        left=np.concatenate(lefts).reshape(-1, 3) if lefts else np.zeros((0, 3)),
        right=np.concatenate(rights).reshape(-1, 3) if rights else np.zeros((0, 3)),
    )
