"""Unit and property tests of the ragged polyline operations."""

from __future__ import annotations

import numpy as np
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from exelmap.data.geometry import (
    arc_length_2d,
    arc_params,
    clip_segments_to_box,
    offsets_from_counts,
    ragged_indices,
    resample_polylines,
)


def test_ragged_indices_matches_python_loop() -> None:
    starts = np.array([5, 0, 9, 3])
    counts = np.array([2, 0, 3, 1])
    expected = np.concatenate([np.arange(s, s + c) for s, c in zip(starts, counts, strict=True)])
    assert ragged_indices(starts, counts).tolist() == expected.tolist()
    assert ragged_indices(np.zeros(0, np.int64), np.zeros(0, np.int64)).tolist() == []


def test_resample_straight_line_is_evenly_spaced_with_z() -> None:
    points = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 3.0], [9.0, 0.0, 9.0]])
    out = resample_polylines(points, np.array([0, 3]), 10)
    assert out.shape == (1, 10, 3)
    assert np.allclose(out[0, :, 0], np.linspace(0, 9, 10))
    assert np.allclose(out[0, :, 2], out[0, :, 0])  # z interpolated along


def test_resample_uses_2d_arc_length_not_3d() -> None:
    # A steep first half: equal 2D spacing means x is evenly spaced even though the 3D length is not.
    points = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 10.0], [2.0, 0.0, 10.0]])
    out = resample_polylines(points, np.array([0, 3]), 5)
    assert np.allclose(out[0, :, 0], [0, 0.5, 1, 1.5, 2])


def test_resample_batch_is_independent_per_polyline() -> None:
    a = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    b = np.array([[5.0, 5.0, 1.0], [5.0, 6.0, 1.0], [5.0, 8.0, 1.0]])
    batch = resample_polylines(np.concatenate([a, b]), np.array([0, 2, 5]), 4)
    assert np.allclose(batch[0], resample_polylines(a, np.array([0, 2]), 4)[0])
    assert np.allclose(batch[1], resample_polylines(b, np.array([0, 3]), 4)[0])


def test_arc_params_normalized_handles_zero_length() -> None:
    points = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 5.0], [1.0, 1.0, 9.0], [0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    params = arc_params(points, np.array([0, 3, 5]), normalized=True)
    assert np.allclose(params, [0.0, 0.5, 1.0, 0.0, 1.0])


def test_clip_segments_cases() -> None:
    a = np.array([[0.0, 0.0], [-30.0, 0.0], [-30.0, 0.0], [30.0, 30.0], [0.0, 30.0], [-30.0, -10.0]])
    b = np.array([[1.0, 1.0], [30.0, 0.0], [-29.0, 0.0], [31.0, 31.0], [1.0, 30.0], [10.0, -10.0]])
    t0, t1 = clip_segments_to_box(a, b, 25.0, 25.0)
    assert (t0[0], t1[0]) == (0.0, 1.0)  # inside
    assert np.isclose(t0[1], 5 / 60) and np.isclose(t1[1], 55 / 60)  # both ends outside, crosses the box
    assert t0[2] >= t1[2]  # outside
    assert t0[3] >= t1[3]
    assert t0[4] >= t1[4]  # parallel to an edge, outside
    assert np.isclose(t0[5], 5 / 40) and t1[5] == 1.0


@settings(max_examples=200, deadline=None)
@given(
    coords=st.lists(
        st.tuples(st.floats(-80, 80), st.floats(-80, 80), st.floats(-80, 80), st.floats(-80, 80)),
        min_size=1,
        max_size=30,
    ),
    half_x=st.floats(1, 40),
    half_y=st.floats(1, 40),
)
def test_clip_matches_shapely(coords: list[tuple[float, float, float, float]], half_x: float, half_y: float) -> None:
    """The clipped interval has the length shapely's exact intersection with the box has."""
    arr = np.asarray(coords)
    a, b = arr[:, :2], arr[:, 2:]
    t0, t1 = clip_segments_to_box(a, b, half_x, half_y)
    box = shapely.box(-half_x, -half_y, half_x, half_y)
    lines = shapely.linestrings(np.stack([a, b], axis=1))
    expected = shapely.length(shapely.intersection(lines, box))
    got = np.maximum(t1 - t0, 0.0) * np.hypot(*(b - a).T)
    assert np.allclose(got, expected, atol=1e-6)
    inside = t1 > t0
    for t in (t0, t1):
        p = a[inside] + t[inside, None] * (b - a)[inside]
        assert np.all(np.abs(p[:, 0]) <= half_x + 1e-9) and np.all(np.abs(p[:, 1]) <= half_y + 1e-9)


@settings(max_examples=200, deadline=None)
@given(
    counts=st.lists(st.integers(2, 12), min_size=1, max_size=8),
    seed=st.integers(0, 2**31 - 1),
    num_points=st.integers(2, 12),
)
def test_resample_invariants(counts: list[int], seed: int, num_points: int) -> None:
    """Resampled points lie on the polyline, keep its ends, and are evenly spaced in 2D arc length."""
    rng = np.random.default_rng(seed)
    offsets = offsets_from_counts(np.asarray(counts))
    points = np.cumsum(rng.uniform(-5, 5, (offsets[-1], 3)), axis=0)
    out = resample_polylines(points, offsets, num_points)
    lengths = arc_length_2d(points, offsets)
    for p in range(len(counts)):
        line = points[offsets[p] : offsets[p + 1]]
        assert np.allclose(out[p, 0], line[0]) and np.allclose(out[p, -1], line[-1])
        geom = shapely.linestrings(line[:, :2])
        assert np.all(shapely.distance(shapely.points(out[p, :, :2]), geom) < 1e-6)
        positions = shapely.line_locate_point(geom, shapely.points(out[p, :, :2]))
        if lengths[p] > 1e-6 and shapely.is_simple(geom):
            assert np.allclose(positions, np.linspace(0, lengths[p], num_points), atol=1e-6)
