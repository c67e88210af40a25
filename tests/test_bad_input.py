"""Bad input: each broken log is reported with log, file and field; the other logs are converted."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from exelmap.cli import app
from exelmap.data.prepare import PrepareConfig, prepare
from tests.helpers import crossing, map_dict, straight_lane, write_log

GOOD = map_dict(
    [straight_lane(1, 0, 10, successors=[2]), straight_lane(2, 10, 30)],
    [crossing(50, 20.0, -2.0, 2.0)],
)


def bad_maps() -> dict[str, tuple[object, str]]:
    """log id → (map content, text the failure reason must contain)."""
    nan = json.loads(json.dumps(GOOD))
    nan["lane_segments"]["2"]["left_lane_boundary"][1]["x"] = math.nan
    inf = json.loads(json.dumps(GOOD))
    inf["pedestrian_crossings"]["50"]["edge1"][0]["y"] = math.inf
    short = json.loads(json.dumps(GOOD))
    short["lane_segments"]["1"]["right_lane_boundary"] = short["lane_segments"]["1"]["right_lane_boundary"][:1]
    missing_key = json.loads(json.dumps(GOOD))
    del missing_key["lane_segments"]["1"]["successors"]
    wrong_type = json.loads(json.dumps(GOOD))
    wrong_type["lane_segments"]["2"]["left_lane_boundary"][0]["y"] = "1.5"
    bad_mark = json.loads(json.dumps(GOOD))
    bad_mark["lane_segments"]["1"]["left_lane_mark_type"] = "ZIGZAG"
    return {
        "bad-truncated": (json.dumps(GOOD)[:200], "invalid JSON"),
        "bad-nan": (nan, 'lane_segments["2"].left_lane_boundary[1].x: non-finite coordinate nan'),
        "bad-inf": (inf, 'pedestrian_crossings["50"].edge1[0].y: non-finite coordinate inf'),
        "bad-short": (short, 'lane_segments["1"].right_lane_boundary: 1 point(s), at least 2 needed'),
        "bad-missing-key": (missing_key, 'lane_segments["1"].successors: missing key'),
        "bad-wrong-type": (wrong_type, "'1.5' is not a number"),
        "bad-mark": (bad_mark, "left_lane_mark_type: unknown value 'ZIGZAG'"),
        "bad-no-layer": ({"pedestrian_crossings": {}}, "lane_segments: missing layer"),
    }


@pytest.fixture
def mixed_root(tmp_path: Path) -> Path:
    root = tmp_path / "logs"
    write_log(root, "good-a", GOOD)
    write_log(root, "good-b", GOOD)
    for log_id, (content, _) in bad_maps().items():
        write_log(root, log_id, json.dumps(content) if isinstance(content, dict) else content)
    write_log(root, "bad-no-map", None)
    no_poses = write_log(root, "bad-no-poses", GOOD)
    (no_poses / "city_SE3_egovehicle.feather").unlink()
    return root


def test_each_bad_log_is_reported_and_others_converted(mixed_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    summary = prepare(mixed_root, out, progress=False)
    reasons = {r.log_id: r.reason for r in summary.failed}
    expected = {k: v for k, (_, v) in bad_maps().items()}
    expected |= {"bad-no-map": "no vector map", "bad-no-poses": "missing ego poses"}
    assert set(reasons) == set(expected)
    for log_id, text in expected.items():
        reason = reasons[log_id]
        assert text in reason, reason
        assert reason.startswith(f"log {log_id}: ") and "\n" not in reason
        assert "Traceback" not in reason
    assert "log_map_archive_bad-nan____PIT_city_00000.json" in reasons["bad-nan"]
    # Good logs are written; bad logs leave nothing behind, and no temporary file remains anywhere.
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["good-a.parquet", "good-b.parquet"]
    assert sorted(p.name for p in (out / "maps").iterdir()) == ["good-a.parquet", "good-b.parquet"]
    assert pq.read_table(out / "frames" / "good-a.parquet").num_rows == 11
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["logs"]["bad-nan"]["status"] == "failed"
    assert manifest["logs"]["bad-nan"]["reason"] == reasons["bad-nan"]
    assert manifest["counts"]["logs_failed"] == len(expected)


def test_cli_exit_codes_and_one_line_errors(mixed_root: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["prepare", "--root", str(mixed_root), "--out", str(tmp_path / "ds"), "--quiet"])
    assert result.exit_code == 1
    assert "Traceback" not in result.output
    failed = [line for line in result.output.splitlines() if line.startswith("failed: ")]
    assert len(failed) == 10 and any("left_lane_boundary[1].x" in line for line in failed)

    good = tmp_path / "good"
    write_log(good, "good-a", GOOD)
    result = runner.invoke(app, ["prepare", "--root", str(good), "--out", str(tmp_path / "ds2"), "--quiet"])
    assert result.exit_code == 0, result.output

    for root in (tmp_path / "missing", tmp_path / "empty"):
        if root.name == "empty":
            root.mkdir()
        result = runner.invoke(app, ["prepare", "--root", str(root), "--out", str(tmp_path / "ds3")])
        assert result.exit_code == 2
        assert len(result.output.strip().splitlines()) == 1 and result.output.startswith("error: ")


def test_drop_policy_drops_the_element_and_warns(tmp_path: Path) -> None:
    content, _ = bad_maps()["bad-nan"]
    write_log(tmp_path / "logs", "nan-log", json.dumps(content))
    summary = prepare(tmp_path / "logs", tmp_path / "ds", PrepareConfig(on_bad_element="drop"), progress=False)
    (result,) = summary.results
    assert result.status == "ok"
    assert result.counts["av2_lane_segments"] == 1
    assert len(result.warnings) == 1 and 'lane_segments["2"].left_lane_boundary[1].x' in result.warnings[0]
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert manifest["logs"]["nan-log"]["warnings"] == result.warnings


def test_extra_keys_and_key_order_do_not_matter(tmp_path: Path) -> None:
    reordered = {
        "drivable_areas": {},
        "lane_segments": {
            k: dict(reversed(list({**v, "centerline": v["left_lane_boundary"]}.items())))
            for k, v in GOOD["lane_segments"].items()
        },
        "pedestrian_crossings": GOOD["pedestrian_crossings"],
        "extra_layer": {"1": {"anything": True}},
    }
    write_log(tmp_path / "a", "log", GOOD)
    write_log(tmp_path / "b", "log", reordered)
    prepare(tmp_path / "a", tmp_path / "da", progress=False)
    prepare(tmp_path / "b", tmp_path / "db", progress=False)
    a = pq.read_table(tmp_path / "da" / "frames" / "log.parquet")
    b = pq.read_table(tmp_path / "db" / "frames" / "log.parquet")
    assert a.equals(b)


def test_a_log_folder_as_root_and_dataset_root_with_splits(tmp_path: Path) -> None:
    log = write_log(tmp_path / "data" / "train", "log-1", GOOD)
    write_log(tmp_path / "data" / "val", "log-2", GOOD)
    summary = prepare(tmp_path / "data", tmp_path / "ds", progress=False)
    assert {r.log_id: r.split for r in summary.results} == {"log-1": "train", "log-2": "val"}
    summary = prepare(log, tmp_path / "ds1", progress=False)
    assert [r.log_id for r in summary.results] == ["log-1"]
