"""Train only an edge refiner on a trained, frozen model (a second stage), and see where it places the insertions.

The checkpoint's network (trained without `edge_refine_points`) gets an `EdgeRefiner` (`exelmap.model.refine`,
`edge_refine_points` 8, denoising `edge_refine_noise_m`); everything else is frozen and kept in eval mode. The
refiner learns for `--steps` steps of 2 training frames (AdamW 1e-3, 50 warm-up steps, cosine) from its two terms,
the refined geometry's L1 and the denoising L1 (`exelmap.model.losses.layer_losses`); with `--ends` the refiner
moves the crossings' ends too (`edge_refine_ends`), with `--turn` each boundary may turn (`edge_refine_turn`).
Then, on the val pairs, for every inserted crossing its nearest detecting last-layer crossing (scored ≥ 0.3,
centre within 3 m) gives the edges' error along the road before and after the refiner
(`bench/placement_bench.edge_error`), by distance ahead, with the mean height error of the detection's unrefined
points and of the prior's ground under the truth (`exelmap.model.refine.on_ground`); and the run's `model.pt` is
written, to score with `bench/fused_bench.py --runs OUT`. With `--steps 0` a checkpoint that
has a refiner is evaluated as it is; `--passes N` evaluates with `edge_refine_passes` N (each pass from the last's
geometry; `bench/fused_bench.py --refine-passes N` scores the same).

    python bench/refiner_stage2.py --checkpoint RUN/model.pt --train PAIRS --val PAIRS --out OUT [--steps 1500]
    python bench/refiner_stage2.py --checkpoint OUT/model.pt --val PAIRS --steps 0 --passes 2
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import replace
from datetime import date
from pathlib import Path

import numpy as np
import torch
from common import cpu_name
from placement_bench import edge_error, inserted_crossings, nearest_detection
from tqdm import tqdm

from exelmap.model.data import FrameDataset, collate
from exelmap.model.losses import layer_losses
from exelmap.model.network import ExelMap, build_model, load_model, reconfigured, save_model
from exelmap.model.refine import on_ground

BANDS = ((0, 10), (10, 15), (15, 26))


def train_refiner(base: ExelMap, args: argparse.Namespace) -> tuple[ExelMap, float]:
    """`base` with a refiner trained on `args.train` (the rest frozen), written to `args.out/model.pt`."""
    cfg = replace(
        base.config,
        edge_refine_points=8,
        edge_refine_noise_m=args.noise,
        edge_refine_ends=args.ends,
        edge_refine_turn=args.turn,
    )
    model = build_model(cfg)
    missing, unexpected = model.load_state_dict(base.state_dict(), strict=False)
    assert not unexpected and all(k.startswith("refiner.") for k in missing), (missing, unexpected)
    for name, p in model.named_parameters():
        p.requires_grad = name.startswith("refiner.")
    optimizer = torch.optim.AdamW(model.refiner.parameters(), lr=1e-3, weight_decay=0.01)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: min(1.0, (s + 1) / 50) * 0.5 * (1 + math.cos(math.pi * s / args.steps))
    )
    train = FrameDataset(args.train, cfg)
    rng = np.random.default_rng(0)
    model.eval()
    model.refiner.train()
    start = time.time()
    for _ in tqdm(range(args.steps), desc="refiner", unit="step"):
        inputs, targets, _ = collate([train[int(i)] for i in rng.choice(len(train), 2, replace=False)])
        terms = layer_losses(model(inputs)[-1], targets, cfg)
        optimizer.zero_grad(set_to_none=True)
        (terms["reg"] + terms["denoise"]).backward()
        optimizer.step()
        schedule.step()
    model.eval()
    save_model(args.out / "model.pt", model, {"stage2_of": str(args.checkpoint), "stage2_steps": args.steps})
    return model, time.time() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--train", type=Path)
    parser.add_argument("--val", type=Path, required=True)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--noise", type=float, default=1.0, help="edge_refine_noise_m")
    parser.add_argument("--ends", action="store_true", help="edge_refine_ends: refine the crossings' ends too")
    parser.add_argument("--turn", action="store_true", help="edge_refine_turn: the boundaries may turn")
    parser.add_argument("--passes", type=int, help="edge_refine_passes at evaluation (default: the checkpoint's)")
    args = parser.parse_args()
    if args.steps and (args.train is None or args.out is None):
        parser.error("training a refiner (--steps > 0) needs --train and --out")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    base, _ = load_model(args.checkpoint)
    if bool(base.config.edge_refine_points) != (args.steps == 0):
        raise SystemExit(f"{args.checkpoint}: train a refiner on a checkpoint without one, or give --steps 0")
    model, seconds = (base, 0.0) if args.steps == 0 else train_refiner(base, args)
    if args.passes is not None:
        model = reconfigured(model, replace(model.config, edge_refine_passes=args.passes))
    cfg = model.config
    model.eval()
    val = FrameDataset(args.val, cfg)
    rows = []
    with torch.no_grad():
        for i in range(len(val)):
            inputs, targets, _ = collate([val[i]])
            t = targets[0]
            inserted = inserted_crossings(t)
            if not inserted:
                continue
            last = model(inputs)[-1]
            q0 = cfg.prior_slots
            for k in inserted:
                truth = t.points[k].numpy()
                q = nearest_detection(last, truth, 0.3, q0)
                if q is None:
                    continue
                before, _ = edge_error(last["coarse_points"][0, q, 1:, :, :2].numpy(), truth[1:, :, :2])
                after, _ = edge_error(last["points"][0, q, 1:, :, :2].numpy(), truth[1:, :, :2])
                ground = on_ground(t.points[k][None, None], inputs.prior_points, inputs.prior_mask)[0, 0].numpy()
                decoder_dz = np.abs(last["coarse_points"][0, q, ..., 2].numpy() - truth[..., 2]).mean()
                ground_dz = np.abs(ground[..., 2] - truth[..., 2]).mean()
                rows.append((abs(float(truth[0, :, 0].mean())), before, after, decoder_dz, ground_dz))
    trained = f"{args.steps} steps in {seconds / 60:.1f} min"
    print(f"{date.today()}, {cpu_name()}, {args.checkpoint} + refiner ({trained}), {cfg.edge_refine_passes} pass(es)")
    print(
        "\n| \\|x\\| m | inserted pieces | edge error, unrefined → refined, median m | within 0.25 m | 0.5 m "
        "| height error, decoder / prior's ground, median m |"
    )
    print("|---|---|---|---|---|---|")
    r = np.array(rows).reshape(-1, 5)
    for lo, hi in BANDS:
        s = r[(r[:, 0] >= lo) & (r[:, 0] < hi)]
        if len(s):
            print(
                f"| {lo}–{hi} | {len(s)} | {np.median(s[:, 1]):.2f} → {np.median(s[:, 2]):.2f} | "
                f"{np.mean(s[:, 2] < 0.25):.2f} | {np.mean(s[:, 2] < 0.5):.2f} | "
                f"{np.median(s[:, 3]):.2f} / {np.median(s[:, 4]):.2f} |"
            )


if __name__ == "__main__":
    main()
