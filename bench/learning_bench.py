"""Learning benchmark: validation metrics against training step, for each model variant beside its no-image control.

On a demo world (`exelmap demo --no-train`, made here unless `--world` names one), each variant of the tiny network
is trained with the demo's training settings, and beside it, in a second process, the same variant without its
camera branch (`images=False`). Both are validated on the world's held-out val logs every `--val-every` steps
(the evaluate strategies, `exelmap.model.train.validate`). Prints a markdown table and writes a PNG of
SF mAcc (a), insertion and deletion mAcc (c) and updated-map crossing AP (i) against step, with the pass-through
prior's scores on the same val logs (`pass-through_<world>`, step 0 in the table, a dotted line in the picture).

    python bench/learning_bench.py [--variants queries cells cross_attention] [--steps 2000] [--seeds 0]
        [--world DEMO] [--train-world MORE_DRIVES] [--set 'image_size=[192, 256]'] [--train-set ema_decay=0.999]
        [--no-controls]

The table and the picture hold every run in `--out`, so runs of separate invocations into one folder are shown
together; `--plot-only` redraws them without training.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import replace
from datetime import date
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from common import cpu_name

from exelmap.eval.baselines import write_passthrough
from exelmap.eval.evaluate import validation_scores
from exelmap.model.config import PRESETS
from exelmap.world.demo import DEMO_MODEL_OVERRIDES, DEMO_TRAINING, run_demo, train_side_by_side

VARIANTS: dict[str, dict[str, object]] = {
    "queries": dict(DEMO_MODEL_OVERRIDES),
    # the selected queries start from the element a per-cell head regresses, cells taken apart by 2 m suppression
    "cells": {**DEMO_MODEL_OVERRIDES, "cell_geometry": True, "cell_nms_m": 2.0},
    "cross_attention": {**DEMO_MODEL_OVERRIDES, "prior_mode": "cross_attention"},  # ExelMap's own design
}
METRICS = {
    "val/a_all_macc": "(a) SF mAcc",
    "val/c_insertion_macc": "(c) insertion mAcc",
    "val/c_deletion_macc": "(c) deletion mAcc",
    "val/i_ap_ped_crossing": "(i) AP crossing",
}


def validation_curve(run: Path) -> list[dict[str, float]]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [r for r in rows if any(k.startswith("val/") for k in r)]


def record_passthrough(world: Path, out: Path) -> None:
    """The stale map's scores on the world's val logs, as a one-row run `pass-through_<world>` of `out`: the bar
    that the updated map's AP (i) is read against (it differs between worlds)."""
    run = out / f"pass-through_{world.name}"
    run.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        pred = Path(tmp) / "passthrough.parquet"
        write_passthrough(world / "pairs" / "val", pred)
        scores = validation_scores(world / "pairs" / "val", pred, Path(tmp) / "report")
    row = {"step": 0, **{f"val/{k}": v for k, v in scores.items()}}
    (run / "metrics.jsonl").write_text(json.dumps(row) + "\n")


def world_seed(pairs: Path) -> int | None:
    """The seed a pairs folder was made with (its manifest), None where there is no such folder."""
    manifest = pairs / "manifest.json"
    return json.loads(manifest.read_text())["config"]["seed"] if manifest.is_file() else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", type=Path, help="a demo folder made with --no-train (default: made here)")
    parser.add_argument(
        "--train-world",
        type=Path,
        help="a demo folder whose train pairs are trained on instead of the world's, e.g. more drives of another "
        "seed: run_demo(DIR, seed=7, sizes={'train': 30, 'val': 0, 'test': 0}, no_train=True)",
    )
    parser.add_argument("--out", type=Path, default=Path("learning_bench"))
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--set", nargs="*", default=[], help="KEY=JSON model config overrides for every variant")
    parser.add_argument("--train-set", nargs="*", default=[], help="KEY=JSON training config overrides")
    parser.add_argument("--steps", type=int, default=DEMO_TRAINING.steps)
    parser.add_argument("--val-every", type=int, default=500)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--plot-only", action="store_true", help="draw the runs already in --out")
    parser.add_argument(
        "--no-controls",
        action="store_true",
        help="train the image models only, where their controls are trained already: a control has no cameras, so "
        "options of the image branch (image_size, decoder_image_points, the refiner) build the same control",
    )
    args = parser.parse_args()
    extra = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)}
    train_extra = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.train_set)}
    train_seed = None if args.train_world is None else world_seed(args.train_world / "pairs" / "train")
    if args.train_world is not None and train_seed is None:
        parser.error(f"--train-world {args.train_world}: no pairs/train/manifest.json (a demo folder)")
    with tempfile.TemporaryDirectory() as tmp:
        world = args.world
        if world is None and not args.plot_only:
            world = Path(tmp) / "world"
            run_demo(world, no_train=True, progress=False)
        if world is not None and train_seed is not None and train_seed == world_seed(world / "pairs" / "val"):
            parser.error("--train-world has the seed of the world: its drives would repeat the held-out ones")
        if not args.plot_only:
            record_passthrough(world, args.out)
        for variant in [] if args.plot_only else args.variants:
            for seed in args.seeds:
                model = replace(PRESETS["tiny"], **{**VARIANTS[variant], **extra})
                training = replace(
                    DEMO_TRAINING,
                    steps=args.steps,
                    seed=seed,
                    val_every=args.val_every,
                    checkpoint_every=args.steps,
                    **train_extra,
                )
                runs = {f"{variant}_seed{seed}": model}
                if not args.no_controls:
                    runs[f"{variant}_no_images_seed{seed}"] = model.without_images()
                train_pairs = (args.train_world or world) / "pairs" / "train"
                train_side_by_side(train_pairs, args.out, runs, training, True, world / "pairs" / "val")
    curves = {run.name: validation_curve(run) for run in sorted(p.parent for p in args.out.glob("*/metrics.jsonl"))}
    overrides = {**extra, **train_extra} or "none"
    print(f"\n{date.today()}, {cpu_name()}, the runs in {args.out}, overrides {overrides}\n")
    print("| run | step | " + " | ".join(METRICS.values()) + " |")
    print("|---|---|" + "---|" * len(METRICS))
    for name, rows in curves.items():
        for r in rows:
            values = " | ".join("–" if r.get(k) is None else f"{100 * r[k]:.1f}" for k in METRICS)
            print(f"| {name} | {r['step']} | {values} |")
    fig, axes = plt.subplots(1, len(METRICS), figsize=(4 * len(METRICS), 3.4), constrained_layout=True)
    for ax, (key, title) in zip(axes, METRICS.items(), strict=True):
        for name, rows in curves.items():
            if name.startswith("pass-through"):
                ax.axhline(100 * (rows[0].get(key) or 0.0), color="grey", linestyle=":", label=name)
                continue
            style = "--" if "no_images" in name else "-"
            ax.plot([r["step"] for r in rows], [100 * (r.get(key) or 0.0) for r in rows], style, label=name)
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    args.out.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out / "learning.png", dpi=110)
    print(f"\n{args.out / 'learning.png'}")


if __name__ == "__main__":
    main()
