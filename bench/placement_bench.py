"""How well each decoder layer places the inserted crossings: the edges' error along the road, layer by layer.

For every inserted crossing of the pairs, the detecting query of the last layer (not one of the prior's slots, which
hold the stale map's geometry) that scores it as a crossing (≥ `--score`) with its centre nearest the crossing's
(within 3 m) is followed through the decoder: the reference the first layer starts from (its boundary reference
points, read with a forward pre-hook) and each layer's output. In the truth's
own frame (u along its edges, n across them, which is along the road), the error of one output is the mean over its
two edges of |offset along n − the truth's|, the edges paired either way; the width is the distance between its
edges along n. Prints per stage the median error, the share under 0.25 m and the width's error and correlation with
the truth's width (a width that ignores the truth regresses to the mean: correlation near 0). With the edge refiner
(`ModelConfig.edge_refine_points`) the last layer is shown before it ("layer K, unrefined") and after it.

    python bench/placement_bench.py --checkpoint RUN/model.pt --pairs PAIRS [--frames N]
"""

from __future__ import annotations

import argparse
from datetime import date
from pathlib import Path

import numpy as np
import torch
from common import cpu_name
from numpy.typing import NDArray

from exelmap.data.change import Change
from exelmap.data.elements import PED_CROSSING
from exelmap.model.data import FrameDataset, collate
from exelmap.model.losses import Target
from exelmap.model.network import load_model


def edge_error(edges: NDArray[np.float64], truth: NDArray[np.float64]) -> tuple[float, float]:
    """`(error, width)` of predicted edges `(2, K, 2)` (left, right; ego xy) against the truth's `(2, P, 2)`."""
    u = truth[0, -1] - truth[0, 0]
    u = u / max(float(np.linalg.norm(u)), 1e-9)
    n = np.array([-u[1], u[0]])
    tl, tr = truth[0].mean(0) @ n, truth[1].mean(0) @ n
    pl, pr = edges[0].mean(0) @ n, edges[1].mean(0) @ n
    error = min(abs(pl - tl) + abs(pr - tr), abs(pl - tr) + abs(pr - tl)) / 2
    return float(error), float(abs(pl - pr))


def inserted_crossings(target: Target) -> list[int]:
    """Indices of a frame's inserted crossings among its target elements."""
    return torch.nonzero((target.change == int(Change.INSERTED)) & (target.kind == PED_CROSSING))[:, 0].tolist()


def nearest_detection(
    last: dict[str, torch.Tensor], truth: NDArray[np.float64], score: float, first: int
) -> int | None:
    """The detecting query (from slot `first` on, `ModelConfig.prior_slots`: the prior's own slots hold the stale
    map's geometry, never an inserted crossing's detection) of a one-frame layer output `last` that scores ≥ `score`
    as a crossing with its centre nearest the centre of `truth` `(3, P, 3)`, within 3 m; None without one."""
    found = first + torch.nonzero(last["logits"][0, first:, PED_CROSSING].sigmoid() >= score)[:, 0].numpy()
    if len(found) == 0:
        return None
    distance = np.linalg.norm(last["points"][0, found, 0, :, :2].mean(1).numpy() - truth[0, :, :2].mean(0), axis=1)
    return int(found[int(np.argmin(distance))]) if distance.min() <= 3.0 else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--pairs", type=Path, required=True)
    parser.add_argument("--frames", type=int, default=400, help="at most this many frames, drawn with seed 0")
    parser.add_argument("--score", type=float, default=0.3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model, _ = load_model(args.checkpoint)
    model.eval()
    cfg = model.config
    starts: list[torch.Tensor] = []  # the first layer's boundary references `(B, Q, 2R, 2)`, BEV [0, 1]
    model.decoder.layers[0].register_forward_pre_hook(lambda _, inputs: starts.append(inputs[3].detach()))
    dataset = FrameDataset(args.pairs, cfg)
    frames = np.arange(len(dataset))
    if args.frames < len(frames):
        frames = np.sort(np.random.default_rng(0).choice(frames, args.frames, replace=False))
    rows, widths = [], []
    with torch.no_grad():
        for i in frames.tolist():
            inputs, targets, _ = collate([dataset[i]])
            t = targets[0]
            inserted = inserted_crossings(t)
            if not inserted:
                continue
            starts.clear()
            outputs = model(inputs)
            ref = starts[-1][0]  # (Q, 2R, 2): (column, row) in [0, 1]
            start = torch.stack([ref[..., 1] * 2 * cfg.fov_x - cfg.fov_x, ref[..., 0] * 2 * cfg.fov_y - cfg.fov_y], -1)
            start = start.view(len(start), 2, -1, 2).numpy()  # (Q, 2, R, 2) left, right
            last = outputs[-1]
            for k in inserted:
                truth = t.points[k].numpy()
                q = nearest_detection(last, truth, args.score, cfg.prior_slots)
                if q is None:
                    continue
                stages = [start[q]] + [o["points"][0, q, 1:, :, :2].numpy() for o in outputs]
                if "coarse_points" in last:
                    stages.insert(-1, last["coarse_points"][0, q, 1:, :, :2].numpy())
                measured = [edge_error(edges, truth[1:, :, :2]) for edges in stages]
                rows.append([e for e, _ in measured] + [w for _, w in measured])
                widths.append(edge_error(truth[1:, :, :2], truth[1:, :, :2])[1])
    r, truth_width = np.asarray(rows), np.asarray(widths)
    print(f"{date.today()}, {cpu_name()}, {args.checkpoint} on {args.pairs}: {len(r)} inserted pieces followed")
    header = ["stage", "edge error median, m", "under 0.25 m", "width error median, m", "width's correlation"]
    print("\n| " + " | ".join(header) + " |\n" + "|---" * len(header) + "|")
    stages = len(r[0]) // 2 if len(r) else 0
    names = ["start"] + [f"layer {k + 1}" for k in range(cfg.decoder_layers)]
    if stages > len(names):
        names.insert(-1, f"layer {cfg.decoder_layers}, unrefined")
    for s in range(stages):
        error, width = r[:, s], r[:, stages + s]
        name = names[s]
        corr = np.corrcoef(truth_width, width)[0, 1] if width.std() > 0 else float("nan")
        print(
            f"| {name} | {np.median(error):.2f} | {np.mean(error < 0.25):.2f} | "
            f"{np.median(np.abs(width - truth_width)):.2f} | {corr:.2f} |"
        )


if __name__ == "__main__":
    main()
