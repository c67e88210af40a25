"""The generated AV2-layout world: readable by av2 and prepare, deterministic, and consistent like real maps."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
from av2.geometry.camera.pinhole_camera import PinholeCamera
from av2.map.map_api import ArgoverseStaticMap
from typer.testing import CliRunner

from exelmap.cli import app
from exelmap.data.poses import read_poses
from exelmap.data.prepare import prepare
from exelmap.eval.evaluate import pick, read_report
from exelmap.world.town import generate_log
from tests.helpers import REPO


def files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_other_town(tmp_path: Path) -> None:
    a = generate_log(tmp_path / "a", seed=7)
    b = generate_log(tmp_path / "b", seed=7)
    c = generate_log(tmp_path / "c", seed=8)
    assert a.name == b.name and files(a) == files(b)
    assert c.name != a.name


def test_av2_reads_the_map_with_raster_and_the_rig(tmp_path: Path) -> None:
    log = generate_log(tmp_path, seed=1)
    avm = ArgoverseStaticMap.from_map_dir(log / "map", build_raster=True)
    assert len(avm.vector_lane_segments) > 50 and len(avm.vector_pedestrian_crossings) > 0
    lane = next(iter(avm.vector_lane_segments.values()))
    z = avm.raster_ground_height_layer.get_ground_height_at_xy(lane.left_lane_boundary.xyz)
    assert np.allclose(z, lane.left_lane_boundary.xyz[:, 2], atol=0.1)  # vertices sit on the ground raster
    for name in ("ring_front_center", "ring_side_left", "ring_rear_right"):
        cam = PinholeCamera.from_feather(log, name)
        # A point 20 m along the camera's optical axis, on the ground's level, projects into the image.
        axis = cam.ego_SE3_cam.rotation[:, 2]
        point = cam.ego_SE3_cam.translation + 20 * axis
        uv, _, valid = cam.project_ego_to_img(point[None])
        assert valid[0] and 0 <= uv[0, 0] < cam.width_px and 0 <= uv[0, 1] < cam.height_px


def test_neighbour_boundaries_like_real_av2(tmp_path: Path) -> None:
    avm = ArgoverseStaticMap.from_map_dir(generate_log(tmp_path, seed=2) / "map")
    lanes = avm.vector_lane_segments
    same, opposite = 0, 0
    for lane in lanes.values():
        if lane.right_neighbor_id is not None:
            right = lanes[lane.right_neighbor_id]
            assert np.array_equal(lane.right_lane_boundary.xyz, right.left_lane_boundary.xyz)  # stored twice
            same += 1
        if lane.left_neighbor_id is not None:
            left = lanes[lane.left_neighbor_id]
            if left.right_neighbor_id == lane.id:
                assert np.array_equal(lane.left_lane_boundary.xyz, left.right_lane_boundary.xyz)
            else:  # opposite direction: shared boundary reversed
                assert left.left_neighbor_id == lane.id
                ours, theirs = lane.left_lane_boundary.xyz, left.left_lane_boundary.xyz[::-1]
                assert (
                    shapely.hausdorff_distance(shapely.linestrings(ours[:, :2]), shapely.linestrings(theirs[:, :2])) < 1
                )
                opposite += 1
        for s in lane.successors:
            assert np.allclose(lane.left_lane_boundary.xyz[-1], lanes[s].left_lane_boundary.xyz[0])
            assert np.allclose(lane.right_lane_boundary.xyz[-1], lanes[s].right_lane_boundary.xyz[0])
    assert same > 0 and opposite > 0


def test_trajectory_stays_on_lanes_and_crossings_on_drivable_area(tmp_path: Path) -> None:
    log = generate_log(tmp_path, seed=3)
    avm = ArgoverseStaticMap.from_map_dir(log / "map")
    lanes = shapely.union_all([shapely.Polygon(ls.polygon_boundary[:, :2]) for ls in avm.vector_lane_segments.values()])
    ts, poses = read_poses(log)
    assert len(ts) >= 10 * 16 and np.all(np.diff(ts) > 0)
    assert np.median(np.diff(ts)) <= 1e8  # at least 10 Hz
    assert shapely.contains(lanes.buffer(0.05), shapely.points(poses[:, :2, 3])).all()
    drivable = shapely.union_all([shapely.Polygon(a.xyz[:, :2]) for a in avm.vector_drivable_areas.values()])
    for c in avm.vector_pedestrian_crossings.values():
        assert drivable.buffer(1.0).contains(shapely.Polygon(c.polygon[:, :2]))


def test_prepare_converts_generated_logs(tmp_path: Path) -> None:
    for seed in range(3):
        generate_log(tmp_path / "logs" / "val", seed)
    summary = prepare(tmp_path / "logs", tmp_path / "ds", progress=False)
    assert not summary.failed and summary.total("frames") == 3 * 32  # 16 s of 2 Hz camera frames
    assert summary.total("elements") < summary.total("av2_lane_segments") + summary.total("av2_ped_crossings")


def test_demo_command_runs_the_whole_pipeline(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = CliRunner().invoke(app, ["demo", "--out", str(out), "--logs", "3", "--steps", "10", "--quiet"])
    assert result.exit_code == 0, result.output
    for split in ("train", "val", "test"):
        assert len(list((out / "logs" / split).iterdir())) == 1
        assert len(list((out / "dataset" / split / "frames").iterdir())) == 1
    assert json.loads((out / "pairs" / "test" / "tbv_report.json").read_text())[0]["status"] == "labelled"
    for split in ("val", "test"):
        for who in ("model", "passthrough"):
            assert (out / "reports" / split / who / "report.json").is_file()
    assert "| val | model |" in result.output and "| val | passthrough |" in result.output
    pictures = [line for line in result.output.splitlines() if line.endswith(".png")]
    assert len(pictures) >= 4 and all(Path(p).is_file() for p in pictures)


@pytest.mark.slow
def test_demo_model_learns_from_the_images(tmp_path: Path) -> None:
    """Learning is shown, not assumed: the Quickstart's `exelmap demo` on its defaults, then its trained model on
    the held-out val logs against the pass-through prior and against both controls: the same network trained
    without its camera branch, and the model given another log's cameras (the demo runs once, here, in the slow
    tier).

    Measured with the defaults (16 logs, 3000 steps, seed 0) in docs/benchmarks.md; the margins asserted leave
    room for other machines' arithmetic.
    """
    out = tmp_path / "demo"
    done = subprocess.run(
        [sys.executable, "-m", "exelmap", "demo", "--out", str(out)], cwd=REPO, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-2000:]
    for who in ("model", "no-image model", "model, other log's images", "passthrough"):
        assert f"| val | {who} |" in done.stdout
    reports = {
        who: read_report(out / "reports" / "val" / who / "report.json")
        for who in ("model", "no_image_model", "model_other_log_images", "passthrough")
    }

    def macc(who: str, change: str) -> float:
        return pick(reports[who].rows, "a" if change == "all" else "c", change, 0.3)["macc"]

    # Measured (seed 0): SF 72.0, insertion 69.2, deletion 84.7; no-image 49.2 / 50.0 / 53.0; another log's
    # images 48.8 / 56.6 / 58.4; pass-through 50.0.
    assert macc("passthrough", "all") == 0.5
    assert macc("model", "all") >= macc("passthrough", "all") + 0.15
    for change in ("all", "insertion", "deletion"):
        assert macc("model", change) >= 0.65, change
        assert macc("model", change) >= macc("no_image_model", change) + 0.15, change
    assert macc("model", "all") >= macc("model_other_log_images", "all") + 0.12
