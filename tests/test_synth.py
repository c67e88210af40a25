"""`synth` on the real fixtures and generated logs: determinism, labels consistent with geometry, edits, TbV."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import shapely
from typer.testing import CliRunner

from exelmap.cli import app
from exelmap.data.av2_map import read_log_map
from exelmap.data.dataset import PreparedDataset
from exelmap.errors import DataError, UsageError
from exelmap.synth.changes import polygon_iou
from exelmap.synth.edits import city_to_wgs84, wgs84_to_city
from exelmap.synth.pairs import SynthConfig, synthesize, synthesize_tbv
from exelmap.synth.propose import propose
from exelmap.synth.tbv import read_tbv_annotations, tbv_log_ids
from tests.helpers import AV2_LOG_IDS


def files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def outline(element: dict) -> shapely.Polygon:
    left = np.asarray(element["left"]).reshape(-1, 3)[:, :2]
    right = np.asarray(element["right"]).reshape(-1, 3)[:, :2]
    return shapely.Polygon(np.concatenate([left, right[::-1]]))


@pytest.fixture(scope="module")
def edit_file(prepared: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Proposals for the fixture logs, used as manual insertion edits."""
    path = tmp_path_factory.mktemp("edits") / "proposals.geojson"
    proposals = propose(prepared, path, per_log=2, seed=3, progress=False)
    assert len(proposals) >= 3
    return path


@pytest.fixture(scope="module")
def pairs(prepared: Path, edit_file: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pairs")
    summary = synthesize(prepared, out, SynthConfig(seed=1, deletions_per_log=2), edits=[edit_file], progress=False)
    assert not summary.failed, summary.failed
    return out


def test_same_seed_same_bytes(prepared: Path, edit_file: Path, pairs: Path, tmp_path: Path) -> None:
    again = synthesize(
        prepared, tmp_path / "a", SynthConfig(seed=1, deletions_per_log=2), edits=[edit_file], progress=False, workers=2
    )
    assert not again.failed
    assert files(tmp_path / "a") == {k: v for k, v in files(pairs).items()}
    other = synthesize(prepared, tmp_path / "b", SynthConfig(seed=2, deletions_per_log=2), progress=False)
    first = pq.read_table(pairs / "changes.parquet").to_pylist()
    second = pq.read_table(tmp_path / "b" / "changes.parquet").to_pylist()
    assert {r["element_id"] for r in first if r["source"] == "random"} != {r["element_id"] for r in second}
    assert other.total("insertions") == 6


def test_manifest_counts_and_ratio(pairs: Path) -> None:
    manifest = json.loads((pairs / "manifest.json").read_text())
    changes = pq.read_table(pairs / "changes.parquet").to_pylist()
    assert manifest["kind"] == "exelmap.pairs"
    assert manifest["counts"]["insertions"] == sum(r["type"] == "insertion" for r in changes) == 6
    assert manifest["counts"]["deletions"] == sum(r["type"] == "deletion" for r in changes) >= 3
    ins, dels = manifest["counts"]["insertions"], manifest["counts"]["deletions"]
    assert manifest["counts"]["insertion_to_deletion"] == f"{ins / dels:.2f}:1"
    assert {r["source"] for r in changes} == {"random", "manual"}
    assert all(r["frames_visible"] >= 1 for r in changes)  # random deletions only among visible crossings


@pytest.mark.parametrize("log", AV2_LOG_IDS)
def test_labels_consistent_with_geometry(pairs: Path, prepared: Path, log: str) -> None:
    frames = pq.read_table(pairs / "frames" / f"{log}.parquet").to_pylist()
    prepared_frames = pq.read_table(prepared / "frames" / f"{log}.parquet").to_pylist()
    stale = pq.read_table(pairs / "maps" / f"{log}.parquet")
    stale_ids = set(stale["element_id"].to_pylist())
    for frame, before in zip(frames, prepared_frames, strict=True):
        prior = {(e["element_id"], tuple(e["centerline"])): e for e in frame["prior"]}
        prior_ids = {e["element_id"] for e in frame["prior"]}
        current = [e for e in frame["target"] if e["change"] != 2]
        assert frame["has_insertion"] == any(e["change"] == 1 for e in frame["target"])
        assert frame["has_deletion"] == any(e["change"] == 2 for e in frame["target"])
        # The current map is what prepare produced (the world); the prior adds/removes the synthetic changes.
        assert [(e["element_id"], e["centerline"]) for e in current] == [
            (e["element_id"], e["centerline"]) for e in before["elements"]
        ]
        for e in frame["target"]:
            if e["change"] == 0:
                key = (e["element_id"], tuple(e["centerline"]))
                assert {k: v for k, v in e.items() if k not in ("change", "changed_sides")} == prior[
                    key
                ]  # as in the prior
                assert e["changed_sides"] == 0
            elif e["change"] == 1:
                assert e["element_id"] not in prior_ids and e["element_id"] not in stale_ids
                # No counterpart in the prior (real AV2 crossings at a corner overlap each other up to IoU 0.07).
                assert all(polygon_iou(outline(e), outline(p)) < 0.5 for p in frame["prior"] if p["kind"] == 1)
            else:
                assert e["element_id"] in prior_ids and e["element_id"] in stale_ids
                assert all(polygon_iou(outline(e), outline(c)) < 0.5 for c in current if c["kind"] == 1)


def test_wgs84_edit_lands_at_its_city_position(prepared: Path, tmp_path: Path) -> None:
    dataset = PreparedDataset(prepared)
    log = AV2_LOG_IDS[1]
    poses = np.asarray(dataset.frames(log, ["city_SE3_ego"])["city_SE3_ego"].to_pylist()).reshape(-1, 4, 4)
    # A 3 m x 12 m crossing 8 m ahead of the first pose, across the driving direction.
    pose = poses[0]
    fwd, left = pose[:2, 0], pose[:2, 1]
    center = pose[:2, 3] + 8 * fwd
    corners = np.array(
        [
            center - 1.5 * fwd - 6 * left,
            center - 1.5 * fwd + 6 * left,
            center + 1.5 * fwd + 6 * left,
            center + 1.5 * fwd - 6 * left,
        ]
    )
    lon_lat = city_to_wgs84(corners, dataset.city(log))
    assert np.allclose(wgs84_to_city(lon_lat, dataset.city(log)), corners, atol=1e-3)
    ring = np.concatenate([lon_lat, lon_lat[:1]]).tolist()
    edit = tmp_path / "edit.geojson"
    edit.write_text(
        json.dumps(
            {
                "type": "FeatureCollection",
                "features": [
                    {
                        "type": "Feature",
                        "properties": {"log_id": log, "change": "insert_crossing"},
                        "geometry": {"type": "Polygon", "coordinates": [ring]},
                    }
                ],
            }
        )
    )
    summary = synthesize(prepared, tmp_path / "p", SynthConfig(deletions_per_log=0), edits=[edit], progress=False)
    assert not summary.failed
    (row,) = pq.read_table(tmp_path / "p" / "changes.parquet").to_pylist()
    polygon = np.asarray(row["polygon"]).reshape(-1, 3)
    assert row["type"] == "deletion" and row["source"] == "manual"
    # The crossing's outline is the edit's polygon: same corners (to 1 cm), same area.
    assert np.allclose(sorted(map(tuple, polygon[:-1, :2].round(2))), sorted(map(tuple, corners.round(2))), atol=0.011)
    assert polygon_iou(shapely.Polygon(polygon[:, :2]), shapely.Polygon(corners)) > 0.999
    # Heights come from the log's ground raster: close to the ego's height nearby.
    assert np.all(np.abs(polygon[:, 2] - pose[2, 3]) < 2.0)


def test_tbv_gps_and_city_coordinates_agree_under_our_conversion(fixtures: Path) -> None:
    """The TbV labels carry each event's city and GPS coordinates: converting GPS lands on the city position."""
    entries = json.loads((fixtures / "tbv" / "tbv_val_split_annotations.json").read_text())
    checked = 0
    for entry in entries:
        for event in entry["events"]:
            if "GPS Coords" not in event:
                continue
            lat, lon = event["GPS Coords"]
            errors = [
                np.linalg.norm(wgs84_to_city(np.array([[lon, lat]]), city)[0] - event["City Coords"])
                for city in ("ATX", "DTW", "MIA", "PAO", "PIT", "WDC")
            ]
            assert min(errors) < 1.0, errors
            checked += 1
    assert checked == 66


def test_tbv_label_file_parses_completely(fixtures: Path) -> None:
    events = read_tbv_annotations(fixtures / "tbv" / "tbv_val_split_annotations.json")
    kinds = [e.change_type for e in events]
    assert kinds.count("delete_crosswalk") == 46 and kinds.count("insert_crosswalk") == 20
    assert kinds.count("lane_geometry_change") == 147
    assert len({e.log_id for e in events if e.polygon is not None}) == 33
    assert all(e.polygon.shape == (4, 2) for e in events if e.polygon is not None)
    ids = tbv_log_ids(fixtures / "tbv" / "tbv_val_split_annotations.json")
    without = [i for i in ids if i not in {e.log_id for e in events}]
    assert len(ids) == 111 and len(without) == 6 and sum(i.endswith("__Summer_2020") for i in without) == 4


def test_synth_tbv_on_a_dataset_without_its_logs_names_the_right_count(prepared: Path, fixtures: Path) -> None:
    with pytest.raises(UsageError, match="none of the 33 annotated TbV logs with crosswalk changes"):
        synthesize_tbv(prepared, fixtures / "tbv" / "tbv_val_split_annotations.json", Path("unused"), progress=False)


def test_proposals_on_drivable_area_non_overlapping_and_visible(prepared: Path, av2_val: Path, edit_file: Path) -> None:
    dataset = PreparedDataset(prepared)
    doc = json.loads(edit_file.read_text())
    by_log: dict[str, list[shapely.Polygon]] = {}
    for feature in doc["features"]:
        log = feature["properties"]["log_id"]
        ring = np.asarray(feature["geometry"]["coordinates"][0])
        by_log.setdefault(log, []).append(shapely.Polygon(wgs84_to_city(ring, dataset.city(log))))
    for log, polygons in by_log.items():
        static = read_log_map(av2_val / log, drivable_areas=True).static_map
        drivable = shapely.union_all([shapely.Polygon(a.xyz[:, :2]) for a in static.vector_drivable_areas.values()])
        crossings = [shapely.Polygon(c.polygon[:, :2]) for c in static.vector_pedestrian_crossings.values()]
        poses = np.asarray(dataset.frames(log, ["city_SE3_ego"])["city_SE3_ego"].to_pylist()).reshape(-1, 4, 4)
        for i, p in enumerate(polygons):
            assert drivable.buffer(0.5).contains(p)
            assert all(p.distance(c) >= 0.99 for c in crossings)
            assert all(p.distance(q) >= 0.99 for q in polygons[i + 1 :])
            assert np.min(np.linalg.norm(poses[:, :2, 3] - np.asarray(p.centroid.coords[0]), axis=1)) < 25


def feature(log: str, corners: list, change: str = "insert_crossing") -> dict:
    ring = [*corners, corners[0]]
    return {
        "type": "Feature",
        "properties": {"log_id": log, "change": change},
        "geometry": {"type": "Polygon", "coordinates": [ring]},
    }


def test_invalid_edits_name_file_and_feature(prepared: Path, tmp_path: Path) -> None:
    dataset = PreparedDataset(prepared)
    log = AV2_LOG_IDS[1]
    pose = np.asarray(dataset.frames(log, ["city_SE3_ego"])["city_SE3_ego"][0].as_py()).reshape(4, 4)
    c = pose[:2, 3] + 8 * pose[:2, 0]
    fwd, left = pose[:2, 0], pose[:2, 1]
    good = [c - 1.5 * fwd - 6 * left, c - 1.5 * fwd + 6 * left, c + 1.5 * fwd + 6 * left, c + 1.5 * fwd - 6 * left]
    existing = dataset.map_elements(log)
    seen = set(dataset.frames(log, ["elements"])["elements"].combine_chunks().flatten().field("element_id").to_pylist())
    k = next(int(i) for i in np.nonzero(existing.kind == 1)[0] if existing.element_id[i] in seen)
    a, b = existing.offsets[k], existing.offsets[k + 1]
    on_crossing = [existing.left[a, :2], existing.left[b - 1, :2], existing.right[b - 1, :2], existing.right[a, :2]]
    far = [p + 500.0 for p in good]
    tiny = [c, c + 0.2 * fwd, c + 0.2 * fwd + 0.2 * left, c + 0.2 * left]
    bowtie = [good[0], good[2], good[1], good[3]]
    cases = {
        "3 corners": (feature(log, [list(p) for p in good[:3]]), "exactly 4 distinct corners"),
        "unknown log": (feature("no-such-log", [list(p) for p in good]), "unknown log_id 'no-such-log'"),
        "not visible": (feature(log, [list(p) for p in far]), "not visible from any frame"),
        "overlap": (feature(log, [list(map(float, p)) for p in on_crossing]), "overlaps an existing crossing"),
        "size": (feature(log, [list(p) for p in tiny]), "implausible crossing size"),
        "self-intersecting": (feature(log, [list(p) for p in bowtie]), "not a valid polygon"),
        "change": (feature(log, [list(p) for p in good], change="delete_crossing"), "expected 'insert_crossing'"),
    }
    for name, (bad, message) in cases.items():
        path = tmp_path / f"{name}.geojson"
        doc = {"type": "FeatureCollection", "frame": "city", "features": [feature(log, [list(p) for p in good]), bad]}
        path.write_text(json.dumps(doc, default=float))
        with pytest.raises(DataError) as info:
            synthesize(prepared, tmp_path / name, edits=[path], progress=False)
        text = str(info.value)
        assert f"{path}: feature 1" in text and message in text, (name, text)
        assert not (tmp_path / name).exists()  # nothing written


def test_synth_tbv_on_generated_logs(tmp_path: Path) -> None:
    from exelmap.data.prepare import prepare
    from exelmap.world.town import generate_log

    log_dirs = [generate_log(tmp_path / "logs", seed) for seed in (11, 12, 13)]
    prepare(tmp_path / "logs", tmp_path / "ds", progress=False)
    dataset = PreparedDataset(tmp_path / "ds")
    log = log_dirs[0].name
    elements = dataset.map_elements(log)
    frame_ids = set(
        dataset.frames(log, ["elements"])["elements"].combine_chunks().flatten().field("element_id").to_pylist()
    )
    visible = [i for i in np.nonzero(elements.kind == 1)[0] if elements.element_id[i] in frame_ids]
    k = int(visible[0])
    a, b = elements.offsets[k], elements.offsets[k + 1]
    mapped = np.array(
        [elements.left[a, :2], elements.left[b - 1, :2], elements.right[b - 1, :2], elements.right[a, :2]]
    )
    pose = np.asarray(dataset.frames(log, ["city_SE3_ego"])["city_SE3_ego"][5].as_py()).reshape(4, 4)
    c, fwd, left = pose[:2, 3] + 5 * pose[:2, 0], pose[:2, 0], pose[:2, 1]
    new = np.array(
        [c - 1.5 * fwd - 6 * left, c - 1.5 * fwd + 6 * left, c + 1.5 * fwd + 6 * left, c + 1.5 * fwd - 6 * left]
    )
    annotations = [
        {
            "log_id": log,
            "events": [
                {"change_type": "delete_crosswalk", "polygon": (mapped + 0.3).tolist()},
                {"change_type": "insert_crosswalk", "polygon": new.tolist()},
                {"change_type": "delete_crosswalk", "polygon": (mapped + 400).tolist()},
                {"change_type": "lane_geometry_change", "change_endpoints": []},
            ],
        },
        {"log_id": log_dirs[1].name, "events": [{"change_type": "lane_geometry_change", "change_endpoints": []}]},
        {"log_id": "absent-log", "events": [{"change_type": "insert_crosswalk", "polygon": new.tolist()}]},
        {"log_id": log_dirs[2].name, "events": []},  # a log without any change: a negative sequence
    ]
    path = tmp_path / "annotations.json"
    path.write_text(json.dumps(annotations))
    summary = synthesize_tbv(tmp_path / "ds", path, tmp_path / "pairs", progress=False)
    # Logs with crosswalk events, and those without any event; not the one with lane changes only.
    assert [r.log_id for r in summary.results] == sorted([log, log_dirs[2].name])
    negative = next(r for r in summary.results if r.log_id == log_dirs[2].name)
    assert negative.counts["insertions"] == negative.counts["deletions"] == 0
    only = synthesize_tbv(tmp_path / "ds", path, tmp_path / "pairs_none", progress=False, no_change_logs="none")
    assert [r.log_id for r in only.results] == [log]
    report = json.loads((tmp_path / "pairs" / "tbv_report.json").read_text())
    statuses = [r["status"].split(":")[0] for r in report]
    assert statuses == [
        "labelled",
        "labelled",
        "unmatched",
        "not labelled (lane geometry changes are not modelled yet)",
        "log not in the dataset",
    ]
    changes = {r["type"]: r for r in pq.read_table(tmp_path / "pairs" / "changes.parquet").to_pylist()}
    assert changes["deletion"]["element_id"] == int(elements.element_id[k])
    assert changes["insertion"]["source"] == "tbv" and changes["insertion"]["frames_visible"] >= 1
    stale = set(pq.read_table(tmp_path / "pairs" / "maps" / f"{log}.parquet")["element_id"].to_pylist())
    assert int(elements.element_id[k]) in stale and changes["insertion"]["element_id"] not in stale


def test_cli_synth(prepared: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(
        app, ["synth", "--data", str(prepared), "--out", str(tmp_path / "p"), "--quiet", "--delete-rate", "0.5"]
    )
    assert result.exit_code == 0, result.output
    assert "insertions" in result.output
    result = runner.invoke(
        app,
        [
            "synth",
            "--data",
            str(prepared),
            "--out",
            str(tmp_path / "q"),
            "--delete-rate",
            "0.5",
            "--deletions-per-log",
            "2",
        ],
    )
    assert result.exit_code == 2 and result.output.startswith("error: ")
    result = runner.invoke(app, ["synth", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "r")])
    assert result.exit_code == 2 and "not an exelmap dataset" in result.output
    for sub in ("propose", "tbv"):
        assert runner.invoke(app, ["synth", sub, "--help"]).exit_code == 0


def test_shards_of_another_config_are_refused(prepared: Path, av2_val: Path, tmp_path: Path) -> None:
    import shutil

    from exelmap.data.prepare import PrepareConfig, prepare

    mixed = tmp_path / "mixed"
    shutil.copytree(prepared, mixed)
    other = tmp_path / "other"
    prepare(av2_val, other, PrepareConfig(fov_x=10, fov_y=10), progress=False)
    log = AV2_LOG_IDS[0]
    shutil.copy(other / "frames" / f"{log}.parquet", mixed / "frames" / f"{log}.parquet")
    summary = synthesize(mixed, tmp_path / "p", progress=False)
    (failed,) = summary.failed
    assert failed.log_id == log and "differs from the SHA-256 in the manifest" in failed.reason
    assert len(summary.results) == 3 and not (tmp_path / "p" / "frames" / f"{log}.parquet").exists()


def test_a_corrupt_shard_fails_its_log_only(prepared: Path, tmp_path: Path) -> None:
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(prepared, broken)
    log = AV2_LOG_IDS[2]
    shard = broken / "frames" / f"{log}.parquet"
    shard.write_bytes(shard.read_bytes()[:1000])
    result = CliRunner().invoke(app, ["synth", "--data", str(broken), "--out", str(tmp_path / "p"), "--quiet"])
    assert result.exit_code == 1
    failed = [line for line in result.output.splitlines() if line.startswith("failed: ")]
    assert len(failed) == 1 and log in failed[0] and "differs from the SHA-256 in the manifest" in failed[0]
    assert sorted(p.stem for p in (tmp_path / "p" / "frames").iterdir()) == sorted(AV2_LOG_IDS[:2])
    assert not list((tmp_path / "p").rglob(".*tmp"))
