"""Per-frame field of view: transform map elements into the ego frame and crop them to a box.

The box is `|x| ≤ half_x, |y| ≤ half_y` in the ego frame (x forward, y left, z up, metres). An element is clipped
rung by rung (see `exelmap.data.elements`): a stretch of the element is kept where *both* boundary points of the
rung are inside the box, so the left, right and centerline of a piece always cover the same extent along the lane
and every point lies inside the box (the centerline is the rung midpoint, inside a convex box). The boundary of
the kept stretch is found exactly (Liang–Barsky on each straight rung-to-rung step), so long two-point AV2
segments that cross the box with both ends outside are kept too. An element that leaves and re-enters the box
gives separate pieces; pieces whose 2D centerline is shorter than `min_length` are dropped. Each piece is then
resampled to `num_points` points per polyline at equal 2D arc length.

Crossing pieces are then oriented canonically in the ego frame, as LaneSegNet orients them (`ped2lane_segment`):
the direction from the centerline's first point to its last lies in (−45°, 135°]; a piece pointing the other way is
reversed (and its edges swapped, so that `left` stays the edge on the left). A crossing has no driving direction,
so without this the same paint comes with either of two point orders, and a regression target flips between them.

All frames of a log are processed in one batch of array operations: candidate (frame, element) pairs from a
bounding-box test, then transform, clip and resample over all pairs at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from exelmap.data.elements import PED_CROSSING, MapElements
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

    def frame_of_piece(self) -> IntArray:
        """`(M,)` frame index of each piece."""
        return np.repeat(np.arange(len(self.frame_offsets) - 1), np.diff(self.frame_offsets))

    def select(self, mask: np.ndarray) -> FrameCrops:
        """The pieces where `mask` is true, with frame offsets recomputed."""
        counts = np.bincount(self.frame_of_piece()[mask], minlength=len(self.frame_offsets) - 1)
        return FrameCrops(
            frame_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
            element_index=self.element_index[mask],
            centerline=self.centerline[mask],
            left=self.left[mask],
            right=self.right[mask],
        )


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

    # Rungs of every pair, in the ego frame: p_ego = R^T (p_city - t). Pairs are frame-major, so each frame's
    # rungs are one contiguous block: one (n, 2, 3) @ (3, 3) product per frame.
    counts = elements.num_rungs[pair_element]
    rung = ragged_indices(elements.offsets[:-1][pair_element], counts)
    rung_pair = np.repeat(np.arange(len(pair_frame)), counts)
    points = np.stack([elements.left.take(rung, axis=0), elements.right.take(rung, axis=0)], axis=1)  # (N, 2, 3)
    block = np.searchsorted(pair_frame[rung_pair], np.arange(num_frames + 1))
    for f in np.nonzero(np.diff(block))[0]:
        points[block[f] : block[f + 1]] = (points[block[f] : block[f + 1]] - translation[f]) @ rotation[f]

    # Rung-to-rung steps within a pair, and the parameter interval of each step where both boundaries are inside.
    step = np.nonzero(rung_pair[1:] == rung_pair[:-1])[0]
    a, b = points.take(step, axis=0), points.take(step + 1, axis=0)
    t0, t1 = clip_segments_to_box(a, b, half_x, half_y)  # (S, 2) each: left, right
    t0, t1 = np.maximum(t0[:, 0], t0[:, 1]), np.minimum(t1[:, 0], t1[:, 1])
    keep = t1 > t0
    step, t0, t1, a, b = step[keep], t0[keep], t1[keep], a[keep], b[keep]

    # Pieces: maximal runs of consecutive steps that continue each other exactly at a rung.
    continues = np.zeros(len(step), dtype=bool)
    continues[1:] = (step[1:] == step[:-1] + 1) & (t0[1:] == 0.0) & (t1[:-1] == 1.0)
    starts_piece = ~continues
    ends_piece = np.ones(len(step), dtype=bool)
    ends_piece[:-1] = starts_piece[1:]

    # Piece vertices: every step's entry point, plus the exit point of a piece's last step.
    vertex_count = 1 + ends_piece.astype(np.int64)
    position = np.cumsum(vertex_count) - vertex_count
    lr = np.empty((int(vertex_count.sum()), 2, 3))
    lr[position] = a + t0[:, None, None] * (b - a)
    lr[position[ends_piece] + 1] = (a + t1[:, None, None] * (b - a))[ends_piece]
    center_v = 0.5 * (lr[:, 0] + lr[:, 1])
    piece_offsets = np.append(position[starts_piece], len(lr)).astype(np.int64)
    long_enough = arc_length_2d(center_v, piece_offsets) >= min_length

    # Resample centerlines, left and right boundaries of the kept pieces as one ragged batch of 3 M polylines.
    num_vertices = len(lr)
    batch = np.concatenate([center_v, lr[:, 0], lr[:, 1]])
    batch_offsets = np.concatenate([piece_offsets[:-1] + k * num_vertices for k in range(3)] + [[3 * num_vertices]])
    resampled = resample_polylines(batch, batch_offsets.astype(np.int64), num_points)
    resampled = resampled.reshape(3, -1, num_points, 3)[:, long_enough]
    # Interpolation may overshoot the box edge by a rounding error; points are inside by construction.
    np.clip(resampled[..., 0], -half_x, half_x, out=resampled[..., 0])
    np.clip(resampled[..., 1], -half_y, half_y, out=resampled[..., 1])

    piece_pair = rung_pair[step[starts_piece]][long_enough]
    frame_counts = np.bincount(pair_frame[piece_pair], minlength=num_frames)
    orient_crossings(resampled, elements.kind[pair_element[piece_pair]] == PED_CROSSING)
    return FrameCrops(
        frame_offsets=np.concatenate([[0], np.cumsum(frame_counts)]).astype(np.int64),
        element_index=pair_element[piece_pair].astype(np.int64),
        centerline=resampled[0],
        left=resampled[1],
        right=resampled[2],
    )


def orient_crossings(polylines: FloatArray, is_crossing: NDArray[np.bool_]) -> None:
    """Orient the crossings among `(3, M, P, 3)` ego-frame (centerline, left, right) pieces canonically, in place:
    centerline direction within (−45°, 135°] (module docstring)."""
    d = polylines[0, :, -1, :2] - polylines[0, :, 0, :2]
    angle = np.arctan2(d[:, 1], d[:, 0])
    flip = is_crossing & ~((angle > -np.pi / 4) & (angle <= 3 * np.pi / 4))
    if flip.any():
        center, left, right = (polylines[k, flip, ::-1].copy() for k in range(3))
        polylines[0, flip], polylines[1, flip], polylines[2, flip] = center, right, left
