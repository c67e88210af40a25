"""Strategies (a)–(f) on a hand-made case with known answers; predictions validation; baselines; the command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from exelmap.cli import app
from exelmap.data.change import CHANGE_TYPES, Change
from exelmap.data.elements import LANE, PED_CROSSING
from exelmap.data.predictions import FrameElements, passthrough, probabilities, read_predictions, write_predictions
from exelmap.errors import DataError
from exelmap.eval.baselines import diff_against_prior
from exelmap.eval.evaluate import evaluate, read_report
from exelmap.eval.evaluate import pick as lookup
from exelmap.eval.strategies import EvalConfig, ReportRow, accuracies, all_strategies


def crossing(x0: float, y0: float = 0.0) -> np.ndarray:
    """A 3 m wide, 10 m long crossing: edges along y at x0 ± 1.5."""
    y = np.linspace(y0 - 5, y0 + 5, 10)
    left = np.stack([np.full(10, x0 - 1.5), y, np.zeros(10)], axis=1)
    right = np.stack([np.full(10, x0 + 1.5), y, np.zeros(10)], axis=1)
    return np.stack([(left + right) / 2, left, right])


def lane(y0: float) -> np.ndarray:
    x = np.linspace(-20, 20, 10)
    c = np.stack([x, np.full(10, y0), np.zeros(10)], axis=1)
    return np.stack([c, c + [0, 1.75, 0], c - [0, 1.75, 0]])


def frames(items: list[list[tuple]]) -> FrameElements:
    """Per frame: (kind, points, score, p_insert, p_delete)."""
    flat = [e for f in items for e in f]
    n = len(flat)
    return FrameElements(
        frame_offsets=np.concatenate([[0], np.cumsum([len(f) for f in items])]).astype(np.int64),
        kind=np.asarray([e[0] for e in flat], np.int8),
        points=np.asarray([e[1] for e in flat], np.float64).reshape(n, 3, 10, 3),
        left_type=np.zeros(n, np.int8),
        right_type=np.zeros(n, np.int8),
        score=np.asarray([e[2] for e in flat], np.float32),
        p_change=probabilities(n, p_insert=[e[3] for e in flat], p_delete=[e[4] for e in flat]),
        changed_sides=np.zeros(n, np.int8),
    )


L, X, Y, Z = lane(-5), crossing(5), crossing(-8), crossing(12)
TARGET = frames(
    [
        [(PED_CROSSING, X, 1, 1, 0), (LANE, L, 1, 0, 0)],  # frame 0: an insertion
        [(PED_CROSSING, Y, 1, 0, 1)],  # frame 1: a deletion
        [(LANE, L, 1, 0, 0)],  # frame 2: unchanged
        [(LANE, L, 1, 0, 0)],  # frame 3 (log B): unchanged
        [(LANE, L, 1, 0, 0)],  # frame 4 (log B): unchanged
    ]
)
PRED = frames(
    [
        [(PED_CROSSING, crossing(5.75), 0.9, 0.8, 0.0), (LANE, L, 0.9, 0.0, 0.0)],  # IoU 0.6 with X
        [(PED_CROSSING, Y, 0.35, 0.0, 0.7)],
        [(LANE, L, 0.9, 0.0, 0.0), (PED_CROSSING, Z, 0.25, 0.9, 0.0)],  # a weak false insertion
        [(LANE, L, 0.9, 0.0, 0.0)],
        [(LANE, L, 0.5, 0.0, 0.6)],  # a false deletion
    ]
)
LOG_OF_FRAME = np.array([0, 0, 0, 1, 1])


@pytest.fixture(scope="module")
def rows() -> list[dict]:
    return all_strategies(TARGET, PRED, LOG_OF_FRAME, EvalConfig())


RATES = ("acc_pos", "acc_neg", "macc", "acc_loca", "acc_loca_c", "ap")


def pick(rows: list[ReportRow], strategy: str, change: str | None, counts: bool = False, **keys: float | str) -> dict:
    """The metrics of one row: its rates (and, with `counts`, the numbers they are taken over)."""
    (row,) = [
        r
        for r in rows
        if r.strategy == strategy and r.change == change and all(getattr(r, k) == v for k, v in keys.items())
    ]
    return {k: v for k, v in row.metrics.items() if counts or k in RATES}


def test_single_frame_type_agnostic(rows: list[ReportRow]) -> None:
    assert pick(rows, "a", "all", epsilon=0.2) == pytest.approx({"acc_pos": 1, "acc_neg": 1 / 3, "macc": 2 / 3})
    assert pick(rows, "a", "all", epsilon=0.3) == pytest.approx({"acc_pos": 1, "acc_neg": 2 / 3, "macc": 5 / 6})
    assert pick(rows, "a", "all", epsilon=0.4) == pytest.approx({"acc_pos": 0.5, "acc_neg": 2 / 3, "macc": 7 / 12})


def test_multi_frame(rows: list[ReportRow]) -> None:
    assert pick(rows, "b", "all", epsilon=0.3) == pytest.approx({"acc_pos": 1, "acc_neg": 0, "macc": 0.5})
    assert pick(rows, "d", "insertion", epsilon=0.3) == pytest.approx({"acc_pos": 1, "acc_neg": 1, "macc": 1})


def test_single_frame_type_aware(rows: list[ReportRow]) -> None:
    assert pick(rows, "c", "insertion", epsilon=0.3) == pytest.approx({"acc_pos": 1, "acc_neg": 1, "macc": 1})
    assert pick(rows, "c", "deletion", epsilon=0.3) == pytest.approx({"acc_pos": 1, "acc_neg": 0.75, "macc": 0.875})
    assert pick(rows, "c", "insertion", epsilon=0.2)["acc_neg"] == pytest.approx(0.75)


def test_localisation(rows: list[ReportRow]) -> None:
    assert pick(rows, "e", "all", theta=0.5) == pytest.approx({"acc_loca": 2 / 3, "acc_loca_c": 1.0})
    assert pick(rows, "e", "all", theta=0.8) == pytest.approx({"acc_loca": 1 / 3, "acc_loca_c": 0.5})
    assert pick(rows, "f", "insertion", theta=0.5) == pytest.approx({"acc_loca": 1.0, "acc_loca_c": 1.0})
    assert pick(rows, "f", "insertion", theta=0.8) == pytest.approx({"acc_loca": 0.0, "acc_loca_c": 0.0})
    assert pick(rows, "f", "deletion", theta=0.5) == pytest.approx({"acc_loca": 0.5, "acc_loca_c": 1.0})


def test_row_layout(rows: list[ReportRow]) -> None:
    assert {r.strategy for r in rows} == set("abcdefghi")
    assert len([r for r in rows if r.strategy in "abcd"]) == 3 * 2 * len(CHANGE_TYPES)  # ε × SF, MF × changes
    ap_rows = [r for r in rows if r.strategy in "ghi"]
    assert {(r.strategy, r.change, r.object) for r in ap_rows} == {
        (s, c, o)
        for s, c in (("g", "all"), ("h", "insertion"), ("h", "deletion"), ("h", "marking"), ("i", None))
        for o in ("lane", "ped_crossing")
    }
    assert all(isinstance(r, ReportRow) for r in rows)
    # (h) insertion on crossings: one inserted gt, found with the 0.75 m offset (Chamfer 0.75): AP over
    # thresholds 0.5 (miss), 1.0 and 1.5 (hits; the weak false insertion Z ranks last).
    assert pick(rows, "h", "insertion", object="ped_crossing")["ap"] == pytest.approx(2 / 3, abs=1e-6)


def test_counts_behind_the_rates_and_vacuous_marks_in_the_report(rows: list[ReportRow]) -> None:
    from exelmap.eval.evaluate import Report, format_report

    a = pick(rows, "a", "all", counts=True, epsilon=0.3)
    assert (a["positives"], a["negatives"]) == (2, 3)  # frames with and without a change
    h = pick(rows, "h", "insertion", counts=True, object="lane")
    assert (h["gt"], h["predictions"], h["ap"]) == (0, 0, 1.0)  # the devkit's "nothing to find, nothing found"
    assert pick(rows, "h", "deletion", counts=True, object="lane") == {"ap": 0.0, "gt": 0, "predictions": 1}
    counts = dict.fromkeys(
        ("frames", "logs", "frames_with_insertion", "frames_with_deletion", "gt_insertions", "gt_deletions"), 0
    )
    md = format_report(Report(rows, {**counts, "frames_without_predictions": 0}, {}))
    assert "| (h) | inserted elements | 100.0⁴ |" in md and "| (h) | deleted elements | 0.0⁵ |" in md
    assert "⁴ no ground truth and no prediction: AP 100 by the OpenLane-V2 devkit's rule, not a result." in md
    only_changed = all_strategies(TARGET.select(np.ones(len(TARGET), bool)), PRED, np.zeros(5, np.int64), EvalConfig())
    b = pick(only_changed, "b", "all", counts=True, epsilon=0.3)
    assert b["negatives"] == 0 and b["acc_neg"] is None
    assert "²" in format_report(Report(only_changed, {**counts, "frames_without_predictions": 0}, {}))


def test_report_lookup_finds_exactly_one_row(rows: list[ReportRow]) -> None:

    assert lookup(rows, "a", "all", 0.3) == pick(rows, "a", "all", counts=True, epsilon=0.3)
    assert lookup(rows, "i", obj="lane")["ap"] == pick(rows, "i", None, object="lane")["ap"]
    with pytest.raises(KeyError, match="0 report rows"):
        lookup(rows, "a", "all", 0.25)


def test_accuracies_undefined_when_a_set_is_empty() -> None:
    assert accuracies(np.array([True]), np.array([True])) == {
        "acc_pos": 1.0,
        "acc_neg": None,
        "macc": None,
        "positives": 1,
        "negatives": 0,
    }


def test_passthrough_and_diff_prior() -> None:
    prior = frames([[(LANE, L, 1, 0, 0), (PED_CROSSING, Y, 1, 0, 0)]])
    assert passthrough(prior).p_change.sum() == 0 and np.all(passthrough(prior).score == 1)
    plain = frames([[(LANE, L + [0, 0.2, 0], 0.9, 0, 0), (PED_CROSSING, X, 0.8, 0, 0), (LANE, lane(8), 0.1, 0, 0)]])
    diffed = diff_against_prior(plain, prior)
    assert diffed.frame_offsets.tolist() == [0, 4]
    assert diffed.flagged(Change.INSERTED).tolist() == [0, 1, 0, 0]  # the new crossing; the weak lane is too weak
    assert diffed.flagged(Change.DELETED).tolist() == [0, 0, 0, 1]  # the prior crossing nobody predicted
    assert not diffed.flagged(Change.MARKING).any()  # the matched lane keeps the prior's boundary types
    assert np.array_equal(diffed.points[3], Y)


def test_predictions_round_trip_and_validation(tmp_path: Path) -> None:
    keys = [("log-a", 1), ("log-a", 2), ("log-b", 3), ("log-b", 4), ("log-b", 5)]
    path = tmp_path / "pred.parquet"
    write_predictions(path, keys, PRED)
    back = read_predictions(path, keys)
    assert back.missing == [] and np.allclose(back.elements.points, PRED.points.astype(np.float32))
    # Frames without rows get no predictions and are reported; rows come back in the frames' order.
    partial = tmp_path / "partial.parquet"
    table = pq.read_table(path)
    pq.write_table(table.take([3, 0]), partial)
    got = read_predictions(partial, keys)
    assert got.missing == [("log-a", 2), ("log-b", 3), ("log-b", 5)]
    assert np.diff(got.elements.frame_offsets).tolist() == [2, 0, 0, 1, 0]

    with pytest.raises(DataError, match="prediction rows for frames not in the pairs"):
        read_predictions(path, keys[:2])

    def broken(mutate) -> Path:
        rows = table.to_pylist()
        mutate(rows)
        out = tmp_path / "broken.parquet"
        pq.write_table(pa.Table.from_pylist(rows), out)
        return out

    def nan(rows):
        rows[1]["elements"][0]["left"][4] = float("nan")

    def short(rows):
        rows[0]["elements"][0]["centerline"] = rows[0]["elements"][0]["centerline"][:27]

    def prob(rows):
        rows[2]["elements"][0]["p_delete"] = 1.5

    def dup(rows):
        rows.append(rows[0])

    for mutate, message in (
        (nan, "non-finite coordinate .log log-a, timestamp 2, element 0"),
        (short, "has 27 values, expected 30"),
        (prob, "not a probability"),
        (dup, "appears more than once"),
    ):
        with pytest.raises(DataError, match=message):
            read_predictions(broken(mutate), keys)


def test_evaluate_command_on_the_demo(tmp_path: Path) -> None:
    from exelmap.world.demo import run_demo

    demo = run_demo(tmp_path / "demo", logs=3, no_train=True, progress=False)
    runner = CliRunner()
    result = runner.invoke(
        app, ["predict", "--baseline", "passthrough", "--data", str(demo.pairs), "--out", str(tmp_path / "p.parquet")]
    )
    assert result.exit_code == 0, result.output
    result = runner.invoke(
        app,
        [
            "evaluate",
            "--pairs",
            str(demo.pairs),
            "--pred",
            str(tmp_path / "p.parquet"),
            "--out",
            str(tmp_path / "report"),
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "(a) | SF | all | 0.0 / 100.0 / **50.0**" in result.output  # the prior flags nothing
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    frames = sum(pq.read_table(f).num_rows for f in (demo.pairs / "frames").iterdir())
    assert report["metric_version"] == "1.1" and report["counts"]["frames"] == frames
    typed = read_report(tmp_path / "report" / "report.json")  # the rows come back typed, and the same
    assert lookup(typed.rows, "a", "all", 0.3)["macc"] == 0.5 and len(typed.rows) == len(report["rows"])
    stale = tmp_path / "stale.json"
    stale.write_text(json.dumps({**report, "metric_version": "0.9"}))
    with pytest.raises(DataError, match=r"metric version '0\.9'"):
        read_report(stale)
    assert (tmp_path / "report" / "report.md").read_text().startswith("# exelmap evaluation")
    # With TbV's frustum test, fewer (or as many) changes count, all of them among the field-of-view ones.
    seen = evaluate(
        demo.pairs, tmp_path / "p.parquet", tmp_path / "seen", EvalConfig(visible_only=True), progress=False
    )
    counts = seen.counts
    assert 0 < counts["visible_insertions"] <= counts["gt_insertions"]
    assert 0 < counts["visible_deletions"] <= counts["gt_deletions"]
    assert "--visible-only" in (tmp_path / "seen" / "report.md").read_text()
    # The post-hoc baseline on the same predictions: the prior matched against itself flags nothing either.
    result = runner.invoke(
        app,
        [
            "evaluate",
            "--pairs",
            str(demo.pairs),
            "--pred",
            str(tmp_path / "p.parquet"),
            "--out",
            str(tmp_path / "r2"),
            "--diff-prior",
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"not parquet")
    result = runner.invoke(
        app, ["evaluate", "--pairs", str(demo.pairs), "--pred", str(bad), "--out", str(tmp_path / "r3"), "--quiet"]
    )
    assert result.exit_code == 1 and result.output.startswith("error: ") and "Traceback" not in result.output


def test_camera_visibility_known_answer() -> None:
    from exelmap.eval.visibility import visible_in_cameras

    # A forward camera at the ego origin (camera z = ego x, camera x = -ego y, camera y = -ego z), 100 x 100 px.
    ego_SE3_cam = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)
    cam = {"K": [50, 0, 50, 0, 50, 50, 0, 0, 1], "ego_SE3_cam": ego_SE3_cam.reshape(-1).tolist(), "width": 100}
    cam["height"] = 100
    ahead = np.array([[[10.0, 0.0, 0.0]]])  # straight ahead: the image centre
    behind = np.array([[[-10.0, 0.0, 0.0]]])
    aside = np.array([[[10.0, 15.0, 0.0]]])  # 56° to the left, outside the 90° field of view
    edge = np.array([[[10.0, 9.9, 0.0], [10.0, 30.0, 0.0]]])  # one point of two inside: seen
    got = visible_in_cameras(np.concatenate([ahead, behind, aside, edge[:, :1]]), [cam])
    assert got.tolist() == [True, False, False, True]
    assert visible_in_cameras(edge, [cam]).tolist() == [True]
    assert visible_in_cameras(ahead, []).tolist() == [False]


def test_visible_only_counts_only_seen_changes() -> None:
    visible = np.ones(len(TARGET), bool)
    everything = all_strategies(TARGET, PRED, LOG_OF_FRAME, EvalConfig(visible_only=True), visible)
    assert everything == rows_default()
    unseen = TARGET.changed
    nothing = all_strategies(TARGET, PRED, LOG_OF_FRAME, EvalConfig(visible_only=True), ~unseen)
    a = pick(nothing, "a", "all", counts=True, epsilon=0.3)
    assert a["positives"] == 0 and a["acc_pos"] is None  # no change seen: no changed frame
    assert pick(nothing, "i", None, object="lane") == pick(rows_default(), "i", None, object="lane")  # AP untouched


def rows_default() -> list[dict]:
    return all_strategies(TARGET, PRED, LOG_OF_FRAME, EvalConfig())
