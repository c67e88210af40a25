"""The fused update against the frame-level predictions it is made from, for trained runs and their controls.

For each run (a folder holding `model.pt`, e.g. from `bench/learning_bench.py`) and each held-out set of a demo
world: predict every frame, fuse the log's frames with `exelmap update` (default `FusionConfig`), and evaluate both
the frame-level predictions and `UPDATE_DIR/predictions.parquet` (the updated map cropped back into every frame)
with the strategies (a)–(i), beside the pass-through prior, with the paired accuracy on the twin logs. Then the
log-level events (j) of the update. With `--online`, also the online update (`exelmap update --online`: each
frame's updated map fused from that frame and the ones before it), scored the same way. Prints one markdown
table per set; predictions, updates and reports stay in `--out`.

    python bench/fused_bench.py --world DEMO --runs RUN [RUN ...] [--sets val test] [--out fused_bench]
        [--no-weigh-by-view] [--refine-passes N] [--online [--online-min-frames N [N ...]]]

A run folder without `model.pt` names a demo folder's own predictions: `--runs DEMO/predictions/model` reads
`DEMO/predictions/<set>_model.parquet`. Give each fusion or refinement setting its own `--out` (what is there is
reused).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from datetime import date
from pathlib import Path

from common import cpu_name

from exelmap.eval.baselines import write_passthrough
from exelmap.eval.evaluate import evaluate
from exelmap.model.train import predict
from exelmap.update.fusion import FusionConfig
from exelmap.update.update import update
from exelmap.world.demo import format_comparison, format_events
from exelmap.world.twins import twin_accuracy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", type=Path, required=True, help="a demo folder (`run_demo(..., no_train=True)`)")
    parser.add_argument("--runs", type=Path, nargs="+", required=True, help="run folders holding model.pt")
    parser.add_argument("--sets", nargs="+", default=["val", "test"])
    parser.add_argument("--out", type=Path, default=Path("fused_bench"))
    parser.add_argument(
        "--no-weigh-by-view", action="store_true", help="count every frame's vote alike (FusionConfig.weigh_by_view)"
    )
    parser.add_argument(
        "--refine-passes", type=int, help="predict with this edge_refine_passes (runs whose model has a refiner)"
    )
    parser.add_argument(
        "--online",
        action="store_true",
        help="also the online update (FusionConfig.online): each frame's from the frames so far",
    )
    parser.add_argument(
        "--online-min-frames",
        type=int,
        nargs="+",
        default=[FusionConfig.min_frames],
        help="with --online, one online update per value of min_frames (rows `online<N>` beside the default's)",
    )
    args = parser.parse_args()
    config = FusionConfig(weigh_by_view=not args.no_weigh_by_view)
    fusions = {"fused": config}
    for n in args.online_min_frames if args.online else []:
        fusions["online" if n == config.min_frames else f"online{n}"] = replace(config, online=True, min_frames=n)
    print(f"{date.today()}, {cpu_name()}, world {args.world}")
    for split in args.sets:
        pairs = args.world / "pairs" / split
        out = args.out / split
        out.mkdir(parents=True, exist_ok=True)
        preds = {"passthrough": out / "passthrough.parquet"}
        if not preds["passthrough"].exists():
            write_passthrough(pairs, preds["passthrough"])
        updates = {}
        for run in args.runs:
            frame = out / f"{run.name}.parquet"
            if not (run / "model.pt").is_file():
                frame = run.parent / f"{split}_{run.name}.parquet"  # a demo folder's predictions
            elif not frame.exists():
                predict(
                    run / "model.pt",
                    pairs,
                    frame,
                    batch_size=4,
                    progress=False,
                    threads=1,
                    refine_passes=args.refine_passes,
                )
            preds[run.name] = frame
            for label, fusion in fusions.items():
                folder = out / f"{run.name}_{'update' if label == 'fused' else label}"
                if not (folder / "predictions.parquet").exists():
                    update(pairs, frame, folder, fusion, progress=False)
                preds[f"{run.name}, {label}"] = folder / "predictions.parquet"
            updates[run.name] = out / f"{run.name}_update"
        reports = {
            f"{split}/{who}": evaluate(pairs, path, out / "reports" / who.replace(", ", "_"), progress=False)
            for who, path in preds.items()
        }
        twins = {f"{split}/{who}": paired for who, paired in twin_accuracy(pairs, preds).items()}
        print(f"\n{split}:\n\n" + format_comparison(reports, twins))
        events = {
            f"{split}/{name}": evaluate(
                pairs, preds[name], out / "reports" / f"{name}_events", progress=False, update_dir=folder
            )
            for name, folder in updates.items()
        }
        print("\n" + format_events(events))


if __name__ == "__main__":
    main()
