"""`prepare` on the real Argoverse 2 fixture logs: invariants that catch real conversion mistakes."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import shapely
from av2.geometry.camera.pinhole_camera import PinholeCamera

from exelmap.data.av2_map import read_log_map
from exelmap.data.elements import PED_CROSSING
from exelmap.data.poses import read_poses
from exelmap.data.schema import SCHEMA_VERSION, map_elements_from_table, read_shard_metadata
from exelmap.errors import UsageError
from tests.helpers import AV2_LOG_IDS, CALIBRATED_LOG


@pytest.fixture(scope="module")
def shards(prepared: Path) -> dict[str, tuple]:
    return {
        log: (
            pq.read_table(prepared / "maps" / f"{log}.parquet"),
            pq.read_table(prepared / "frames" / f"{log}.parquet"),
        )
        for log in AV2_LOG_IDS
    }


def frame_arrays(frames, column: str) -> np.ndarray:
    elements = frames["elements"].combine_chunks().flatten()
    return np.asarray(elements.field(column).to_pylist(), dtype=np.float64).reshape(-1, 10, 3)


def test_manifest(prepared: Path) -> None:
    manifest = json.loads((prepared / "manifest.json").read_text())
    assert manifest["schema_version"] == SCHEMA_VERSION
    assert manifest["counts"]["logs_ok"] == 3 and manifest["counts"]["logs_failed"] == 0
    assert {log: e["status"] for log, e in manifest["logs"].items()} == dict.fromkeys(AV2_LOG_IDS, "ok")
    assert all(e["split"] == "val" for e in manifest["logs"].values())
    for log in AV2_LOG_IDS:
        meta = read_shard_metadata(prepared / "frames" / f"{log}.parquet")
        assert meta["config_hash"] == manifest["config_hash"] and meta["schema_version"] == SCHEMA_VERSION


@pytest.mark.parametrize("log", AV2_LOG_IDS)
def test_points_inside_fov_finite_and_valid_types(shards: dict, log: str) -> None:
    _, frames = shards[log]
    for column in ("centerline", "left", "right"):
        pts = frame_arrays(frames, column)
        assert pts.shape[1] == 10 and np.isfinite(pts).all()
        assert np.abs(pts[..., :2]).max() <= 25.0
    elements = frames["elements"].combine_chunks().flatten()
    assert set(elements.field("left_type").to_pylist()) | set(elements.field("right_type").to_pylist()) <= {0, 1, 2}
    assert set(elements.field("kind").to_pylist()) == {0, 1}


@pytest.mark.parametrize("log", AV2_LOG_IDS)
def test_resegmentation_partitions_the_av2_lanes(av2_val: Path, shards: dict, log: str) -> None:
    maps, _ = shards[log]
    av2_map = read_log_map(av2_val / log).static_map
    lanes = av2_map.vector_lane_segments
    kinds = maps["kind"].to_pylist()
    sources = [s for s, k in zip(maps["source_ids"].to_pylist(), kinds, strict=True) if k == 0]
    flat = [i for s in sources for i in s]
    assert sorted(flat) == sorted(lanes)  # every AV2 lane id in exactly one element
    assert len(sources) < len(lanes)
    assert kinds.count(1) == len(av2_map.vector_pedestrian_crossings)
    for chain in sources:
        for a, b in itertools.pairwise(chain):
            assert lanes[a].successors == [b]  # merged only along a 1-to-1 AV2 successor link
            for attr in ("left_mark_type", "right_mark_type", "is_intersection", "lane_type"):
                assert getattr(lanes[a], attr) == getattr(lanes[b], attr)
    first_of = {s[0]: s for s in sources}
    for sid, succ in zip(maps["source_ids"].to_pylist(), maps["successors"].to_pylist(), strict=True):
        for target in succ:
            assert target in first_of and target in lanes[sid[-1]].successors  # backed by AV2 successors


@pytest.mark.parametrize("log", AV2_LOG_IDS)
def test_frame_elements_lie_on_their_map_element(shards: dict, log: str) -> None:
    maps, frames = shards[log]
    elements = map_elements_from_table(maps)
    index = {int(e): i for i, e in enumerate(elements.element_id)}
    poses = np.asarray(frames["city_SE3_ego"].to_pylist()).reshape(-1, 4, 4)
    per_frame = frames["elements"].to_pylist()
    for f in range(0, len(per_frame), 7):
        for el in per_frame[f]:
            i = index[el["element_id"]]
            rungs = slice(elements.offsets[i], elements.offsets[i + 1])
            left, right = elements.left[rungs], elements.right[rungs]
            ego_left = np.asarray(el["left"]).reshape(10, 3) @ poses[f][:3, :3].T + poses[f][:3, 3]
            if elements.kind[i] == PED_CROSSING:
                if _distance(ego_left, left) > _distance(ego_left, right):
                    left, right = right, left  # a crossing oriented canonically in the frame: its edges swap
                d = np.diff(np.asarray(el["centerline"]).reshape(10, 3)[[0, -1], :2], axis=0)[0]
                assert -45 < math.degrees(math.atan2(d[1], d[0])) <= 135 + 1e-6, (log, f, el["element_id"])
            for name, full in (("left", left), ("right", right), ("centerline", elements.centerline[rungs])):
                ego = np.asarray(el[name]).reshape(10, 3)
                city = ego @ poses[f][:3, :3].T + poses[f][:3, 3]
                line = shapely.linestrings(full)
                on = shapely.line_interpolate_point(line, shapely.line_locate_point(line, shapely.points(city[:, :2])))
                err = np.hypot(*(shapely.get_coordinates(on, include_z=True) - city).T[:2])
                z_err = np.abs(shapely.get_coordinates(on, include_z=True)[:, 2] - city[:, 2])
                assert err.max() < 2e-3 and z_err.max() < 0.05, (log, f, el["element_id"], name)


@pytest.mark.parametrize("log", AV2_LOG_IDS)
def test_frame_count_matches_duration_and_rate(av2_val: Path, shards: dict, log: str) -> None:
    _, frames = shards[log]
    ts, _ = read_poses(av2_val / log)
    duration = (ts[-1] - ts[0]) / 1e9
    assert frames.num_rows == math.floor(duration * 2.0) + 1
    stamps = np.asarray(frames["timestamp_ns"].to_pylist())
    assert np.all(np.diff(stamps) > 0) and np.all(np.isin(stamps, ts))
    assert np.allclose(np.diff(stamps) / 1e9, 0.5, atol=0.01)


def test_cameras_recorded_for_the_calibrated_log(av2_val: Path, shards: dict) -> None:
    _, frames = shards[CALIBRATED_LOG]
    cams = frames["cameras"][0].as_py()
    assert [c["name"] for c in cams] == [
        "ring_rear_left",
        "ring_side_left",
        "ring_front_left",
        "ring_front_center",
        "ring_front_right",
        "ring_side_right",
        "ring_rear_right",
    ]
    for cam in cams:
        ref = PinholeCamera.from_feather(av2_val / CALIBRATED_LOG, cam["name"])
        assert np.allclose(np.reshape(cam["K"], (3, 3)), ref.intrinsics.K)
        assert np.allclose(np.reshape(cam["ego_SE3_cam"], (4, 4)), ref.ego_SE3_cam.transform_matrix)
        assert (cam["width"], cam["height"]) == (ref.width_px, ref.height_px)
        assert cam["image_path"] is None  # this fixture log has no images
    for log in AV2_LOG_IDS:
        if log != CALIBRATED_LOG:
            assert shards[log][1]["cameras"][0].as_py() == []


def test_rerun_skips_and_overwrite_redoes(av2_val: Path, tmp_path: Path) -> None:
    from exelmap.data.prepare import PrepareConfig, prepare

    config = PrepareConfig(rate_hz=1.0)
    first = prepare(av2_val, tmp_path, config, progress=False)
    assert [r.status for r in first.results] == ["ok"] * 3
    bytes_before = {p.name: p.read_bytes() for p in (tmp_path / "frames").iterdir()}
    again = prepare(av2_val, tmp_path, config, progress=False)
    assert [r.status for r in again.results] == ["skipped"] * 3
    assert again.total("frames") == first.total("frames")
    redo = prepare(av2_val, tmp_path, config, overwrite=True, progress=False)
    assert [r.status for r in redo.results] == ["ok"] * 3
    assert {p.name: p.read_bytes() for p in (tmp_path / "frames").iterdir()} == bytes_before  # deterministic
    # Another config into the same dataset would mix configs: refused, unless --overwrite replaces the dataset.
    with pytest.raises(UsageError, match="prepared with another config"):
        prepare(av2_val, tmp_path, PrepareConfig(rate_hz=1.0, fov_x=10, fov_y=10), progress=False)
    other = prepare(av2_val, tmp_path, PrepareConfig(rate_hz=1.0, fov_x=10, fov_y=10), overwrite=True, progress=False)
    assert [r.status for r in other.results] == ["ok"] * 3


def test_parallel_workers_give_identical_shards(av2_val: Path, prepared: Path, tmp_path: Path) -> None:
    from exelmap.data.prepare import prepare

    prepare(av2_val, tmp_path, workers=2, progress=False)
    for log in AV2_LOG_IDS:
        for folder in ("maps", "frames"):
            assert (tmp_path / folder / f"{log}.parquet").read_bytes() == (
                prepared / folder / f"{log}.parquet"
            ).read_bytes()


def test_frames_on_camera_timestamps_when_images_exist(av2_val: Path, tmp_path: Path) -> None:
    """With images, frames sit on ring_front_center timestamps, each camera records its nearest image, and the
    pose is interpolated at the frame time."""
    import shutil

    from exelmap.data.poses import interpolate_poses
    from exelmap.data.prepare import prepare

    log = tmp_path / "root" / CALIBRATED_LOG
    shutil.copytree(av2_val / CALIBRATED_LOG, log)
    ts, poses = read_poses(log)
    stamps = {}
    for k, cam in enumerate(("ring_front_center", "ring_front_left", "ring_side_right")):
        folder = log / "sensors" / "cameras" / cam
        folder.mkdir(parents=True)
        # 20 Hz cameras, offset from each other and from the poses, starting 0.3 s into the log.
        stamps[cam] = ts[0] + 300_000_000 + k * 7_000_000 + np.arange(0, 15_000_000_000, 50_000_000)
        for t in stamps[cam]:
            (folder / f"{t}.jpg").write_bytes(b"")
    out = tmp_path / "ds"
    summary = prepare(tmp_path / "root", out, progress=False)
    assert not summary.failed, summary.failed
    frames = pq.read_table(out / "frames" / f"{CALIBRATED_LOG}.parquet")
    frame_ts = np.asarray(frames["timestamp_ns"].to_pylist())
    front = stamps["ring_front_center"]
    assert np.all(np.isin(frame_ts, front))
    assert len(frame_ts) == math.floor((front[-1] - front[0]) / 1e9 * 2.0) + 1
    expected = interpolate_poses(ts, poses, frame_ts)
    assert np.allclose(np.asarray(frames["city_SE3_ego"].to_pylist()).reshape(-1, 4, 4), expected)
    for f, cams in enumerate(frames["cameras"].to_pylist()):
        by_name = {c["name"]: c for c in cams}
        assert len(by_name) == 7
        for cam, cam_ts in stamps.items():
            record = by_name[cam]
            nearest = cam_ts[np.argmin(np.abs(cam_ts - frame_ts[f]))]
            assert record["timestamp_ns"] == nearest
            assert record["image_path"] == f"{CALIBRATED_LOG}/sensors/cameras/{cam}/{nearest}.jpg"
            assert (tmp_path / "root" / record["image_path"]).is_file()
        assert by_name["ring_rear_left"]["image_path"] is None  # calibrated but no images


def test_interpolated_pose_matches_av2_at_pose_timestamps(av2_val: Path) -> None:
    from av2.utils.io import read_city_SE3_ego

    from exelmap.data.poses import interpolate_poses

    ts, poses = read_poses(av2_val / CALIBRATED_LOG)
    reference = read_city_SE3_ego(av2_val / CALIBRATED_LOG)
    for i in (0, 100, len(ts) - 1):
        assert np.allclose(poses[i], reference[ts[i]].transform_matrix)
    mid = (ts[10] + ts[11]) // 2
    between = interpolate_poses(ts, poses, np.array([mid]))[0]
    assert np.allclose(between[:3, 3], 0.5 * (poses[10][:3, 3] + poses[11][:3, 3]), atol=1e-3)


@pytest.mark.parametrize("log", AV2_LOG_IDS)
def test_maps_shard_round_trips_the_full_geometry(av2_val: Path, shards: dict, log: str) -> None:
    from exelmap.data.resegment import resegment

    stored = map_elements_from_table(shards[log][0])
    fresh = resegment(read_log_map(av2_val / log).static_map)
    assert np.array_equal(stored.element_id, fresh.element_id)
    assert np.array_equal(stored.offsets, fresh.offsets)
    assert np.array_equal(stored.left, fresh.left) and np.array_equal(stored.right, fresh.right)
    assert stored.source_ids == fresh.source_ids and stored.successors == fresh.successors


def _distance(points: np.ndarray, line: np.ndarray) -> float:
    """Largest 2D distance from `(N, 3)` points to the polyline `line`."""
    return float(shapely.distance(shapely.points(points[:, :2]), shapely.linestrings(line[:, :2])).max())
