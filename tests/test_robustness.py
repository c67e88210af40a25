"""Kill anywhere, and a corpus of broken inputs: each gives a clear error or follows a documented rule."""

from __future__ import annotations

import copy
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from exelmap.data.prepare import prepare
from exelmap.world.town import WorldConfig, generate_log
from tests.helpers import REPO, crossing, map_dict, straight_lane, write_log


def files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def many_logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("many") / "logs"
    for seed in range(14):
        generate_log(root, seed, WorldConfig(render=False))
    return root


def kill_when(cmd: list[str], folder: Path, shards: int) -> None:
    """Run `cmd`, SIGKILL it once `folder` holds `shards` finished parquet files (or when it ends)."""
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while proc.poll() is None and time.time() < deadline:
        if folder.is_dir() and len(list(folder.glob("*.parquet"))) >= shards:
            break
        time.sleep(0.002)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


@pytest.mark.parametrize("shards", [0, 3, 9])
def test_prepare_and_synth_killed_anywhere_then_rerun_equal_a_clean_run(
    many_logs: Path, tmp_path: Path, shards: int
) -> None:
    clean = tmp_path / "clean"
    prepare(many_logs, clean, progress=False)
    from exelmap.synth.pairs import synthesize

    synthesize(clean, tmp_path / "clean_pairs", progress=False)
    exelmap = [sys.executable, "-m", "exelmap"]
    stages = [
        (["prepare", "--root", str(many_logs)], tmp_path / "killed", clean),
        (["synth", "--data", str(clean)], tmp_path / "killed_pairs", tmp_path / "clean_pairs"),
    ]
    for args, out, reference in stages:
        cmd = [*exelmap, *args, "--out", str(out), "--quiet"]
        kill_when(cmd, out / "frames", shards)
        for shard in out.rglob("*.parquet"):  # whatever a reader sees is complete
            pq.read_table(shard)
        done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        assert files(out) == files(reference)


GOOD = map_dict([straight_lane(1, 0, 20, successors=[2]), straight_lane(2, 20, 40)], [crossing(50, 10.0, -4.0, 4.0)])


def mutated(fn) -> dict:
    m = copy.deepcopy(GOOD)
    fn(m)
    return m


CORPUS: dict[str, tuple[object, str | None]] = {
    # name: (map content, expected failure text or None for "converted, by a documented rule")
    "truncated-json": (json.dumps(GOOD)[:-40], "invalid JSON"),
    "not-an-object": ("[1, 2, 3]", "top level is list"),
    "layer-wrong-type": (mutated(lambda m: m.update(lane_segments=[1, 2])), "expected an object keyed by id"),
    "point-wrong-type": (
        mutated(lambda m: m["lane_segments"]["1"]["left_lane_boundary"][0].update(x="a")),
        "'a' is not a number",
    ),
    "bool-coordinate": (
        mutated(lambda m: m["lane_segments"]["1"]["left_lane_boundary"][0].update(x=True)),
        "True is not a number",
    ),
    "id-wrong-type": (mutated(lambda m: m["lane_segments"]["1"].update(id="1")), "'1' is not an integer id"),
    "successor-wrong-type": (
        mutated(lambda m: m["lane_segments"]["1"].update(successors=["2"])),
        "'2' is not an integer id",
    ),
    "missing-boundary": (mutated(lambda m: m["lane_segments"]["2"].pop("right_lane_boundary")), "missing key"),
    "missing-crossing-edge": (mutated(lambda m: m["pedestrian_crossings"]["50"].pop("edge2")), "missing key"),
    "nan": (mutated(lambda m: m["lane_segments"]["2"]["left_lane_boundary"][1].update(y=math.nan)), "non-finite"),
    "inf": (mutated(lambda m: m["lane_segments"]["2"]["left_lane_boundary"][1].update(z=-math.inf)), "non-finite"),
    "huge": (mutated(lambda m: m["lane_segments"]["2"]["left_lane_boundary"][1].update(x=3e9)), "implausible"),
    "one-point": (
        mutated(lambda m: m["pedestrian_crossings"]["50"].update(edge1=[{"x": 0, "y": 0, "z": 0}])),
        "1 point(s), at least 2 needed",
    ),
    "duplicate-id": (
        mutated(lambda m: m["lane_segments"].update({"7": {**m["lane_segments"]["1"]}})),
        "id 1 is stored under key '7'",
    ),
    "duplicate-json-key": (
        json.dumps(GOOD).replace('"lane_segments": {', '"lane_segments": {"2": {}, ', 1),
        "duplicate JSON key '2'",
    ),
    "key-id-mismatch": (mutated(lambda m: m["lane_segments"]["2"].update(id=9)), "is stored under key"),
    "unknown-lane-type": (mutated(lambda m: m["lane_segments"]["2"].update(lane_type="TRAM")), "unknown value"),
    "crossing-id-equals-lane-id": (
        mutated(lambda m: m["pedestrian_crossings"].update({"1": {**m["pedestrian_crossings"].pop("50"), "id": 1}})),
        "crossing id equals a lane segment id",
    ),
    "degenerate-crossing": (
        mutated(lambda m: m["pedestrian_crossings"]["50"].update(edge2=m["pedestrian_crossings"]["50"]["edge1"])),
        "edges coincide",
    ),
    # Documented rules: converted.
    "cyclic-successors": (mutated(lambda m: m["lane_segments"]["2"].update(successors=[1])), None),
    "self-successor": (mutated(lambda m: m["lane_segments"]["2"].update(successors=[2])), None),
    "successor-outside-map": (mutated(lambda m: m["lane_segments"]["2"].update(successors=[12345])), None),
    "crossing-edges-reversed": (
        mutated(lambda m: m["pedestrian_crossings"]["50"].update(edge2=m["pedestrian_crossings"]["50"]["edge2"][::-1])),
        None,
    ),
    "extra-keys": (mutated(lambda m: m["lane_segments"]["1"].update(centerline=[], note="x")), None),
    "no-crossing-layer": (mutated(lambda m: m.pop("pedestrian_crossings")), None),
    "empty-map": ({"lane_segments": {}, "pedestrian_crossings": {}, "drivable_areas": {}}, None),
    "key-order": ({k: GOOD[k] for k in reversed(list(GOOD))}, None),
}


def test_fuzz_corpus(tmp_path: Path) -> None:
    root = tmp_path / "logs"
    for name, (content, _) in CORPUS.items():
        write_log(root, name, content if isinstance(content, str) else json.dumps(content))
    summary = prepare(root, tmp_path / "ds", progress=False)
    results = {r.log_id: r for r in summary.results}
    for name, (_, expected) in CORPUS.items():
        r = results[name]
        if expected is None:
            assert r.status == "ok", (name, r.reason)
        else:
            assert r.status == "failed" and expected in r.reason, (name, r.reason)
            assert r.reason.startswith(f"log {name}: ") and "\n" not in r.reason
    assert results["empty-map"].counts["elements"] == 0 and results["empty-map"].counts["frames"] == 101 // 10 + 1


@pytest.mark.slow
def test_ray_executor_gives_the_same_shards(many_logs: Path, tmp_path: Path) -> None:
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'exelmap[ray]')")
    from exelmap.synth.pairs import synthesize

    local = prepare(many_logs, tmp_path / "local", progress=False)
    remote = prepare(many_logs, tmp_path / "ray", workers=2, progress=False, executor="ray")
    assert [r.status for r in remote.results] == [r.status for r in local.results] == ["ok"] * 14
    assert files(tmp_path / "ray") == files(tmp_path / "local")
    synthesize(tmp_path / "local", tmp_path / "pairs_local", progress=False)
    synthesize(tmp_path / "local", tmp_path / "pairs_ray", workers=2, progress=False, executor="ray")
    assert files(tmp_path / "pairs_ray") == files(tmp_path / "pairs_local")
