"""Resegmentation on hand-made maps (one test per breakpoint rule) and on the real static-map fixture."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from exelmap.data.av2_map import parse_map_dict, read_log_map
from exelmap.data.elements import LANE, PED_CROSSING, MapElements
from exelmap.data.resegment import lane_chains, resegment
from tests.helpers import crossing, map_dict, straight_lane


def elements_of(lanes: list[dict], crossings: list[dict] = ()) -> MapElements:
    return resegment(parse_map_dict(map_dict(lanes, crossings), Path("log_map_archive_test.json")).static_map)


def chains_of(lanes: list[dict]) -> list[list[int]]:
    return lane_chains(parse_map_dict(map_dict(lanes), Path("log_map_archive_test.json")).static_map)


def test_one_to_one_chain_is_merged() -> None:
    lanes = [
        straight_lane(1, 0, 10, successors=[2]),
        straight_lane(2, 10, 25, successors=[3]),
        straight_lane(3, 25, 30),
    ]
    els = elements_of(lanes)
    assert els.source_ids == [[1, 2, 3]]
    assert els.element_id.tolist() == [1]
    # The junction rung appears once: 2 + 1 + 1 rungs for three straight 2-point segments.
    assert els.num_rungs.tolist() == [4]
    center = els.centerline
    assert np.allclose(center[:, 0], [0, 10, 25, 30]) and np.allclose(center[:, 1], 0)


def test_fork_is_a_breakpoint() -> None:
    lanes = [straight_lane(1, 0, 10, successors=[2, 3]), straight_lane(2, 10, 20), straight_lane(3, 10, 20, y=3.5)]
    assert chains_of(lanes) == [[1], [2], [3]]


def test_merge_is_a_breakpoint() -> None:
    lanes = [
        straight_lane(1, 0, 10, successors=[3]),
        straight_lane(2, 0, 10, y=3.5, successors=[3]),
        straight_lane(3, 10, 20),
    ]
    assert chains_of(lanes) == [[1], [2], [3]]


@pytest.mark.parametrize(
    "change",
    [
        {"left_mark": "SOLID_WHITE"},
        {"right_mark": "DASHED_WHITE"},
        {"is_intersection": True},
        {"lane_type": "BIKE"},
    ],
)
def test_attribute_change_is_a_breakpoint(change: dict) -> None:
    lanes = [straight_lane(1, 0, 10, successors=[2]), straight_lane(2, 10, 20, **change)]
    assert chains_of(lanes) == [[1], [2]]


def test_successor_outside_the_map_is_a_breakpoint_and_dropped() -> None:
    lanes = [straight_lane(1, 0, 10, successors=[2, 999]), straight_lane(2, 10, 20)]
    els = elements_of(lanes)
    assert els.source_ids == [[1], [2]]
    assert els.successors == [[2], []]
    lanes = [straight_lane(1, 0, 10, successors=[999])]
    assert elements_of(lanes).successors == [[]]


def test_incomplete_predecessors_are_ignored() -> None:
    # AV2 predecessors are incomplete; the graph comes from successors only.
    lanes = [straight_lane(1, 0, 10, successors=[2]), straight_lane(2, 10, 20, predecessors=[77])]
    assert chains_of(lanes) == [[1, 2]]


def test_cycle_is_cut_before_smallest_id() -> None:
    lanes = [
        straight_lane(5, 0, 10, successors=[6]),
        straight_lane(6, 10, 20, successors=[7]),
        straight_lane(7, 20, 0, successors=[5]),
    ]
    els = elements_of(lanes)
    assert els.source_ids == [[5, 6, 7]]
    assert els.successors == [[5]]


def test_successors_between_elements() -> None:
    lanes = [
        straight_lane(1, 0, 10, successors=[2]),
        straight_lane(2, 10, 20, successors=[3, 4]),
        straight_lane(3, 20, 30),
        straight_lane(4, 20, 30, y=3.5, successors=[5]),
        straight_lane(5, 30, 40),
    ]
    els = elements_of(lanes)
    by_id = dict(zip(els.element_id.tolist(), els.successors, strict=True))
    assert els.source_ids == [[1, 2], [3], [4, 5]]
    assert by_id == {1: [3, 4], 3: [], 4: []}


def test_rungs_align_boundaries_with_different_vertex_counts() -> None:
    lane = straight_lane(1, 0, 10)
    lane["left_lane_boundary"] = [{"x": x, "y": 1.75, "z": 0.0} for x in (0.0, 2.5, 5.0, 10.0)]
    els = elements_of([lane])
    assert els.num_rungs.tolist() == [4]
    assert np.allclose(els.left[:, 0], els.right[:, 0])  # corresponding points at equal normalised arc length


def test_crossing_edges_are_oriented_consistently() -> None:
    c = crossing(100, 5.0, -5.0, 5.0)
    c["edge2"] = c["edge2"][::-1]  # stored against edge1
    els = elements_of([straight_lane(1, 0, 10)], [c])
    i = int(np.nonzero(els.kind == PED_CROSSING)[0][0])
    left = els.left[els.offsets[i] : els.offsets[i + 1]]
    right = els.right[els.offsets[i] : els.offsets[i + 1]]
    direction = left[-1, :2] - left[0, :2]
    assert np.dot(direction, right[-1, :2] - right[0, :2]) > 0
    lateral = left.mean(axis=0)[:2] - right.mean(axis=0)[:2]
    assert direction[0] * lateral[1] - direction[1] * lateral[0] > 0  # left lies to the left
    assert els.left_type[i] == 0 and els.right_type[i] == 0 and els.kind[i] == PED_CROSSING


def test_static_map_fixture(fixtures: Path) -> None:
    static = next((fixtures / "av2" / "static_maps").iterdir())
    log_map = read_log_map(static)
    els = resegment(log_map.static_map)
    assert int(np.sum(els.kind == PED_CROSSING)) == 2
    assert sorted(i for s in els.source_ids for i in s if i in log_map.static_map.vector_lane_segments) == sorted(
        log_map.static_map.vector_lane_segments
    )
    assert np.all(els.num_rungs >= 2) and np.all(np.isfinite(els.left))
    assert set(els.kind.tolist()) <= {LANE, PED_CROSSING}
