"""A change's flag threshold swept on trained runs: the val headline at each threshold (docs/benchmarks.md, "The
insertion flag's threshold", "The deletion flag's threshold").

For each run (a folder holding `model.pt`: the model, its no-image control) and each threshold, `exelmap predict
--flag-threshold CHANGE=T` on the world's pairs (the checkpoint's other thresholds kept), then SF / insertion /
deletion mAcc (ε = 0.3) and the crossing AP (i). Prints one markdown table; predictions and reports stay in `--out`.

    python bench/flag_threshold_bench.py --world DEMO --runs RUN [RUN ...] --change insertion \
        --thresholds 0.3 0.35 0.4 0.45 0.5 [--set val] [--out flag_threshold_bench] [--refine-passes N]
"""

from __future__ import annotations

import argparse
from datetime import date
from pathlib import Path

from common import cpu_name

from exelmap.data.change import Change
from exelmap.eval.evaluate import validation_scores
from exelmap.model.train import predict

COLUMNS = ("a_all_macc", "c_insertion_macc", "c_deletion_macc", "i_ap_ped_crossing")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", type=Path, required=True, help="a demo folder (`run_demo(..., no_train=True)`)")
    parser.add_argument("--runs", type=Path, nargs="+", required=True, help="run folders holding model.pt")
    parser.add_argument("--change", default="insertion", help="insertion, deletion or marking")
    parser.add_argument("--thresholds", type=float, nargs="+", required=True)
    parser.add_argument("--set", dest="split", default="val", help="the held-out set to score (choose on val)")
    parser.add_argument("--out", type=Path, default=Path("flag_threshold_bench"))
    parser.add_argument(
        "--refine-passes", type=int, help="predict with this edge_refine_passes (runs whose model has a refiner)"
    )
    args = parser.parse_args()
    change = Change.from_noun(args.change)
    pairs = args.world / "pairs" / args.split
    print(f"{date.today()}, {cpu_name()}, world {args.world}, {args.split}, {change.noun} threshold swept\n")
    print("| run | threshold | (a) SF mAcc | (c) insertion mAcc | (c) deletion mAcc | (i) AP crossing |")
    print("|---|---|---|---|---|---|")
    for run in args.runs:
        for t in args.thresholds:
            folder = args.out / args.split / run.name / f"{change.noun}_{t}"
            folder.mkdir(parents=True, exist_ok=True)
            preds = folder / "predictions.parquet"
            predict(
                run / "model.pt",
                pairs,
                preds,
                progress=False,
                threads=1,
                flag_thresholds={change: t},
                refine_passes=args.refine_passes,
            )
            scores = validation_scores(pairs, preds, folder / "report")
            cells = " | ".join("–" if scores.get(k) is None else f"{100 * scores[k]:.1f}" for k in COLUMNS)
            print(f"| {run.name} | {t} | {cells} |", flush=True)


if __name__ == "__main__":
    main()
