"""The generated AV2-layout world: readable by av2 and prepare, deterministic, and consistent like real maps."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import shapely
from av2.geometry.camera.pinhole_camera import PinholeCamera
from av2.map.map_api import ArgoverseStaticMap
from typer.testing import CliRunner

from exelmap.cli import app
from exelmap.data.dataset import PairsDataset, load_pairs
from exelmap.data.poses import read_poses
from exelmap.data.predictions import passthrough, write_predictions
from exelmap.data.prepare import prepare
from exelmap.eval.evaluate import pick, read_report
from exelmap.world.town import WorldConfig, generate_log, twin_log_id
from exelmap.world.twins import twin_accuracy, twin_rows
from tests.helpers import REPO


def files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_other_town(tmp_path: Path) -> None:
    a = generate_log(tmp_path / "a", seed=7)
    b = generate_log(tmp_path / "b", seed=7)
    c = generate_log(tmp_path / "c", seed=8)
    assert a.name == b.name and files(a) == files(b)
    assert c.name != a.name


def test_an_unchanged_twin_differs_from_its_log_only_in_the_changed_paint(tmp_path: Path) -> None:
    """The twin of a log with real changes: same drive, map and rig under another id, painted as mapped, no
    changes listed; its images differ from the log's only where a changed crossing is in view."""
    config = WorldConfig(real_changes=1)
    log = generate_log(tmp_path / "log", seed=5, config=config)
    twin = generate_log(tmp_path / "twin", seed=5, config=WorldConfig(real_changes=1, twin=True))
    assert twin.name == twin_log_id(log.name) != log.name
    a, b = files(log), files(twin)
    rename = {k: k.replace(log.name, twin.name) for k in a}
    assert sorted(rename.values()) == sorted(b)
    for k, name in rename.items():
        if k.endswith(".json") and "log_map_archive" in k:
            assert json.loads(a[k]) == json.loads(b[name])  # the same map
        elif k.endswith(".feather"):
            assert a[k] == b[name]  # poses and rig
    assert len(json.loads(a["map_changes.json"])["events"]) == 2
    assert json.loads(b["map_changes.json"]) == {"log_id": twin.name, "events": []}
    images = [k for k in a if k.endswith(".jpg")]
    differ = [k for k in images if a[k] != b[rename[k]]]
    assert 0 < len(differ) < len(images)
    with pytest.raises(ValueError, match="twin"):
        generate_log(tmp_path / "bad", seed=5, config=WorldConfig(twin=True))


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


@pytest.mark.slow
def test_demo_command_runs_the_whole_pipeline(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = CliRunner().invoke(app, ["demo", "--out", str(out), "--logs", "3", "--steps", "10", "--quiet"])
    assert result.exit_code == 0, result.output
    for split, logs in (("train", 1), ("val", 2), ("test", 2)):  # held-out drives come with their twins
        assert len(list((out / "logs" / split).glob("*/map"))) == logs
        assert len(list((out / "dataset" / split / "frames").iterdir())) == logs
    assert json.loads((out / "pairs" / "test" / "tbv_report.json").read_text())[0]["status"] == "labelled"
    for split in ("val", "test"):
        for who in ("model", "passthrough"):
            assert (out / "reports" / split / who / "report.json").is_file()
            twins = json.loads((out / "reports" / split / who / "twins.json").read_text())
            assert set(twins) <= {"insertion", "deletion"} and all(v["pairs"] > 0 for v in twins.values())
    assert "| val | model |" in result.output and "| val | passthrough |" in result.output
    # The map update: both networks' frames fused per log, the updated maps evaluated with their events (j).
    for split in ("val", "test"):
        for who in ("model", "no_image_model"):
            folder = out / "update" / split / who
            assert json.loads((folder / "changes.geojson").read_text())["type"] == "FeatureCollection"
            assert len(list((folder / "maps").glob("*/log_map_archive_*.json"))) == 2
            rows = read_report(out / "reports" / split / f"{who}_fused" / "report.json").rows
            assert {r.strategy for r in rows} >= {"a", "i", "j"}
        assert (
            f"| {split} | model, fused |" in result.output and f"| {split} | no-image model, fused |" in result.output
        )
    assert "(j) inserted crossings" in result.output
    pictures = [line for line in result.output.splitlines() if line.endswith(".png")]
    assert len(pictures) >= 4 and all(Path(p).is_file() for p in pictures)


@pytest.mark.slow
def test_demo_model_learns_from_the_images(tmp_path: Path) -> None:
    """Learning is shown, not assumed: the Quickstart's `exelmap demo` on its defaults, then its trained model on
    the held-out val logs against the pass-through prior and against both controls: the same network trained
    without its camera branch, and the model given another log's cameras (the demo runs once, here, in the slow
    tier).

    Measured with the defaults (30 drives, 2000 steps of 2 samples, seed 0) in docs/benchmarks.md; the margins
    asserted leave room for other machines' arithmetic.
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

    # Measured (seed 0, insertions flagged from 0.4, deletions from 0.7): SF 77.8, insertion 73.4, deletion 84.8 on
    # an Intel Xeon (2026-12-18), 72.5 / 70.3 / 82.2 on an AMD EPYC (2026-12-20); no-image 47.8 / 49.5 / 50.0 and
    # 50.0 / 50.0 / 50.0; another log's images 53.7 / 54.4 / 61.4 and 53.4 / 57.6 / 59.7; pass-through 50.0.
    assert macc("passthrough", "all") == 0.5
    assert macc("model", "all") >= macc("passthrough", "all") + 0.15
    for change in ("all", "insertion", "deletion"):
        assert macc("model", change) >= 0.65, change
        assert macc("model", change) >= macc("no_image_model", change) + 0.15, change
    assert macc("model", "all") >= macc("model_other_log_images", "all") + 0.12
    # On the matched logs a model that does not read the images ties every pair; the model wins most of them
    # (measured, seed 0: insertion 86.1, deletion 88.8 on the Xeon; 75.0, 90.8 on the EPYC).
    twins = twin_accuracy(
        out / "pairs" / "val", {who: out / "predictions" / f"val_{who}.parquet" for who in ("model", "no_image_model")}
    )
    for change in ("insertion", "deletion"):
        assert twins["no_image_model"][change]["acc"] == 0.5, change
        assert twins["model"][change]["acc"] >= 0.65, change
    assert "twin pairs: insertion" in done.stdout
    # The fused update: its updated map is the prior less the deletions and plus the insertions it accepts, so its
    # crossing AP (i) is over the prior's, and its change flags over the fused control's (measured, seed 0, the
    # EPYC, votes weighed by view: AP (i) 84.8 against 70.0; SF 98.8 against 50.0).
    fused = {
        who: read_report(out / "reports" / "val" / f"{who}_fused" / "report.json")
        for who in ("model", "no_image_model")
    }
    fused_ap = pick(fused["model"].rows, "i", obj="ped_crossing")["ap"]
    assert fused_ap >= pick(reports["passthrough"].rows, "i", obj="ped_crossing")["ap"] + 0.05

    def fused_sf(who: str) -> float:
        return pick(fused[who].rows, "a", "all", 0.3)["macc"]

    assert fused_sf("model") >= fused_sf("no_image_model") + 0.15


def test_held_out_splits_pair_every_changed_frame_with_the_same_prior_unchanged(tmp_path: Path) -> None:
    """On the demo's val and test pairs, each log with real changes has an unchanged twin whose frames carry the
    same prior, frame for frame; the paired accuracy on them gives its known answers."""
    from exelmap.world.demo import run_demo

    run_demo(tmp_path, logs=4, no_train=True, images=False, progress=False)
    for split in ("val", "test"):
        pairs = PairsDataset(tmp_path / "pairs" / split)
        changed = {r["log_id"] for r in pairs.changes().to_pylist()}
        assert changed and len(pairs.log_ids()) == 2 * len(changed)
        for log_id in changed:
            columns = ["city_SE3_ego", "prior", "has_insertion", "has_deletion"]
            a = pairs.frames(log_id, columns).to_pydict()
            b = pairs.frames(twin_log_id(log_id), columns).to_pydict()
            assert a["city_SE3_ego"] == b["city_SE3_ego"] and a["prior"] == b["prior"]
            assert any(a["has_insertion"]) and any(a["has_deletion"])
            assert not any(b["has_insertion"]) and not any(b["has_deletion"])
    # Perfect predictions win every pair, the prior ties every one, and each frame's perfect predictions given to
    # the other log of its pair lose every one.
    data = load_pairs(tmp_path / "pairs" / "test")
    row = {key: f for f, key in enumerate(data.frames)}
    changed_of = {twin_log_id(log): log for log in data.log_ids if twin_log_id(log) in data.log_ids}
    partner = np.array([row[(changed_of.get(log) or twin_log_id(log), t)] for log, t in data.frames])
    assert (twin_rows(data.frames) == partner).all()
    offsets = data.target.frame_offsets
    swapped = data.target.take(
        np.concatenate([np.arange(offsets[g], offsets[g + 1]) for g in partner]), np.diff(offsets)[partner]
    )
    cases = {"perfect": (data.target, 1.0), "prior": (passthrough(data.prior), 0.5), "swapped": (swapped, 0.0)}
    paths = {name: tmp_path / f"{name}.parquet" for name in cases}
    for name, (elements, _) in cases.items():
        write_predictions(paths[name], data.frames, replace(elements, score=np.ones(len(elements), np.float32)))
    paired = twin_accuracy(tmp_path / "pairs" / "test", paths)
    for name, (_, expected) in cases.items():
        scores = paired[name]
        assert {c: v["acc"] for c, v in scores.items()} == {"insertion": expected, "deletion": expected}, name
        assert all(v["pairs"] > 0 for v in scores.values())


def test_demo_sizes_make_a_train_only_world_and_bad_sizes_are_refused(tmp_path: Path) -> None:
    """`run_demo(sizes=...)` gives each split the drives asked for (here a world to train on only); sizes that do
    not name the three splits with whole counts, or leave nothing to train on or to hold out, are refused before
    anything is written."""
    from exelmap.errors import UsageError
    from exelmap.world.demo import run_demo

    sizes = {"train": 1, "val": 0, "test": 0}
    run_demo(tmp_path / "w", seed=7, sizes=sizes, no_train=True, images=False, progress=False)
    assert [p.name for p in (tmp_path / "w" / "pairs").iterdir()] == ["train"]
    assert len(PairsDataset(tmp_path / "w" / "pairs" / "train").log_ids()) == 1
    bad_sizes = (
        {"train": 1, "val": 0},
        {"train": 1, "val": 0, "test": 0, "extra": 1},
        {"train": 1.0, "val": 0, "test": 0},
        {"train": True, "val": 0, "test": 0},
        {"train": -1, "val": 1, "test": 0},
    )
    for sizes in bad_sizes:
        with pytest.raises(UsageError, match="sizes must give"):
            run_demo(tmp_path / "bad", sizes=sizes, no_train=True, images=False)  # type: ignore[arg-type]
    for sizes in ({"train": 0, "val": 1, "test": 0}, {"train": 1, "val": 0, "test": 0}):
        with pytest.raises(UsageError, match="needs ≥ 1 train drive"):
            run_demo(tmp_path / "bad", sizes=sizes)
    assert not (tmp_path / "bad").exists()


def _placement_limit():  # bench/placement_limit.py, a script outside the package
    import importlib.util

    spec = importlib.util.spec_from_file_location("placement_limit", REPO / "bench" / "placement_limit.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_placement_reference_fits_a_crossings_edges_where_the_pixels_put_them() -> None:
    """Known answers for `bench/placement_limit.fit_edges`: grey values painted on the bars of a 3 m wide crossing,
    seen by pixels whose ground points are 0.1 m or 1 m apart across it, with noise."""
    fit_edges = _placement_limit().fit_edges
    from exelmap.world.render import ZEBRA_BAR_M, ZEBRA_GAP_M, ZEBRA_START_M

    rng = np.random.default_rng(0)
    length, width = 7.0, 3.0
    corners = np.array([[0.0, 0.0], [length, 0.0], [length, width], [0.0, width]])  # edge1 on y = 0, edge2 on y = 3
    for step_v, tolerance in ((0.1, 0.05), (1.0, 0.5)):
        u, v = np.meshgrid(np.arange(0.05, length, 0.1), np.arange(-2.45, width + 2.5, step_v) + 0.03)
        xy = np.stack([u.ravel(), v.ravel()], 1)
        starts = np.arange(ZEBRA_START_M, length - ZEBRA_BAR_M, ZEBRA_BAR_M + ZEBRA_GAP_M)
        bar = ((xy[:, :1] >= starts) & (xy[:, :1] <= starts + ZEBRA_BAR_M)).any(1)
        for d1, d2 in ((0.0, 0.0), (0.4, -0.7)):  # the template's edges off by d1 (edge1) and d2 (edge2), metres
            painted = bar & (xy[:, 1] >= d1) & (xy[:, 1] <= width + d2)
            grey = np.where(painted, 200.0, 70.0) + rng.normal(0, 8, len(xy))
            got = fit_edges(grey, xy, corners)
            assert got is not None
            assert abs(got[0] - d1) <= tolerance and abs(got[1] - d2) <= tolerance, (step_v, d1, d2, got)
    # A crossing of which one edge is not seen is not fitted.
    seen = xy[:, 1] < 1.0
    assert fit_edges(grey[seen], xy[seen], corners) is None
