"""Per-frame field of view: transform map elements into the ego frame and crop them to a box.

The box is `|x| ≤ half_x, |y| ≤ half_y` in the ego frame (x forward, y left, z up, metres). An element is clipped
rung by rung (see `exelmap.data.elements`): a stretch of the element is kept where *both* boundary points of the
rung are inside the box, so the left, right and centerline of a piece always cover the same extent along the lane
and every point lies inside the box (the centerline is the rung midpoint, inside a convex box). The boundary of
the kept stretch is found exactly (Liang–Barsky on each straight rung-to-rung step), so long two-point AV2
segments that cross the box with both ends outside are kept too. An element that leaves and re-enters the box
gives separate pieces; pieces whose 2D centerline is shorter than `min_length` are dropped. Each piece is then
resampled to `num_points` points per polyline at equal 2D arc length.

All frames of a log are processed in one batch of array operations: candidate (frame, element) pairs from a
bounding-box test, then transform, clip and resample over all pairs at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from exelmap.data.elements import MapElements
from exelmap.data.geometry import (
    FloatArray,
    IntArray,
    arc_length_2d,
    clip_segments_to_box,
    ragged_indices,
    resample_polylines,
)


@dataclass(frozen=True)
class FrameCrops:
    """Cropped elements of F frames, M pieces in all, ordered by frame then element.

    Args:
        frame_offsets: `(F + 1,)` int64, frame f owns pieces `frame_offsets[f]:frame_offsets[f + 1]`.
        element_index: `(M,)` int64 index of each piece's element in the `MapElements` it was cropped from.
        centerline: `(M, num_points, 3)` float64, ego frame, metres.
        left: `(M, num_points, 3)` float64, ego frame.
        right: `(M, num_points, 3)` float64, ego frame.
    """

    frame_offsets: IntArray
    element_index: IntArray
    centerline: FloatArray
    left: FloatArray
    right: FloatArray

    def __len__(self) -> int:
        return len(self.element_index)


def crop_to_fov(
    elements: MapElements,
    city_SE3_ego: FloatArray,
    half_x: float,
    half_y: float,
    num_points: int = 10,
    min_length: float = 1.0,
) -> FrameCrops:
    """Crop `elements` (city frame) to the field of view of every frame.

    Args:
        elements: the log's elements, city frame.
        city_SE3_ego: `(F, 4, 4)` ego poses of the frames.
        half_x: half extent of the box along ego x (forward), metres.
        half_y: half extent of the box along ego y (left), metres.
        num_points: points per output polyline.
        min_length: pieces with a shorter 2D centerline (metres) are dropped.

    Returns:
        The pieces of all frames, in the ego frame.
    """
    num_frames = len(city_SE3_ego)
    rotation = city_SE3_ego[:, :3, :3]  # (F, 3, 3) city_R_ego
    translation = city_SE3_ego[:, :3, 3]  # (F, 3) ego origin in the city frame

    # Candidate pairs: the element's 2D bounding box comes within the box's circumradius of the ego origin.
    bounds = elements.bounds_2d()
    ego_xy = translation[:, None, :2]
    gap = np.maximum(np.maximum(bounds[None, :, :2] - ego_xy, ego_xy - bounds[None, :, 2:]), 0.0)
    pair_frame, pair_element = np.nonzero((gap**2).sum(-1) <= half_x**2 + half_y**2)  # frame-major order

    # Rungs of every pair, in the ego frame: p_ego = R^T (p_city - t).
    counts = elements.num_rungs[pair_element]
    rung = ragged_indices(elements.offsets[:-1][pair_element], counts)
    rung_pair = np.repeat(np.arange(len(pair_frame)), counts)
    rung_frame = pair_frame[rung_pair]
    rot, trans = rotation[rung_frame], translation[rung_frame]
    left = np.einsum("nji,nj->ni", rot, elements.left[rung] - trans)
    right = np.einsum("nji,nj->ni", rot, elements.right[rung] - trans)

    # Rung-to-rung steps within a pair, and the parameter interval of each step inside the box.
    step = np.nonzero(rung_pair[1:] == rung_pair[:-1])[0]
    t0_l, t1_l = clip_segments_to_box(left[step], left[step + 1], half_x, half_y)
    t0_r, t1_r = clip_segments_to_box(right[step], right[step + 1], half_x, half_y)
    t0, t1 = np.maximum(t0_l, t0_r), np.minimum(t1_l, t1_r)
    keep = t1 > t0
    step, t0, t1 = step[keep], t0[keep], t1[keep]

    # Pieces: maximal runs of consecutive steps that continue each other exactly at a rung.
    continues = np.zeros(len(step), dtype=bool)
    continues[1:] = (step[1:] == step[:-1] + 1) & (t0[1:] == 0.0) & (t1[:-1] == 1.0)
    starts_piece = ~continues
    ends_piece = np.append(starts_piece[1:], True)

    # Piece vertices: every step's entry point, plus the exit point of a piece's last step.
    vertex_count = 1 + ends_piece.astype(np.int64)
    position = np.cumsum(vertex_count) - vertex_count
    num_vertices = int(vertex_count.sum())

    def vertices(points: FloatArray) -> FloatArray:
        a, b = points[step], points[step + 1]
        out = np.empty((num_vertices, 3))
        out[position] = a + t0[:, None] * (b - a)
        out[position[ends_piece] + 1] = (a + t1[:, None] * (b - a))[ends_piece]
        return out

    left_v, right_v = vertices(left), vertices(right)
    center_v = 0.5 * (left_v + right_v)
    piece_offsets = np.append(position[starts_piece], num_vertices).astype(np.int64)
    long_enough = arc_length_2d(center_v, piece_offsets) >= min_length

    def resample(points: FloatArray) -> FloatArray:
        out = resample_polylines(points, piece_offsets, num_points)[long_enough]
        # Interpolation may overshoot the box edge by a rounding error; points are inside by construction.
        out[..., 0] = np.clip(out[..., 0], -half_x, half_x)
        out[..., 1] = np.clip(out[..., 1], -half_y, half_y)
        return out

    piece_pair = rung_pair[step[starts_piece]][long_enough]
    frame_counts = np.bincount(pair_frame[piece_pair], minlength=num_frames)
    return FrameCrops(
        frame_offsets=np.concatenate([[0], np.cumsum(frame_counts)]).astype(np.int64),
        element_index=pair_element[piece_pair].astype(np.int64),
        centerline=resample(center_v),
        left=resample(left_v),
        right=resample(right_v),
    )
