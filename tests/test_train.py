"""Training and prediction: data loading, overfitting, exact resume after SIGKILL, DDP, predict, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import shapely
import torch
from torch.utils.data import DataLoader
from typer.testing import CliRunner

from exelmap.cli import app
from exelmap.data.change import DETECTED, Change
from exelmap.data.dataset import PreparedDataset, load_pairs
from exelmap.data.predictions import read_predictions
from exelmap.data.prepare import format_summary, prepare
from exelmap.errors import DataError, UsageError
from exelmap.model.config import PRESETS
from exelmap.model.data import FrameDataset, collate
from exelmap.model.losses import match, total_loss
from exelmap.model.network import build_model, save_model
from exelmap.model.train import predict_elements
from exelmap.synth.pairs import SynthConfig, synthesize
from exelmap.synth.propose import propose
from exelmap.world.town import WorldConfig, generate_log
from tests.helpers import REPO

TINY = PRESETS["tiny"]


@pytest.fixture(scope="module")
def pairs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("train")
    for seed in range(2):
        generate_log(root / "logs" / "train", seed)  # with rendered camera images
    prepare(root / "logs", root / "ds", progress=False)
    propose(root / "ds", root / "edits.geojson", per_log=1, progress=False)
    synthesize(
        root / "ds",
        root / "pairs",
        SynthConfig(deletions_per_log=1, flips_per_log=1),
        edits=[root / "edits.geojson"],
        progress=False,
    )
    return root / "pairs"


def run_cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "exelmap", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        env={**os.environ, **(env or {})},
        timeout=600,
    )


def test_dataset_samples_and_loader(pairs: Path) -> None:
    ds = FrameDataset(pairs, TINY)
    assert len(ds) == 64
    s = ds[3]
    assert s.images.shape == (7, 3, *TINY.image_size) and abs(float(s.images.mean())) < 1.0
    cams = ds.cameras[ds.frame(3)]
    k0 = np.asarray(cams[0]["K"]).reshape(3, 3)
    h, w = TINY.image_size
    assert np.allclose(s.K[0].numpy(), np.diag([w / cams[0]["width"], h / cams[0]["height"], 1]) @ k0, rtol=1e-5)
    assert s.prior_points.shape[1:] == (3, 10, 3) and s.target.points.shape[1:] == (3, 10, 3)
    assert s.target.topology.shape == (len(s.target.kind),) * 2 and s.target.topology.sum() > 0
    # Prior and target agree where nothing changed.
    assert len(s.prior_points) == int((s.target.change != 1).sum())
    loader = DataLoader(ds, batch_size=3, collate_fn=collate, num_workers=2)
    inputs, targets, keys = next(iter(loader))
    assert inputs.images.shape[:2] == (3, 7) and len(targets) == 3 and len(keys) == 3
    assert inputs.prior_mask.sum(1).tolist() == [len(ds[i].prior_points) for i in range(3)]
    maps_only = FrameDataset(pairs, TINY, load_images=False)
    assert maps_only[0].images is None and len(maps_only) == 64
    # With selected queries: the cells the current map covers, and which of its elements covers each.
    selecting = replace(TINY, prior_mode="queries", num_queries=40, selected_queries=10, cell_geometry=True)
    for sample in FrameDataset(pairs, selecting, load_images=False):
        t = sample.target
        covered = t.cell_elements >= 0
        assert torch.equal(covered, t.cells > 0) and covered.any()
        k, cell = torch.nonzero(covered, as_tuple=True)
        element = t.cell_elements[k, cell]
        assert torch.equal(t.kind[element], k) and not (t.change[element] == Change.DELETED).any()


def test_online_prior_changes_keep_prior_and_target_consistent(pairs: Path) -> None:
    base = FrameDataset(pairs, TINY, load_images=False)
    aug = FrameDataset(pairs, TINY, load_images=False, augment=(0.4, 0.4, 0.0, 0.0), seed=3)
    dropped = fakes = 0
    for f in range(len(base)):
        b, a = base.maps(f), aug.maps(f)
        t0 = len(b.target_ids)
        # Elements of the pairs keep their place; lanes and changed elements keep their labels.
        assert np.array_equal(a.target_ids[:t0], b.target_ids) and np.array_equal(a.target_points[:t0], b.target_points)
        touched = a.target_change[:t0] != b.target_change
        assert np.all(b.target_change[touched] == 0) and np.all(b.target_kind[touched] == 1)
        assert np.all(a.target_change[:t0][touched] == 1)
        # Made elements are fake crossings (id -1, deleted) inside the field of view, clear of every other crossing.
        made = a.target_points[t0:]
        assert np.all(a.target_ids[t0:] == -1) and np.all(a.target_change[t0:] == 2) and np.all(a.target_kind[t0:] == 1)
        assert np.all(np.abs(made[..., :2]) <= 25.0)
        polys = shapely.polygons(np.concatenate([a.target_points[:, 1, :, :2], a.target_points[:, 2, ::-1, :2]], 1))
        crossing = np.nonzero(a.target_kind == 1)[0]
        for k in range(t0, len(a.target_ids)):
            others = crossing[crossing != k]
            assert shapely.distance(polys[k], polys[others]).min() >= 1.0 - 1e-9
        # The prior is the target without its insertions: fake crossings sit where the target has them.
        assert len(a.prior_ids) == int(np.sum(a.target_change != 1))
        prior_xy = {tuple(np.round(p[0, 0, :2], 6)) for p in a.prior_points}
        assert all(tuple(np.round(p[0, 0, :2], 6)) in prior_xy for p in made)
        dropped += int(touched.sum())
        fakes += len(made)
    assert dropped > 10 and fakes > 5
    # The draws come from (seed, epoch, frame).
    again = FrameDataset(pairs, TINY, load_images=False, augment=(0.4, 0.4, 0.0, 0.0), seed=3)
    assert all(np.array_equal(again.maps(f).target_change, aug.maps(f).target_change) for f in range(len(base)))
    again.epoch = 1
    assert any(len(again.maps(f).target_ids) != len(aug.maps(f).target_ids) for f in range(len(base)))
    # With drop = 1 no unchanged crossing is left in any prior.
    all_dropped = FrameDataset(pairs, TINY, load_images=False, augment=(1.0, 0.0, 0.0, 0.0))
    for f in range(len(base)):
        m = all_dropped.maps(f)
        assert not np.any((m.target_kind == 1) & (m.target_change == 0))


def test_undoing_every_change_gives_prior_equal_to_target(pairs: Path) -> None:
    base = FrameDataset(pairs, TINY, load_images=False)
    undone = FrameDataset(pairs, TINY, load_images=False, augment=(0.0, 0.0, 1.0, 0.0))
    changed = 0
    for f in range(len(base)):
        b, u = base.maps(f), undone.maps(f)
        changed += int(np.count_nonzero(b.target_change))
        assert not np.any(u.target_change)
        assert u.target_ids.tolist() == b.target_ids[b.target_change != 2].tolist()  # deleted ones are gone
        order_p, order_t = np.argsort(u.prior_ids), np.argsort(u.target_ids)
        assert np.array_equal(u.prior_ids[order_p], u.target_ids[order_t])
        assert np.allclose(u.prior_points[order_p], u.target_points[order_t])
        assert np.array_equal(u.prior_kind[order_p], u.target_kind[order_t])
        assert np.array_equal(u.prior_types[order_p], u.target_types[order_t])  # retyped boundaries restored
    assert changed > 20


def test_online_flips_retype_every_copy_and_label_it(pairs: Path) -> None:
    base = FrameDataset(pairs, TINY, load_images=False)
    flipped = FrameDataset(pairs, TINY, load_images=False, augment=(0.0, 0.0, 0.0, 0.5), seed=1)
    total = 0
    for f in range(len(base)):
        b, a = base.maps(f), flipped.maps(f)
        assert np.array_equal(a.target_ids, b.target_ids) and np.array_equal(a.target_types, b.target_types)
        new = (a.target_change == Change.MARKING) & (b.target_change != Change.MARKING)
        assert np.all(b.target_change[new] == Change.UNCHANGED) and np.all(a.target_kind[new] == 0)
        # The prior's types differ from the target's exactly on the marking elements, solid <-> dashed.
        target_types = dict(zip(a.target_ids.tolist(), map(tuple, a.target_types.tolist()), strict=True))
        label = dict(zip(a.target_ids.tolist(), a.target_change.tolist(), strict=True))
        for e, types in zip(a.prior_ids.tolist(), a.prior_types.tolist(), strict=True):
            differs = tuple(types) != target_types[e]
            assert differs == (label[e] == Change.MARKING), (f, e)
            for t, current in zip(types, target_types[e], strict=True):
                assert t == current or {t, current} == {1, 2}
        total += int(new.sum())
    assert total > 20
    # A copy of a flipped line is flipped with it: boundaries of two prior lanes that coincide point for point
    # (either direction) agree on their type after flipping exactly when they agreed before.
    pairs_checked = 0
    for f in range(len(base)):
        m, b = flipped.maps(f), base.maps(f)
        lanes = np.nonzero(m.prior_kind == 0)[0]
        for i, j in ((i, j) for i in lanes for j in lanes if i < j):
            for si, sj in ((0, 1), (1, 0), (0, 0), (1, 1)):
                p, q = m.prior_points[i, si + 1, :, :2], m.prior_points[j, sj + 1, :, :2]
                if min(np.abs(p - q).max(), np.abs(p - q[::-1]).max()) < 0.01:
                    pairs_checked += 1
                    same_now = m.prior_types[i, si] == m.prior_types[j, sj]
                    assert same_now == (b.prior_types[i, si] == b.prior_types[j, sj]), (f, i, j)
    assert pairs_checked > 0


def test_missing_images_are_named_or_skipped(pairs: Path, tmp_path: Path) -> None:
    ds = FrameDataset(pairs, TINY)
    victim = ds.image_roots[5] / ds.cameras[5][2]["image_path"]
    backup = victim.read_bytes()
    victim.unlink()
    try:
        with pytest.raises(DataError, match="missing camera image") as info:
            FrameDataset(pairs, TINY)
        assert str(victim) in str(info.value)
        skipped = FrameDataset(pairs, TINY, skip_missing=True)
        assert skipped.skipped >= 1 and len(skipped) == 64 - skipped.skipped
    finally:
        victim.write_bytes(backup)


@pytest.mark.slow
def test_tiny_model_overfits_and_change_heads_reach_the_labels(pairs: Path) -> None:
    ds = FrameDataset(pairs, TINY)
    # Two small frames (few elements), one with an insertion and one with a deletion.
    changed = sorted((i for i in range(len(ds)) if ds[i].target.change.max() > 0), key=lambda i: len(ds[i].target.kind))
    with_insertion = next(i for i in changed if (ds[i].target.change == 1).any())
    with_deletion = next(i for i in changed if (ds[i].target.change == 2).any() and i != with_insertion)
    inputs, targets, _ = collate([ds[with_insertion], ds[with_deletion]])
    torch.manual_seed(0)
    model = build_model(TINY)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3, weight_decay=0.0)
    losses = []
    for _ in range(250):
        loss, _ = total_loss(model(inputs), targets, TINY)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 35)
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0] / 8
    model.eval()
    with torch.no_grad():
        out = model(inputs)[-1]
    for b, t in enumerate(targets):
        rows, cols = match(out["logits"][b], out["points"][b], t, TINY)
        p = out["change"][b][rows].sigmoid()
        change = t.change[cols]
        for c in DETECTED:
            assert torch.all((p[:, c.column] >= 0.5) == (change == c)), (c, p, change)


@pytest.mark.slow
def test_resume_after_sigkill_matches_an_uninterrupted_run(pairs: Path, tmp_path: Path) -> None:
    args = [
        "train",
        "--data",
        str(pairs),
        "--preset",
        "tiny",
        "--steps",
        "16",
        "--checkpoint-every",
        "4",
        "--warmup-steps",
        "2",
        "--lr",
        "1e-3",
        "--ema-decay",
        "0.9",  # the weights' average is part of what a resume must restore
        "--quiet",
    ]
    full = run_cli(*args, "--out", str(tmp_path / "full"))
    assert full.returncode == 0, full.stderr
    run = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "exelmap", *args, "--out", str(run)],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    metrics = run / "metrics.jsonl"
    deadline = time.time() + 300
    while time.time() < deadline:
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 10:
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    lines = metrics.read_text().splitlines()
    assert 10 <= len(lines) < 16 and not (run / "model.pt").exists()
    resumed = run_cli(*args, "--out", str(run), "--resume")
    assert resumed.returncode == 0, resumed.stderr
    a = torch.load(tmp_path / "full" / "model.pt", weights_only=True)["model"]
    b = torch.load(run / "model.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "full" / "metrics.jsonl").read_text() == metrics.read_text()
    checkpoint = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert checkpoint["step"] == 16
    assert set(checkpoint) >= {"optimizer", "scheduler", "rng", "config", "train_config", "ema"}
    full_raw = torch.load(tmp_path / "full" / "checkpoints" / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(full_raw[k], checkpoint["model"][k]) for k in full_raw)
    # A finished run resumed trains nothing more and keeps its metrics and weights.
    again = run_cli(*args, "--out", str(run), "--resume")
    assert again.returncode == 0, again.stderr
    assert (tmp_path / "full" / "metrics.jsonl").read_text() == metrics.read_text()
    kept = torch.load(run / "model.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], kept[k]) for k in a)


def test_the_weights_average_is_validated_and_written_and_trains_nothing_else(pairs: Path, tmp_path: Path) -> None:
    from exelmap.model.train import TrainConfig, _averaged, train

    linear = torch.nn.Linear(2, 1)
    average = _averaged(linear, 0.5)  # type: ignore[arg-type]
    values = []
    for value in (1.0, 3.0, 7.0):
        with torch.no_grad():
            linear.weight.fill_(value)
        average.update_parameters(linear)
        values.append(float(average.module.weight[0, 0].detach()))
    # The first update copies; then decay min(0.5, (1 + n) / (10 + n)) after n updates.
    d1, d2 = 2 / 11, 3 / 12
    assert values == pytest.approx([1.0, 1 * d1 + 3 * (1 - d1), (1 * d1 + 3 * (1 - d1)) * d2 + 7 * (1 - d2)])
    config = TrainConfig(steps=4, warmup_steps=1, lr=1e-3, checkpoint_every=4)
    train(pairs, tmp_path / "plain", TINY, config, progress=False)
    train(pairs, tmp_path / "ema", TINY, replace(config, ema_decay=0.9), progress=False)
    plain = torch.load(tmp_path / "plain" / "checkpoints" / "last.pt", weights_only=True)["model"]
    raw = torch.load(tmp_path / "ema" / "checkpoints" / "last.pt", weights_only=True)["model"]
    written = torch.load(tmp_path / "ema" / "model.pt", weights_only=True)
    assert all(torch.equal(plain[k], raw[k]) for k in plain)  # averaging changes no training step
    assert written["ema_decay"] == 0.9
    assert any(not torch.equal(written["model"][k], raw[k]) for k in raw if raw[k].is_floating_point())
    with pytest.raises(UsageError, match="ema_decay"):
        TrainConfig(steps=1, ema_decay=1.0).validate()


def test_a_batch_larger_than_the_training_set_is_refused_not_looped_on(pairs: Path, tmp_path: Path) -> None:
    """No full batch in an epoch would give a loader that never yields a step: refused up front, nothing trained."""
    from exelmap.model.train import TrainConfig, train

    frames = len(FrameDataset(pairs, TINY, load_images=False))
    with pytest.raises(UsageError, match=f"{frames} training samples .* fewer than batch_size {frames + 1}"):
        train(pairs, tmp_path / "run", TINY, TrainConfig(steps=2, batch_size=frames + 1), progress=False)
    assert not (tmp_path / "run" / "model.pt").exists()


@pytest.mark.slow
def test_distributed_training_with_gloo(pairs: Path, tmp_path: Path) -> None:
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        "29517",
        "-m",
        "exelmap",
        "train",
        "--data",
        str(pairs),
        "--out",
        str(tmp_path / "ddp"),
        "--preset",
        "tiny",
        "--steps",
        "3",
        "--checkpoint-every",
        "2",
        "--quiet",
    ]
    done = subprocess.run(
        cmd, capture_output=True, text=True, cwd=REPO, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"}
    )
    assert done.returncode == 0, done.stderr[-3000:]
    lines = [json.loads(x) for x in (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2, 3]  # rank 0 logs alone
    assert all(np.isfinite(x["loss"]) for x in lines)
    assert torch.load(tmp_path / "ddp" / "model.pt", weights_only=True)["step"] == 3


def test_predict_and_evaluate_a_trained_model(pairs: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(
        app,
        ["train", "--data", str(pairs), "--out", str(tmp_path / "run"), "--steps", "2", "--val", str(pairs), "--quiet"],
    )
    assert result.exit_code == 0, result.output
    assert "val a_all_macc" in result.output
    result = runner.invoke(
        app,
        [
            "predict",
            "--checkpoint",
            str(tmp_path / "run" / "model.pt"),
            "--data",
            str(pairs),
            "--out",
            str(tmp_path / "pred.parquet"),
            "--batch-size",
            "4",
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    result = runner.invoke(
        app,
        [
            "evaluate",
            "--pairs",
            str(pairs),
            "--pred",
            str(tmp_path / "pred.parquet"),
            "--out",
            str(tmp_path / "report"),
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    assert report["counts"]["frames_without_predictions"] == 0 and report["counts"]["predicted_elements"] == 64 * 30
    # The same checkpoint flagging insertions from another head probability: only that column moves, by the odds.
    moved = tmp_path / "moved.parquet"
    args = ["predict", "--checkpoint", str(tmp_path / "run" / "model.pt"), "--data", str(pairs), "--quiet"]
    result = runner.invoke(app, [*args, "--out", str(moved), "--flag-threshold", "insertion=0.3"])
    assert result.exit_code == 0, result.output
    frames = load_pairs(pairs).frames
    a = read_predictions(tmp_path / "pred.parquet", frames).elements.p_change.astype(np.float64)
    b = read_predictions(moved, frames).elements.p_change.astype(np.float64)
    k = Change.INSERTED.column
    logit = lambda p: np.log(p / (1 - p))  # noqa: E731
    assert np.allclose(logit(b[:, k]), logit(a[:, k]) - logit(0.3), atol=1e-3)
    assert np.allclose(np.delete(a, k, 1), np.delete(b, k, 1), atol=1e-6)  # batch 1 against 4: float order
    recorded = json.loads(pq.read_schema(moved).metadata[b"exelmap.flag_thresholds"])
    assert recorded == {"insertion": pytest.approx(0.3), "deletion": 0.5, "marking": 0.5}
    for bad, problem in (
        (["--flag-threshold", "insertion=1.5"], "the flag threshold must be in (0, 1)"),
        (["--flag-threshold", "insertion=nan"], "the flag threshold must be in (0, 1)"),
        (["--flag-threshold", "unchanged=0.4"], "not a detected change"),
        (["--flag-threshold", "insert=0.4"], "unknown change"),
        (["--flag-threshold", "insertion"], "give CHANGE=T"),
        (["--flag-threshold", "insertion=0.3", "--flag-threshold", "insertion=0.4"], "once per change"),
    ):
        result = runner.invoke(app, [*args, "--out", str(tmp_path / "bad.parquet"), *bad])
        assert result.exit_code == 2 and problem in result.output, (bad, result.output)
        assert not (tmp_path / "bad.parquet").exists()
    baseline = ["predict", "--baseline", "passthrough", "--data", str(pairs), "--out", str(tmp_path / "bad.parquet")]
    result = runner.invoke(app, [*baseline, "--flag-threshold", "insertion=0.4"])
    assert result.exit_code == 2 and "needs --checkpoint" in result.output


def test_predict_runs_the_refiner_as_many_passes_as_asked(pairs: Path, tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = build_model(replace(PRESETS["tiny"], edge_refine_points=4))
    with torch.no_grad():  # a refiner that moves the boundaries, so that every pass shows
        model.refiner.evidence[-1].weight.normal_(0, 0.3)
    save_model(tmp_path / "refiner.pt", model)
    save_model(tmp_path / "plain.pt", build_model(PRESETS["tiny"]))
    runner = CliRunner()
    frames = load_pairs(pairs).frames

    def run(checkpoint: str, *extra: str) -> tuple[int, str, Path]:
        out = tmp_path / f"{checkpoint}{'_'.join(extra)}.parquet"
        args = ["predict", "--checkpoint", str(tmp_path / f"{checkpoint}.pt"), "--data", str(pairs), "--out", str(out)]
        result = runner.invoke(app, [*args, "--quiet", *extra])
        return result.exit_code, result.output, out

    points = {}
    for extra, recorded in (((), 1), (("--refine-passes", "1"), 1), (("--refine-passes", "2"), 2)):
        code, output, out = run("refiner", *extra)
        assert code == 0, output
        assert json.loads(pq.read_schema(out).metadata[b"exelmap.refine_passes"]) == recorded
        points[extra] = read_predictions(out, frames).elements.points
    assert np.array_equal(points[()], points[("--refine-passes", "1")])
    assert not np.allclose(points[()], points[("--refine-passes", "2")], atol=1e-3)
    code, output, out = run("plain")
    assert code == 0 and json.loads(pq.read_schema(out).metadata[b"exelmap.refine_passes"]) == 0
    for checkpoint, extra, problem in (
        ("refiner", ("--refine-passes", "0"), "edge_refine_passes must be >= 1"),
        ("plain", ("--refine-passes", "2"), "has no edge refiner"),
    ):
        code, output, out = run(checkpoint, *extra)
        assert code == 2 and problem in output and not out.exists(), output
    baseline = ["predict", "--baseline", "passthrough", "--data", str(pairs), "--out", str(tmp_path / "bad.parquet")]
    result = runner.invoke(app, [*baseline, "--refine-passes", "2"])
    assert result.exit_code == 2 and "needs --checkpoint" in result.output


def test_prior_elements_beyond_the_cap_are_passed_through_not_lost(pairs: Path) -> None:
    cap = 3
    cfg = replace(TINY, max_prior_elements=cap)
    ds = FrameDataset(pairs, cfg, load_images=False)
    sizes = np.diff(ds.prior.frame_offsets)
    assert (sizes > cap).any() and any("passed through" in note for note in ds.notes())
    torch.manual_seed(0)
    model = build_model(replace(cfg, images=False))
    items = [int(i) for i in np.argsort(-sizes, kind="stable")[:4]]  # the fullest frames
    subset = torch.utils.data.Subset(ds, items)
    subset.left_out_prior = lambda batch: ds.left_out_prior([items[i] for i in batch])  # type: ignore[attr-defined]
    [(keys, elements)] = list(predict_elements(model, subset, batch_size=4))  # type: ignore[arg-type]
    assert keys == [ds.keys[i] for i in items]
    for k, i in enumerate(items):
        frame = slice(elements.frame_offsets[k], elements.frame_offsets[k + 1])
        unseen = slice(frame.start + cfg.num_queries, frame.stop)  # after the network's queries
        prior = ds.prior.points[ds.prior.frame_offsets[i] : ds.prior.frame_offsets[i + 1]]
        assert unseen.stop - unseen.start == len(prior) - cap
        # The passed-through ones are all but the prior's `cap` nearest, whole, unflagged and at full score.
        dist = np.linalg.norm(prior[:, 0, :, :2], axis=-1).min(-1)
        far = np.setdiff1d(np.arange(len(prior)), np.argsort(dist, kind="stable")[:cap])
        assert dist[far].min() >= dist[np.setdiff1d(np.arange(len(prior)), far)].max()
        assert np.array_equal(elements.points[unseen], prior[far])
        assert (elements.score[unseen] == 1).all() and (elements.p_change[unseen] == 0).all()
        seen = ds[i].prior_points.numpy()
        assert len(seen) == cap and not any(np.allclose(seen[j], prior[m]) for j in range(cap) for m in far)
    with pytest.raises(ValueError, match="augments"):
        FrameDataset(pairs, cfg, load_images=False, augment=(0.4, 0.0, 0.0, 0.0)).left_out_prior([0])


def test_bad_runs_and_checkpoints_give_one_clear_line(pairs: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    base = ["train", "--data", str(pairs), "--out", str(tmp_path / "run"), "--steps", "1", "--quiet"]
    assert runner.invoke(app, base).exit_code == 0
    again = runner.invoke(app, base)
    assert again.exit_code == 2 and "already holds a run" in again.output
    other = runner.invoke(app, [*base, "--resume", "--set", "dim=32", "--set", "fpn_channels=32"])
    assert other.exit_code == 2 and "another model config (differs in fpn_channels, dim)" in other.output
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage")
    result = runner.invoke(
        app, ["predict", "--checkpoint", str(bad), "--data", str(pairs), "--out", str(tmp_path / "p.parquet")]
    )
    assert (
        result.exit_code == 2 and result.output.startswith("error: ") and "not a readable checkpoint" in result.output
    )
    wrong = runner.invoke(app, [*base[:-1], "--set", "no_such_field=1"])
    assert wrong.exit_code == 2 and "unknown model config keys" in wrong.output


def test_logs_without_images_are_refused_up_front_or_skipped_with_a_count(pairs: Path, tmp_path: Path) -> None:
    root = tmp_path / "logs"
    generate_log(root, 7)  # with images
    generate_log(root, 8, WorldConfig(render=False))  # map only
    summary = prepare(root, tmp_path / "ds", progress=False)
    (line,) = [ln for ln in format_summary(summary).splitlines() if ln.startswith("map only")]
    assert line.split()[2:6] == ["1", "logs", "without", "camera"]
    assert PreparedDataset(tmp_path / "ds").manifest["counts"]["logs_map_only"] == 1
    synthesize(tmp_path / "ds", tmp_path / "pairs", progress=False)
    with pytest.raises(DataError, match="1 log\\(s\\) without camera images"):
        FrameDataset(tmp_path / "pairs", TINY)
    ds = FrameDataset(tmp_path / "pairs", TINY, skip_missing=True)
    assert len(ds) > 0 and len(ds.skipped_logs) == 1 and ds.skipped == ds.prior.num_frames - len(ds)
    assert any("logs without camera images" in note for note in ds.notes())
    result = run_cli("train", "--data", str(tmp_path / "pairs"), "--out", str(tmp_path / "run"), "--steps", "1")
    assert result.returncode == 1 and result.stderr.count("\n") == 1 and "without camera images" in result.stderr


@pytest.mark.slow
def test_paper_schedule_and_a_warning_for_a_random_frozen_backbone(pairs: Path, tmp_path: Path) -> None:
    out = tmp_path / "paper"
    result = run_cli("train", "--data", str(pairs), "--out", str(out), "--train-preset", "paper", "--steps", "1")
    assert result.returncode == 0, result.stderr
    train_config = json.loads((out / "config.json").read_text())["train"]
    assert (train_config["batch_size"], train_config["epochs"], train_config["steps"]) == (8, None, 1)
    assert "random weights" not in result.stderr  # the tiny backbone has no pretrained weights to miss
    args = ["--set", "backbone=resnet18", "--set", "fpn_levels=3", "--steps", "1", "--warmup-steps", "1"]
    result = run_cli("train", "--data", str(pairs), "--out", str(tmp_path / "r18"), *args)
    assert result.returncode == 0, result.stderr
    assert "warning: the resnet18 backbone starts from random weights" in result.stderr
    bad = run_cli("train", "--data", str(pairs), "--out", str(tmp_path / "x"), "--train-preset", "nope", "--steps", "1")
    assert bad.returncode == 2 and "unknown training schedule" in bad.stderr


def test_validating_does_not_change_what_is_learnt(pairs: Path, tmp_path: Path) -> None:
    """Validation draws from the random generators (its DataLoader's seed); a run with `--val` must train exactly as
    one without."""
    from exelmap.eval.evaluate import validation_scores
    from exelmap.model.train import TrainConfig, train

    config = TrainConfig(steps=4, warmup_steps=1, lr=1e-3, checkpoint_every=4)
    train(pairs, tmp_path / "plain", TINY, config, progress=False)
    train(
        pairs,
        tmp_path / "val",
        TINY,
        replace(config, val_every=2),
        val_pairs=pairs,
        scorer=validation_scores,
        progress=False,
    )
    plain, validated = (torch.load(tmp_path / run / "model.pt", weights_only=True)["model"] for run in ("plain", "val"))
    assert all(torch.equal(plain[k], validated[k]) for k in plain)
    assert (tmp_path / "val" / "validation" / "step_2" / "report.json").is_file()


@pytest.mark.slow
def test_other_log_images_pass_over_a_twin_of_the_same_drive(tmp_path: Path) -> None:
    """The image-swap control gives each frame the cameras of another drive, never of a log driven along the
    same poses (the demo's unchanged twins), where it would be no control."""
    from exelmap.synth.pairs import synthesize_tbv

    for seed in range(2):
        for twin in (False, True):
            generate_log(tmp_path / "logs" / "test", seed, WorldConfig(real_changes=1, twin=twin))
    labels = [json.loads(p.read_text()) for p in sorted((tmp_path / "logs").glob("*/*/map_changes.json"))]
    (tmp_path / "labels.json").write_text(json.dumps(labels))
    prepare(tmp_path / "logs", tmp_path / "ds", progress=False)
    synthesize_tbv(tmp_path / "ds", tmp_path / "labels.json", tmp_path / "pairs", progress=False)
    ds = FrameDataset(tmp_path / "pairs", TINY, images_from="other_log")
    drive = _drives(tmp_path / "logs" / "test")
    logs = [k[0] for k in ds.keys]
    assert len(set(logs)) == 4
    for f in range(len(ds.keys)):
        assert drive[logs[ds.image_frame[f]]] != drive[logs[f]]


def _drives(folder: Path) -> dict[str, str]:
    """Log id → the id of the changed log of its drive (itself, or the log it is the unchanged twin of)."""
    from exelmap.world.town import twin_log_id

    ids = [p.name for p in folder.iterdir()]
    twins = {twin_log_id(i): i for i in ids}
    return {i: twins.get(i, i) for i in ids}


@pytest.mark.slow
def test_loader_workers_do_not_change_what_is_learnt(pairs: Path, tmp_path: Path) -> None:
    """Samples loaded in a worker process (`num_workers`): the online prior changes of each epoch (drawn in the
    worker, from `(seed, epoch, frame)`) and every weight come out as without it."""
    from exelmap.model.train import TrainConfig, train

    frames = len(FrameDataset(pairs, TINY, load_images=False))
    steps = -(-frames // 4) + 2  # into a second epoch
    config = TrainConfig(
        steps=steps,
        batch_size=4,
        warmup_steps=1,
        lr=1e-3,
        checkpoint_every=steps,
        augment_drop=0.3,
        augment_fake=0.3,
        augment_undo=0.5,
    )
    train(pairs, tmp_path / "inline", TINY, config, progress=False, threads=1)
    train(pairs, tmp_path / "worker", TINY, replace(config, num_workers=1), progress=False, threads=1)
    inline, worker = (torch.load(tmp_path / r / "model.pt", weights_only=True)["model"] for r in ("inline", "worker"))
    assert all(torch.equal(inline[k], worker[k]) for k in inline)
