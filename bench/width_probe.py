"""Where a crossing's width along the road is lost: linear probes from the pixels to the BEV.

For every current-map crossing of sampled frames (centre within 21 m), on a fixed pattern of road points around
its centre (4 offsets across the road × 10 along it, 0.5 m apart, on the crossing's own plane; the pattern does
not depend on the width), this reads the camera pixels, each FPN level's features (the camera that sees the
crossing's two edges farthest apart) and the BEV features (bilinear), and fits a ridge regression from each to the
crossing's width along the road (standardised values, the strength chosen within the training folds by log),
cross-validated over logs (5 folds). Beside them: how many image rows the width spans, and the width of the
model's own nearest prediction for crossings the stale map lacks (inserted). A level the width cannot be read
from, linearly, after a level it can, is where it is lost.

    python bench/width_probe.py CHECKPOINT PAIRS [--frames 600]

Run it on training pairs: it reads the truth, so it needs no held-out set.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from sklearn.linear_model import Ridge
from sklearn.model_selection import GridSearchCV, GroupKFold
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from tqdm import tqdm

from exelmap.data.change import Change
from exelmap.data.elements import PED_CROSSING
from exelmap.model.data import FrameDataset, collate
from exelmap.model.network import load_model

ACROSS = (-0.9, -0.3, 0.3, 0.9)  # metres along the walking direction: zebra bars are 0.6 m, so two hit paint
ALONG = np.arange(-2.25, 2.3, 0.5)  # metres along the road, either side of the centre
BANDS = ((0.0, 10.0), (10.0, 15.0), (15.0, 21.0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("pairs", type=Path)
    parser.add_argument("--frames", type=int, default=600)
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", module="sklearn")  # ill-conditioned folds at the weakest strengths
    model, _ = load_model(args.checkpoint)
    model.eval()
    cfg = model.config
    data = FrameDataset(args.pairs, cfg)
    captured: dict[str, object] = {}
    model.backbone.register_forward_hook(lambda m, i, o: captured.__setitem__("fpn", o))
    model.bev_encoder.register_forward_hook(lambda m, i, o: captured.__setitem__("bev", o))
    frames = np.sort(np.random.default_rng(0).choice(len(data), min(args.frames, len(data)), replace=False))
    h, w = cfg.image_size
    features: dict[str, list[np.ndarray]] = {}
    width, log, distance, span, own = [], [], [], [], []
    with torch.no_grad():
        for start in tqdm(range(0, len(frames), 4), desc="probe", unit="batch"):
            inputs, targets, keys = collate([data[int(i)] for i in frames[start : start + 4]])
            out = model(inputs)[-1]
            fpn, n = captured["fpn"], inputs.K.shape[1]
            bev = captured["bev"].view(len(targets), cfg.bev_h, cfg.bev_w, -1).permute(0, 3, 1, 2)  # rows = ego x
            for b, (target, key) in enumerate(zip(targets, keys, strict=True)):
                points = target.points.numpy()
                for e in np.nonzero(target.kind.numpy() == PED_CROSSING)[0]:
                    left, right = points[e, 1].mean(0), points[e, 2].mean(0)
                    centre = (left + right) / 2
                    if np.abs(centre[:2]).max() > 21:
                        continue
                    walk = points[e, 0, -1] - points[e, 0, 0]
                    walk, road = walk / np.linalg.norm(walk), (left - right) / np.linalg.norm(left - right)
                    pattern = np.array([centre + a * walk + s * road for a in ACROSS for s in ALONG])  # (40, 3)
                    view = _best_view(np.stack([left, right]), inputs.K[b].numpy(), inputs.ego_SE3_cam[b].numpy(), h, w)
                    if view is None:
                        continue
                    cam, rows = view
                    uv = _project(pattern, inputs.K[b, cam].numpy(), inputs.ego_SE3_cam[b, cam].numpy())
                    grid = torch.tensor(uv / [w, h] * 2 - 1, dtype=torch.float32)[None, None]
                    sample = {"pixels": inputs.images[b, cam]} | {
                        f"FPN level {k}": f[b * n + cam] for k, f in enumerate(fpn)
                    }
                    for name, image in sample.items():
                        values = F.grid_sample(image[None], grid, align_corners=False)[0, :, 0]
                        features.setdefault(name, []).append(values.T.reshape(-1).numpy())
                    bev_grid = torch.tensor(pattern[:, [1, 0]] / [cfg.fov_y, cfg.fov_x], dtype=torch.float32)
                    values = F.grid_sample(bev[b][None], bev_grid[None, None], align_corners=False)[0, :, 0]
                    features.setdefault("BEV", []).append(values.T.reshape(-1).numpy())
                    width.append(float(np.linalg.norm(left[:2] - right[:2])))
                    log.append(key[0])
                    distance.append(float(np.linalg.norm(centre[:2])))
                    span.append(rows)
                    own.append(_own_width(out, b, centre) if target.change[e] == int(Change.INSERTED) else np.nan)
    width, distance, span, own = map(np.asarray, (width, distance, span, own))
    print(f"{len(width)} crossing views from {len(set(log))} logs; width {width.min():.1f}-{width.max():.1f} m")
    print("\n| read from | " + " | ".join(f"{lo:.0f}-{hi:.0f} m" for lo, hi in BANDS) + " | all: corr, R² |")
    print("|---|" + "---|" * (len(BANDS) + 1))
    per_metre = span / width
    print(
        "| image rows the width spans (median; 2 m / 4 m) | "
        + " | ".join(f"{2 * np.median(per_metre[m]):.0f} / {4 * np.median(per_metre[m]):.0f}" for m in _bands(distance))
        + " | |"
    )
    for name, rows in features.items():
        x = np.asarray(rows)
        guess = np.zeros_like(width)
        groups = np.asarray(log)
        for train, test in GroupKFold(5).split(x, width, groups):
            probe = GridSearchCV(  # the ridge's strength chosen over the training folds' logs (nested)
                make_pipeline(StandardScaler(), Ridge()), {"ridge__alpha": np.logspace(-1, 5, 13)}, cv=GroupKFold(4)
            )
            guess[test] = probe.fit(x[train], width[train], groups=groups[train]).predict(x[test])
        r2 = 1 - ((guess - width) ** 2).sum() / ((width - width.mean()) ** 2).sum()
        bands = " | ".join(f"{np.corrcoef(guess[m], width[m])[0, 1]:.2f}" for m in _bands(distance))
        print(f"| probe on {name} ({x.shape[1]} values) | {bands} | {np.corrcoef(guess, width)[0, 1]:.2f}, {r2:.2f} |")
    ok = ~np.isnan(own)
    print(
        f"\nThe model's own width, inserted crossings ({ok.sum()} views with a crossing scored >= 0.3 within 2 m): "
        f"correlation {np.corrcoef(own[ok], width[ok])[0, 1]:.2f}, mean {own[ok].mean():.2f} m (truth "
        f"{width[ok].mean():.2f} m)"
    )


def _bands(distance: np.ndarray) -> list[np.ndarray]:
    return [(distance >= lo) & (distance < hi) for lo, hi in BANDS]


def _project(points: np.ndarray, K: np.ndarray, ego_SE3_cam: np.ndarray) -> np.ndarray:
    """`(N, 2)` pixels of ego-frame `(N, 3)` points (in front of the camera)."""
    cam_SE3_ego = np.linalg.inv(ego_SE3_cam)
    p = points @ cam_SE3_ego[:3, :3].T + cam_SE3_ego[:3, 3]
    uv = p @ K.T
    return uv[:, :2] / uv[:, 2:]


def _best_view(edges: np.ndarray, K: np.ndarray, poses: np.ndarray, h: int, w: int) -> tuple[int, float] | None:
    """The camera that sees both edge midpoints `(2, 3)` farthest apart, and how many pixels apart; None if none."""
    best = None
    for cam in range(len(K)):
        cam_SE3_ego = np.linalg.inv(poses[cam])
        if ((edges @ cam_SE3_ego[:3, :3].T + cam_SE3_ego[:3, 3])[:, 2] < 0.5).any():
            continue
        uv = _project(edges, K[cam], poses[cam])
        if ((uv < 0) | (uv >= [w, h])).any():
            continue
        rows = float(np.linalg.norm(uv[0] - uv[1]))
        if best is None or rows > best[1]:
            best = (cam, rows)
    return best


def _own_width(out: dict[str, torch.Tensor], b: int, centre: np.ndarray) -> float:
    """Width of the frame's predicted crossing (score >= 0.3) nearest `centre`, within 2 m; NaN if none."""
    points = out["points"][b].numpy()
    score = out["logits"][b].sigmoid().numpy()[:, PED_CROSSING]
    left, right = points[:, 1, :, :2].mean(1), points[:, 2, :, :2].mean(1)
    gap = np.linalg.norm((left + right) / 2 - centre[:2], axis=1) + 100 * (score < 0.3)
    q = int(gap.argmin())
    return float(np.linalg.norm(left[q] - right[q])) if gap[q] < 2 else float("nan")


if __name__ == "__main__":
    main()
