"""Field-of-view cropping on hand-made elements: each clip case, consistency of the three polylines."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from exelmap.data.av2_map import parse_map_dict
from exelmap.data.fov import crop_to_fov
from exelmap.data.resegment import resegment
from tests.helpers import map_dict, pts, straight_lane


def pose(x: float, y: float, yaw: float = 0.0) -> np.ndarray:
    m = np.eye(4)
    m[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    m[:2, 3] = x, y
    return m


def crop(lanes: list[dict], poses: list[np.ndarray], half: float = 25.0, min_length: float = 1.0):
    els = resegment(parse_map_dict(map_dict(lanes), Path("log_map_archive_t.json")).static_map)
    return els, crop_to_fov(els, np.stack(poses), half, half, 10, min_length)


def test_inside_element_is_kept_whole() -> None:
    _, c = crop([straight_lane(1, -10, 10)], [pose(0, 0)])
    assert len(c) == 1
    assert np.allclose(c.centerline[0, :, 0], np.linspace(-10, 10, 10))


def test_two_point_segment_crossing_the_box_with_both_ends_outside() -> None:
    _, c = crop([straight_lane(1, -100, 100)], [pose(0, 0)])
    assert len(c) == 1
    assert np.allclose(c.centerline[0, [0, -1], 0], [-25, 25])
    assert np.allclose(c.left[0, [0, -1], 0], [-25, 25]) and np.allclose(c.right[0, [0, -1], 0], [-25, 25])


def test_transform_into_ego_frame() -> None:
    # Ego at (50, 0) heading +y: a lane along +x through it appears along -y in the ego frame (y left).
    _, c = crop([straight_lane(1, 40, 60)], [pose(50, 0, np.pi / 2)])
    assert np.allclose(c.centerline[0, :, 0], 0, atol=1e-9)
    assert np.allclose(c.centerline[0, :, 1], np.linspace(10, -10, 10))
    assert np.allclose(c.left[0, :, 0], 1.75)  # the lane's left (+y city) is ego forward (+x)


def test_polylines_cover_the_same_extent() -> None:
    # A diagonal lane: the boundaries leave the box at different x; all three stop where the first one leaves.
    lane = straight_lane(1, 0, 10)
    lane["left_lane_boundary"] = pts((-60, -58), (60, 62))
    lane["right_lane_boundary"] = pts((-60, -62), (60, 58))
    _, c = crop([lane], [pose(0, 0)])
    assert len(c) == 1
    for line in (c.left, c.right, c.centerline):
        assert np.all(np.abs(line[0, :, :2]) <= 25)
    # Corresponding end points sit at the same parameter: the centerline ends midway between the boundary ends.
    assert np.allclose(c.centerline[0, [0, -1]], 0.5 * (c.left[0, [0, -1]] + c.right[0, [0, -1]]))


def test_leave_and_reenter_gives_two_pieces() -> None:
    lane = straight_lane(1, 0, 10)
    lane["left_lane_boundary"] = pts((-20, 10), (40, 10), (40, 14), (-20, 14))
    lane["right_lane_boundary"] = pts((-20, 8), (42, 8), (42, 16), (-20, 16))
    _els, c = crop([lane], [pose(0, 0)])
    assert len(c) == 2 and c.element_index.tolist() == [0, 0]
    assert np.all(np.abs(c.centerline[..., :2]) <= 25 + 1e-9)


def test_short_pieces_are_dropped_and_points_stay_inside() -> None:
    _, c = crop([straight_lane(1, 24.5, 40), straight_lane(2, 0, 10, y=5)], [pose(0, 0)], min_length=1.0)
    assert len(c) == 1  # lane 1 has 0.5 m inside the box
    _, c = crop([straight_lane(1, 24.5, 40)], [pose(0, 0)], min_length=0.1)
    assert len(c) == 1 and np.isclose(c.centerline[0, -1, 0], 25)


def test_frames_are_batched_in_order() -> None:
    lanes = [straight_lane(1, 0, 200), straight_lane(2, 0, 200, y=-60)]
    _, c = crop(lanes, [pose(0, 0), pose(100, -60), pose(500, 500)])
    assert c.frame_offsets.tolist() == [0, 1, 2, 2]
    assert c.element_index.tolist() == [0, 1]


def test_rectangular_field_of_view() -> None:
    els = resegment(parse_map_dict(map_dict([straight_lane(1, -100, 100)]), Path("log_map_archive_t.json")).static_map)
    c = crop_to_fov(els, pose(0, 0)[None], 51.2, 25.6)
    assert np.allclose(c.centerline[0, [0, -1], 0], [-51.2, 51.2])


def test_nothing_in_view_gives_empty_frames() -> None:
    _, c = crop([straight_lane(1, 500, 600)], [pose(0, 0), pose(10, 0)])
    assert len(c) == 0 and c.frame_offsets.tolist() == [0, 0, 0]
    assert c.centerline.shape == (0, 10, 3)


def test_crossings_are_oriented_canonically_in_every_frame() -> None:
    """LaneSegNet's orientation: a crossing piece's centerline direction lies in (-45°, 135°] in the ego frame,
    `left` stays on its left, and the points are those of the map's crossing; lanes keep their driving direction."""
    from exelmap.synth.changes import polygon_crossing

    crossing = polygon_crossing(np.array([[10.0, -6, 0], [10, 6, 0], [13, 6, 0], [13, -6, 0]]), 5)
    poses = [pose(0, 0, yaw) for yaw in np.deg2rad(np.arange(0, 360, 15))]
    c = crop_to_fov(crossing, np.stack(poses), 25.0, 25.0, 10, 1.0)
    assert len(c) == len(poses)
    d = c.centerline[:, -1, :2] - c.centerline[:, 0, :2]
    angle = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    assert np.all((angle > -45 - 1e-9) & (angle <= 135 + 1e-9)), angle
    across = c.left.mean(1)[:, :2] - c.right.mean(1)[:, :2]  # left edge minus right edge
    assert np.all(d[:, 0] * across[:, 1] - d[:, 1] * across[:, 0] > 0)  # left is on the left
    assert np.allclose(c.left + c.right, 2 * c.centerline)
    for k, p in enumerate(poses):  # the same four corners in every frame
        city = np.concatenate([c.left[k], c.right[k]])[:, :2] @ p[:2, :2].T + p[:2, 3]
        assert np.allclose(np.sort(city[[0, 9, 10, 19]], axis=0), np.sort(crossing_corners(), axis=0), atol=1e-6)
    _, lane = crop([straight_lane(1, -10, 10)], [pose(0, 0, np.pi)])
    assert lane.centerline[0, 0, 0] > lane.centerline[0, -1, 0]  # a lane is never reversed


def crossing_corners() -> np.ndarray:
    return np.array([[10.0, -6], [10, 6], [13, 6], [13, -6]])
