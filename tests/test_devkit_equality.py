"""AP identical to the official OpenLane-V2 devkit 2.1.0, on randomised cases and on each of its quirks."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from exelmap.data.elements import LANE, PED_CROSSING
from exelmap.data.predictions import FrameElements, probabilities
from exelmap.eval.ap import THRESHOLDS, average_precision, recall_reached
from exelmap.eval.distance import chamfer, frechet, lane_distance, pair_distances
from exelmap.eval.export import devkit_dicts
from tests.devkit import load_devkit


@pytest.fixture(scope="module")
def devkit():
    return load_devkit()


def elements(frames: list[list[tuple[int, np.ndarray, float]]]) -> FrameElements:
    """FrameElements from per-frame lists of (kind, (3, 10, 3) polylines, confidence)."""
    flat = [e for frame in frames for e in frame]
    n = len(flat)
    return FrameElements(
        frame_offsets=np.concatenate([[0], np.cumsum([len(f) for f in frames])]).astype(np.int64),
        kind=np.asarray([e[0] for e in flat], np.int8),
        points=np.asarray([e[1] for e in flat], np.float64).reshape(n, 3, 10, 3),
        left_type=np.zeros(n, np.int8),
        right_type=np.zeros(n, np.int8),
        score=np.asarray([e[2] for e in flat], np.float32),
        p_change=probabilities(n),
        changed_sides=np.zeros(n, np.int8),
    )


def ours(gt: FrameElements, pred: FrameElements, recall: bool = False) -> dict[int, np.ndarray]:
    """Per class, our AP per threshold (or, with `recall`, the recall each threshold's curve reaches)."""
    out = {}
    for kind in (LANE, PED_CROSSING):
        gi, pi = np.nonzero(gt.kind == kind)[0], np.nonzero(pred.kind == kind)[0]
        gf, pf = gt.frame_index()[gi], pred.frame_index()[pi]
        pairs = pair_distances(gt.points[gi], gf, pred.points[pi], pf, kind == LANE, max(THRESHOLDS[kind]), chunk=50)
        select_gt, select_pred = np.ones(len(gi), bool), np.ones(len(pi), bool)
        if recall:
            out[kind] = recall_reached(
                pairs, select_gt, pf, select_pred, pred.score[pi], THRESHOLDS[kind], gt.num_frames
            )
        else:
            out[kind] = average_precision(
                pairs, select_gt, pf, select_pred, pred.score[pi], THRESHOLDS[kind], gt.num_frames
            )
    return out


def theirs(devkit, gt: FrameElements, pred: FrameElements) -> dict[int, np.ndarray]:
    evaluate, distance = devkit
    tokens = [("val", "log", str(i)) for i in range(gt.num_frames)]
    gts, preds = devkit_dicts(tokens, gt, np.ones(len(gt), bool), pred, np.ones(len(pred), bool))
    gts = {t: v["annotation"] for t, v in gts.items()}
    preds = {t: v["predictions"] for t, v in preds["results"].items()}
    lane_dm, area_dm = {}, {}
    for t in tokens:
        mask = (
            distance.pairwise(
                gts[t]["lane_segment"], preds[t]["lane_segment"], distance.lane_segment_distance_c, relax=True
            )
            < evaluate.THRESHOLDS_LANESEG[-1]
        )
        lane_dm[t] = distance.pairwise(
            gts[t]["lane_segment"], preds[t]["lane_segment"], distance.lane_segment_distance, mask=mask, relax=True
        )
        area_dm[t] = distance.pairwise(gts[t]["area"], preds[t]["area"], distance.area_distance)
    lane = evaluate._mAP_over_threshold(
        gts, preds, lane_dm, evaluate.THRESHOLDS_LANESEG, "lane_segment", lambda _: True, False
    )
    area = evaluate._mAP_over_threshold(
        gts, preds, area_dm, evaluate.THRESHOLDS_AREA, "area", lambda x: x["category"] == 1, False
    )
    return {LANE: lane, PED_CROSSING: area}


def lane(rng: np.random.Generator, far: float = 40.0) -> np.ndarray:
    start = rng.uniform(-far, far, 2)
    heading = rng.uniform(0, 2 * np.pi)
    length = rng.uniform(4, 30)
    s = np.linspace(0, length, 10)
    curve = rng.normal(0, 0.01)
    ang = heading + curve * s
    center = np.stack(
        [
            start[0] + np.cumsum(np.cos(ang)) * length / 10,
            start[1] + np.cumsum(np.sin(ang)) * length / 10,
            rng.normal(0, 0.1, 10),
        ],
        axis=1,
    )
    normal = np.stack([-np.sin(ang), np.cos(ang), np.zeros(10)], axis=1)
    return np.stack([center, center + 1.75 * normal, center - 1.75 * normal])


def crossing(rng: np.random.Generator) -> np.ndarray:
    c = rng.uniform(-25, 25, 2)
    heading = rng.uniform(0, 2 * np.pi)
    d = np.array([np.cos(heading), np.sin(heading), 0.0])
    n = np.array([-d[1], d[0], 0.0])
    t = np.linspace(-5, 5, 10)[:, None]
    left = np.append(c, 0.0) + t * d + 1.5 * n
    right = np.append(c, 0.0) + t * d - 1.5 * n
    return np.stack([(left + right) / 2, left, right])


def perturb(rng: np.random.Generator, points: np.ndarray) -> np.ndarray:
    sigma = rng.choice([0.05, 0.3, 0.8, 1.5])
    out = points + rng.normal(0, sigma, points.shape) + rng.normal(0, sigma, 3)
    return out[:, ::-1] if rng.random() < 0.1 else out  # sometimes reversed: Fréchet is direction-sensitive


def random_case(seed: int) -> tuple[FrameElements, FrameElements]:
    rng = np.random.default_rng(seed)
    gt_frames, pred_frames = [], []
    for _ in range(rng.integers(1, 10)):
        gts = [(LANE, lane(rng), 1.0) for _ in range(rng.integers(0, 9))]
        gts += [(PED_CROSSING, crossing(rng), 1.0) for _ in range(rng.integers(0, 4))]
        preds = []
        for kind, pts, _ in gts:
            for _ in range(rng.integers(0, 3)):
                preds.append((kind, perturb(rng, pts), 0.0))
        preds += [(LANE, lane(rng), 0.0) for _ in range(rng.integers(0, 5))]
        preds += [(PED_CROSSING, crossing(rng), 0.0) for _ in range(rng.integers(0, 2))]
        # Confidences on a coarse grid: plenty of ties.
        preds = [(k, p, float(np.round(rng.uniform(0, 1), 1))) for k, p, _ in preds]
        gt_frames.append(gts)
        pred_frames.append(preds)
    return elements(gt_frames), elements(pred_frames)


@pytest.mark.parametrize("seed", range(40))
def test_randomised_cases_match_the_devkit(devkit, seed: int) -> None:
    gt, pred = random_case(seed)
    a, b = ours(gt, pred), theirs(devkit, gt, pred)
    for kind in (LANE, PED_CROSSING):
        np.testing.assert_allclose(a[kind], b[kind], atol=1e-6, err_msg=f"kind {kind}")


@pytest.mark.parametrize("seed", range(40))
def test_recall_reached_bounds_the_eleven_point_ap(seed: int) -> None:
    """No grid point above the recall reached is credited, and each one up to it is, at no less than the curve's
    final precision."""
    gt, pred = random_case(seed)
    ap, reached = ours(gt, pred), ours(gt, pred, recall=True)
    grid = np.arange(0, 1 + 1e-3, 0.1)
    for kind in (LANE, PED_CROSSING):
        num_gts, num_preds = np.sum(gt.kind == kind), np.sum(pred.kind == kind)
        if not num_gts:
            assert np.isnan(reached[kind]).all()
            continue
        points = (grid[None] <= reached[kind][:, None]).sum(1)
        final_precision = reached[kind] * num_gts / max(num_preds, 1)
        assert np.all(ap[kind] <= points / 11 + 1e-6), (kind, ap[kind], reached[kind])
        assert np.all(ap[kind] >= points / 11 * final_precision - 1e-6), (kind, ap[kind], reached[kind])


def test_recall_reached_counts_the_devkit_matches() -> None:
    """Seven of ten lanes found, one prediction twice: recall 0.7 (float32, just under the grid's 0.7), AP 7/11."""
    rng = np.random.default_rng(5)
    lanes = [lane(rng, far=20) for _ in range(10)]
    preds = [(LANE, g, 0.9) for g in lanes[:7]] + [(LANE, lanes[0] + [0.0, 0.0, 0.05], 0.5)]
    gt, pred = single([(LANE, g, 1) for g in lanes], preds)
    reached = ours(gt, pred, recall=True)[LANE]
    assert reached.dtype == np.float32 and np.all(reached == np.float32(0.7))
    assert np.allclose(ours(gt, pred)[LANE], 7 / 11)
    assert np.isnan(ours(*single([], [(LANE, lanes[0], 0.5)]), recall=True)[LANE]).all()


def test_distances_match_the_devkit(devkit) -> None:
    _, distance = devkit
    rng = np.random.default_rng(0)
    for _ in range(50):
        g, p = lane(rng), perturb(rng, lane(rng, far=5))
        gd = {"centerline": g[0], "left_laneline": g[1], "right_laneline": g[2]}
        pd_ = {"centerline": p[0], "left_laneline": p[1], "right_laneline": p[2]}
        assert np.isclose(frechet(g[None, 0], p[None, 0])[0], distance.frechet_distance(g[0], p[0]), atol=1e-9)
        assert np.isclose(chamfer(g[None, 1], p[None, 1])[0], distance.chamfer_distance(g[1], p[1]), atol=1e-9)
        relaxed = distance.pairwise([gd], [pd_], distance.lane_segment_distance, relax=True)[0, 0]
        masked = distance.pairwise([gd], [pd_], distance.lane_segment_distance_c, relax=True)[0, 0] >= 3.0
        assert np.isclose(lane_distance(g[None], p[None])[0], 1024.0 if masked else relaxed, atol=1e-9)


def single(gts: list, preds: list) -> tuple[FrameElements, FrameElements]:
    return elements([gts]), elements([preds])


def test_quirk_strict_threshold_and_area_chamfer(devkit) -> None:
    rng = np.random.default_rng(1)
    c = crossing(rng)
    shifted = c + np.array([0.0, 0.0, 0.5])  # every point exactly 0.5 m away: Chamfer 0.5
    gt, pred = single([(PED_CROSSING, c, 1.0)], [(PED_CROSSING, shifted, 0.9)])
    a, b = ours(gt, pred)[PED_CROSSING], theirs(devkit, gt, pred)[PED_CROSSING]
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert a[0] == 0 and a[1] == 1  # 0.5 is not < 0.5: a false positive at the 0.5 m threshold


def test_quirk_closed_gt_ring_drops_its_last_point(devkit) -> None:
    c = crossing(np.random.default_rng(2))
    c[2, -1] = c[1, 0]  # last point of the area's points equals its first
    pred = c + np.array([0.3, 0.0, 0.0])
    gt, pr = single([(PED_CROSSING, c, 1.0)], [(PED_CROSSING, pred, 0.8)])
    np.testing.assert_allclose(ours(gt, pr)[PED_CROSSING], theirs(devkit, gt, pr)[PED_CROSSING], atol=1e-6)


def test_quirk_relaxation_with_distance_to_ego(devkit) -> None:
    near, far = lane(np.random.default_rng(3), far=2), lane(np.random.default_rng(3), far=2) + [80.0, 0.0, 0.0]
    offset = np.array([0.0, 1.2, 0.0])  # 1.2 m: a miss at 1 m near the ego, a hit far away (r ≈ 0.6)
    gt, pred = single([(LANE, near, 1), (LANE, far, 1)], [(LANE, near + offset, 0.9), (LANE, far + offset, 0.8)])
    a, b = ours(gt, pred)[LANE], theirs(devkit, gt, pred)[LANE]
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert 0 < a[0] < 1


def test_quirk_masked_by_relaxed_centerline_chamfer(devkit) -> None:
    g = lane(np.random.default_rng(4), far=3)
    p = g.copy()
    p[0] = p[0] + np.array([0.0, 3.5, 0.0])  # boundaries exact, centerline 3.5 m off: full distance < 3, masked
    gt, pred = single([(LANE, g, 1)], [(LANE, p, 0.9)])
    assert 0.5 * (frechet(g[None, 0], p[None, 0])[0]) < 3.0
    a, b = ours(gt, pred)[LANE], theirs(devkit, gt, pred)[LANE]
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert np.all(a == 0)


def test_quirk_float32_recall_at_seven_tenths(devkit) -> None:
    rng = np.random.default_rng(5)
    lanes = [lane(rng, far=20) for _ in range(10)]
    gt, pred = single([(LANE, g, 1) for g in lanes], [(LANE, g, 0.9) for g in lanes[:7]])
    a, b = ours(gt, pred)[LANE], theirs(devkit, gt, pred)[LANE]
    np.testing.assert_allclose(a, b, atol=1e-6)
    # Recall 0.7 in float32 is just below the grid's 0.7000000000000001: 7 of 11 points, not 8.
    assert np.allclose(a, 7 / 11)


def test_quirk_empty_cases(devkit) -> None:
    g = lane(np.random.default_rng(6), far=5)
    for gts, preds, expected in (([], [], 1.0), ([(LANE, g, 1)], [], 0.0), ([], [(LANE, g, 0.5)], 0.0)):
        gt, pred = single(gts, preds)
        a, b = ours(gt, pred)[LANE], theirs(devkit, gt, pred)[LANE]
        np.testing.assert_allclose(a, b, atol=1e-6)
        assert np.allclose(a, expected)


def test_quirk_each_prediction_looks_only_at_its_nearest_gt(devkit) -> None:
    rng = np.random.default_rng(7)
    g1 = lane(rng, far=5)
    g2 = g1 + np.array([0.0, 0.0, 1.2])  # a second gt 1.2 m above the first
    p_hi, p_lo = g1 + [0.0, 0.0, 0.1], g1 + [0.0, 0.0, 0.2]  # both nearest to g1
    gt, pred = single([(LANE, g1, 1), (LANE, g2, 1)], [(LANE, p_hi, 0.9), (LANE, p_lo, 0.8)])
    a, b = ours(gt, pred)[LANE], theirs(devkit, gt, pred)[LANE]
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert a[2] < 1  # the second prediction is a false positive although g2 is free and within 3 m


@pytest.mark.slow
def test_export_runs_in_the_devkit_evaluate(devkit, tmp_path: Path) -> None:
    """The exported pickle goes through the devkit's own `evaluate` and gives our strategy (i) APs."""
    from typer.testing import CliRunner

    from exelmap.cli import app
    from exelmap.eval.baselines import write_passthrough
    from exelmap.eval.evaluate import evaluate
    from exelmap.world.demo import run_demo

    demo = run_demo(tmp_path / "demo", logs=3, no_train=True, progress=False)
    preds = tmp_path / "pred.parquet"
    write_passthrough(demo.pairs, preds)
    result = CliRunner().invoke(
        app,
        [
            "export",
            "openlanev2",
            "--pairs",
            str(demo.pairs),
            "--pred",
            str(preds),
            "--out",
            str(tmp_path / "devkit.pkl"),
        ],
    )
    assert result.exit_code == 0, result.output
    exported = pickle.loads((tmp_path / "devkit.pkl").read_bytes())
    evaluate_module, _ = devkit
    metrics = evaluate_module.evaluate(exported["ground_truth"], exported["predictions"], verbose=False)
    report = evaluate(demo.pairs, preds, progress=False)
    ap = {r.object: r.metrics["ap"] for r in report.rows if r.strategy == "i"}
    uni = metrics["OpenLane-V2 UniScore"]
    assert np.isclose(uni["DET_l"], ap["lane"], atol=1e-6)
    # DET_a averages crossings with road boundaries, which have no gt and no prediction here (AP 1).
    assert np.isclose(uni["DET_a"], (ap["ped_crossing"] + 1) / 2, atol=1e-6)
