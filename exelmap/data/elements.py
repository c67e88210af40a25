"""`MapElements`: the lane segments and pedestrian crossings of one log's map, in the city frame.

Lanes and crossings share one representation (as in LaneSegNet): a left and a right boundary and their midline,
the centerline. Geometry is kept at full resolution as *rungs*: `left[i]` and `right[i]` are corresponding points
of the two boundaries (the same normalised 2D arc-length parameter along each source AV2 lane segment), and between
consecutive rungs both boundaries are straight. The centerline is the rung midpoints: exactly the midpoint line av2
computes, at infinite resolution. Clipping and resampling (`exelmap.data.fov`) work on rungs so that the three
polylines of an element always cover the same extent along the lane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray

from exelmap.data.geometry import FloatArray, IntArray, ragged_indices, resample_polylines

LANE: int = 0
PED_CROSSING: int = 1
KIND_NAMES: tuple[str, ...] = ("lane", "ped_crossing")


@dataclass(frozen=True)
class MapElements:
    """Map elements of one log (city frame), E elements with R rungs in all.

    Args:
        element_id: `(E,)` int64, the first AV2 id of the element's sources (unique within the log).
        kind: `(E,)` int8, 0 lane, 1 ped_crossing.
        left_type: `(E,)` int8 OpenLane-V2 boundary type (0 none, 1 solid, 2 dashed; 0 for crossings).
        right_type: `(E,)` int8, likewise.
        is_intersection: `(E,)` bool (False for crossings).
        lane_type: `(E,)` object, av2 `LaneType` value ("VEHICLE", "BIKE", "BUS"), None for crossings.
        source_ids: E lists of AV2 ids, in driving order.
        successors: E lists of `element_id`s of the successor elements in this map.
        offsets: `(E + 1,)` int64, element e owns rungs `offsets[e]:offsets[e + 1]` (at least 2).
        left: `(R, 3)` float64 left-boundary rung points, city frame, metres.
        right: `(R, 3)` float64 right-boundary rung points, city frame, metres.
    """

    element_id: IntArray
    kind: NDArray[np.int8]
    left_type: NDArray[np.int8]
    right_type: NDArray[np.int8]
    is_intersection: NDArray[np.bool_]
    lane_type: NDArray[np.object_]
    source_ids: list[list[int]]
    successors: list[list[int]]
    offsets: IntArray
    left: FloatArray
    right: FloatArray

    def __len__(self) -> int:
        return len(self.element_id)

    @property
    def centerline(self) -> FloatArray:
        """`(R, 3)` centerline rung points (midpoints of the boundary rungs)."""
        return 0.5 * (self.left + self.right)

    @property
    def num_rungs(self) -> IntArray:
        """`(E,)` number of rungs per element."""
        return np.diff(self.offsets)

    def bounds_2d(self) -> FloatArray:
        """`(E, 4)` axis-aligned 2D bounds `xmin, ymin, xmax, ymax` of each element."""
        if len(self) == 0:
            return np.zeros((0, 4))
        starts = self.offsets[:-1]
        lo = np.minimum.reduceat(np.minimum(self.left[:, :2], self.right[:, :2]), starts)
        hi = np.maximum.reduceat(np.maximum(self.left[:, :2], self.right[:, :2]), starts)
        return np.concatenate([lo, hi], axis=1)

    def polygons(self) -> list[shapely.Polygon]:
        """2D outline of each element: the left boundary followed by the reversed right boundary."""
        return [
            shapely.Polygon(np.concatenate([self.left[a:b, :2], self.right[a:b, :2][::-1]]))
            for a, b in zip(self.offsets[:-1], self.offsets[1:], strict=True)
        ]

    def fixed_polylines(self, num_points: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Resample whole elements: `(E, num_points, 3)` centerline, left and right, each at equal 2D arc length."""
        return (
            resample_polylines(self.centerline, self.offsets, num_points),
            resample_polylines(self.left, self.offsets, num_points),
            resample_polylines(self.right, self.offsets, num_points),
        )

    def take(self, indices: IntArray) -> MapElements:
        """Return the elements at `indices` (in that order); successors are kept as they are."""
        indices = np.asarray(indices, dtype=np.int64)
        counts = self.num_rungs[indices]
        rungs = ragged_indices(self.offsets[:-1][indices], counts)
        return MapElements(
            element_id=self.element_id[indices],
            kind=self.kind[indices],
            left_type=self.left_type[indices],
            right_type=self.right_type[indices],
            is_intersection=self.is_intersection[indices],
            lane_type=self.lane_type[indices],
            source_ids=[self.source_ids[i] for i in indices],
            successors=[self.successors[i] for i in indices],
            offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
            left=self.left[rungs],
            right=self.right[rungs],
        )

    @staticmethod
    def concatenate(parts: list[MapElements]) -> MapElements:
        """Concatenate element sets (ids must stay unique)."""
        counts = np.concatenate([p.num_rungs for p in parts]) if parts else np.zeros(0, np.int64)
        out = MapElements(
            element_id=np.concatenate([p.element_id for p in parts]).astype(np.int64),
            kind=np.concatenate([p.kind for p in parts]).astype(np.int8),
            left_type=np.concatenate([p.left_type for p in parts]).astype(np.int8),
            right_type=np.concatenate([p.right_type for p in parts]).astype(np.int8),
            is_intersection=np.concatenate([p.is_intersection for p in parts]).astype(bool),
            lane_type=np.concatenate([p.lane_type for p in parts]).astype(object),
            source_ids=[s for p in parts for s in p.source_ids],
            successors=[s for p in parts for s in p.successors],
            offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
            left=np.concatenate([p.left for p in parts]).reshape(-1, 3),
            right=np.concatenate([p.right for p in parts]).reshape(-1, 3),
        )
        if len(np.unique(out.element_id)) != len(out):
            raise ValueError("element ids are not unique")
        return out
