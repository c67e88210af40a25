"""Benchmark `evaluate`: all nine strategies on 4000 frames x 100 predictions, and the AP part against the devkit.

Frames are synthetic: 30 ground-truth lanes and 4 crossings per frame (some inserted / deleted), 100 predictions
(noisy copies of the ground truth plus random elements, random scores and change probabilities). The devkit is run
on a subset of the frames (it is slow) with identical inputs, and both APs are printed.

    python bench/evaluate_bench.py [--frames 4000] [--devkit-frames 100]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np
from common import cpu_name  # bench/common.py (the script's folder is on sys.path)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from exelmap.data.elements import LANE, PED_CROSSING
from exelmap.data.predictions import FrameElements, one_hot, probabilities, read_predictions, write_predictions
from exelmap.eval.strategies import DetectionAP, EvalConfig, all_strategies


def make_frames(num_frames: int, seed: int = 0) -> tuple[FrameElements, FrameElements]:
    rng = np.random.default_rng(seed)
    n_gt, n_cross, n_pred = 30, 4, 100

    def lanes(n: int) -> np.ndarray:
        start = rng.uniform(-25, 25, (n, 2))
        heading = rng.uniform(0, 2 * np.pi, n)
        length = rng.uniform(5, 30, n)
        s = np.linspace(0, 1, 10)[None, :] * length[:, None]
        d = np.stack([np.cos(heading), np.sin(heading)], axis=1)
        c = np.concatenate([start[:, None] + s[..., None] * d[:, None], np.zeros((n, 10, 1))], axis=2)
        nrm = np.concatenate([np.stack([-d[:, 1], d[:, 0]], axis=1), np.zeros((n, 1))], axis=1)[:, None]
        return np.stack([c, c + 1.75 * nrm, c - 1.75 * nrm], axis=1)

    gt_kind = np.tile(np.r_[np.zeros(n_gt), np.ones(n_cross)].astype(np.int8), num_frames)
    gt_points = lanes((n_gt + n_cross) * num_frames)
    change = np.zeros(len(gt_kind), np.int8)
    crossing_rows = np.nonzero(gt_kind == PED_CROSSING)[0]
    change[crossing_rows[rng.random(len(crossing_rows)) < 0.1]] = 1
    change[crossing_rows[rng.random(len(crossing_rows)) < 0.05]] = 2
    target = FrameElements(
        frame_offsets=np.arange(num_frames + 1, dtype=np.int64) * (n_gt + n_cross),
        kind=gt_kind,
        points=gt_points,
        left_type=np.zeros(len(gt_kind), np.int8),
        right_type=np.zeros(len(gt_kind), np.int8),
        score=np.ones(len(gt_kind), np.float32),
        p_change=one_hot(change),
        changed_sides=np.zeros(len(gt_kind), np.int8),
    )
    # Predictions: a noisy copy of 80 of each frame's 34 gt elements (some twice), plus 20 random lanes.
    copies = rng.integers(0, n_gt + n_cross, (num_frames, 80)) + (np.arange(num_frames) * (n_gt + n_cross))[:, None]
    copies = copies.reshape(-1)
    noisy = gt_points[copies] + rng.normal(
        0, rng.choice([0.1, 0.5, 1.5], len(copies))[:, None, None, None], (len(copies), 3, 10, 3)
    )
    random = lanes(num_frames * 20)
    points = np.concatenate(
        [noisy.reshape(num_frames, 80, 3, 10, 3), random.reshape(num_frames, 20, 3, 10, 3)], axis=1
    ).reshape(-1, 3, 10, 3)
    kind = np.concatenate(
        [gt_kind[copies].reshape(num_frames, 80), np.zeros((num_frames, 20), np.int8)], axis=1
    ).reshape(-1)
    p_ins = np.where(rng.random(len(kind)) < 0.05, 0.9, 0.1).astype(np.float32)
    p_del = np.where(rng.random(len(kind)) < 0.03, 0.9, 0.1).astype(np.float32)
    pred = FrameElements(
        frame_offsets=np.arange(num_frames + 1, dtype=np.int64) * n_pred,
        kind=kind.astype(np.int8),
        points=points,
        left_type=np.zeros(len(kind), np.int8),
        right_type=np.zeros(len(kind), np.int8),
        score=rng.random(len(kind)).astype(np.float32),
        p_change=probabilities(len(kind), p_insert=p_ins, p_delete=p_del),
        changed_sides=np.zeros(len(kind), np.int8),
    )
    return target, pred


def take_frames(e: FrameElements, n: int) -> FrameElements:
    end = e.frame_offsets[n]
    return FrameElements(
        e.frame_offsets[: n + 1],
        e.kind[:end],
        e.points[:end],
        e.left_type[:end],
        e.right_type[:end],
        e.score[:end],
        e.p_change[:end],
        e.changed_sides[:end],
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=4000)
    parser.add_argument("--devkit-frames", type=int, default=100)
    args = parser.parse_args()
    target, pred = make_frames(args.frames)
    logs = np.arange(args.frames) // 40
    print(
        f"# evaluate benchmark, {date.today()}, {cpu_name()}, 1 process, {args.frames} frames, "
        f"30 gt lanes + 4 crossings and 100 predictions per frame"
    )

    with tempfile.TemporaryDirectory() as tmp:
        keys = [("log", i) for i in range(args.frames)]
        path = Path(tmp) / "pred.parquet"
        write_predictions(path, keys, pred)
        start = time.perf_counter()
        read = read_predictions(path, keys).elements
        t_read = time.perf_counter() - start
    start = time.perf_counter()
    rows = all_strategies(target, read, logs, EvalConfig())
    t_all = time.perf_counter() - start
    print(
        f"read + validate predictions: {t_read:.1f} s; all strategies (a)-(i), {len(rows)} rows: {t_all:.1f} s "
        f"(target < 60 s)"
    )

    n = args.devkit_frames
    sub_t, sub_p = take_frames(target, n), take_frames(pred, n)
    start = time.perf_counter()
    ours = {
        name: m["ap"]
        for name, m in DetectionAP(sub_t, sub_p)(np.ones(len(sub_t), bool), np.ones(len(sub_p), bool)).items()
    }
    t_ours = time.perf_counter() - start
    try:
        from tests.devkit import load_devkit
        from tests.test_devkit_equality import theirs

        devkit = load_devkit()
    except Exception as e:  # the devkit is optional for the benchmark
        print(f"devkit not available ({e}); our AP part: {n / t_ours:.0f} frames/s")
        return
    start = time.perf_counter()
    reference = theirs(devkit, sub_t, sub_p)
    t_devkit = time.perf_counter() - start
    same = all(
        np.isclose(ours[name], float(reference[kind].mean()), atol=1e-6)
        for kind, name in ((LANE, "lane"), (PED_CROSSING, "ped_crossing"))
    )
    print(
        f"AP part on {n} frames: exelmap {n / t_ours:.0f} frames/s, devkit {n / t_devkit:.1f} frames/s, "
        f"speed-up {t_devkit / t_ours:.0f}x; identical APs: {same} "
        f"(lane {ours['lane']:.6f} vs {float(reference[LANE].mean()):.6f}, "
        f"crossing {ours['ped_crossing']:.6f} vs {float(reference[PED_CROSSING].mean()):.6f})"
    )


if __name__ == "__main__":
    main()
