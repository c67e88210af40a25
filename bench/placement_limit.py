"""How precisely the rendered pixels can place a crossing's painted edges, by distance and image scale.

A reference with no learning, for the detector's placement (`bench/placement_bench.py`): for each demo-world drive
(given by its seed; a val drive's world, with its real changes) rendered at each image scale, every painted
crossing whose two edges a camera image sees (pixels on the bars' strip on both sides of each), its centre within
26 m ahead or behind and to the side, is fitted by a matched
template that knows everything but where the crossing's two edges lie across its width: the camera, the ground,
the bars' pattern along the crossing. Over the pixels whose ground point lies on the crossing's bars' strip and
within 2.5 m of it, the template is 1 on the bars and 0 elsewhere; the two edge shifts (each on a grid of ±1.5 m
in steps of 0.05 m) whose template correlates best with the image's grey values are the fit, and their distance
from the truth is its error. Ties (shifts that move no pixel centre across an edge) are resolved to their mean.
This is the estimate a fit with the right model makes (the best-fit two-level template, least squares), so it
shows what the pixels hold; a learnt detector that reads them well can approach it, not beat it by much.

    python bench/placement_limit.py --seeds 10 11 12 13 --scales 0.125 0.25 [--every 4]

Each log is generated in a temporary folder (`exelmap.world.town.generate_log`, the demo's val settings) and removed
after its fit.
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image
from tqdm import tqdm

from exelmap.data.cameras import read_rig
from exelmap.data.poses import interpolate_poses, read_poses
from exelmap.world.render import ZEBRA_BAR_M, ZEBRA_GAP_M, ZEBRA_START_M, camera_rays, ground_hits
from exelmap.world.town import WorldConfig, generate_log

SHIFTS = np.round(np.arange(-1.5, 1.5001, 0.05), 3)
MARGIN_M = 2.5
BANDS = (0.0, 10.0, 15.0, 20.0, 26.0)


def painted_crossings(log_dir: Path) -> list[NDArray[np.float64]]:
    """`(4, 2)` corner polygons (edge1's two points, then edge2's reversed) of the crossings the log's world paints:
    the map's, less those deleted in the world, plus those inserted (`map_changes.json`)."""
    changes = json.loads((log_dir / "map_changes.json").read_text())["events"]
    gone = {tuple(np.round(e["polygon"], 1).ravel()) for e in changes if e["change_type"] == "delete_crosswalk"}
    archive = json.loads(next((log_dir / "map").glob("log_map_archive_*.json")).read_text())
    out, removed = [], 0
    for c in archive["pedestrian_crossings"].values():
        e1 = np.array([[p["x"], p["y"]] for p in c["edge1"]])
        e2 = np.array([[p["x"], p["y"]] for p in c["edge2"]])
        corners = np.array([e1[0], e1[-1], e2[-1], e2[0]])
        if tuple(np.round(corners, 1).ravel()) in gone:
            removed += 1
        else:
            out.append(corners)
    if removed != len(gone):  # an unpainted crossing fitted to bare road would pass for a poor fit
        raise SystemExit(f"{log_dir / 'map_changes.json'}: a deleted crossing matches none of the map's")
    out += [np.array(e["polygon"]) for e in changes if e["change_type"] == "insert_crosswalk"]
    return out


def fit_edges(grey: NDArray[np.float64], xy: NDArray[np.float64], corners: NDArray[np.float64]) -> tuple | None:
    """The best-correlating shifts `(d1, d2)` of edge1 and edge2 across the crossing (metres, positive towards
    edge2), or None where too few pixels see it.

    Args:
        grey: `(M,)` grey values of the pixels that see the ground.
        xy: `(M, 2)` their ground points, city frame.
        corners: `(4, 2)` the crossing (`painted_crossings`).
    """
    a0, a1, b1 = corners[0], corners[1], corners[2]
    length = float(np.linalg.norm(a1 - a0))
    along = (a1 - a0) / length
    width = float(np.dot(b1 - a1, np.array([-along[1], along[0]])))
    across = np.array([-along[1], along[0]]) * np.sign(width)
    width = abs(width)
    u, v = (xy - a0) @ along, (xy - a0) @ across
    window = (u >= 0) & (u <= length) & (v >= -MARGIN_M) & (v <= width + MARGIN_M)
    if window.sum() < 20:
        return None
    g, u, v = grey[window], u[window], v[window]
    starts = np.arange(ZEBRA_START_M, length - ZEBRA_BAR_M, ZEBRA_BAR_M + ZEBRA_GAP_M)
    on_bar = ((u[:, None] >= starts) & (u[:, None] <= starts + ZEBRA_BAR_M)).any(1)
    vb = v[on_bar]
    sides = ((vb >= -1) & (vb < 0), (vb >= 0) & (vb <= width), (vb > width) & (vb <= width + 1))
    if min(int(side.sum()) for side in sides) < 2:  # both edges seen, with pixels on either side of each
        return None
    # Template t = on_bar & (d1 <= v <= width + d2): its sums over the pixels from cumulative sums along v.
    order = np.argsort(v)
    vb, gb = v[order][on_bar[order]], g[order][on_bar[order]]
    count = np.concatenate([[0], np.arange(1, len(vb) + 1)])
    total = np.concatenate([[0.0], np.cumsum(gb)])
    lo = np.searchsorted(vb, SHIFTS, side="left")  # first bar pixel with v >= d1
    hi = np.searchsorted(vb, width + SHIFTS, side="right")  # past the last with v <= width + d2
    n_t = count[hi][None, :] - count[lo][:, None]  # (d1, d2)
    s_gt = total[hi][None, :] - total[lo][:, None]
    n, s_g = len(g), g.sum()
    var_t = n_t - n_t**2 / n
    cov = s_gt - s_g * n_t / n
    r = np.where(var_t > 0, cov / np.sqrt(np.maximum(var_t, 1e-12)), -np.inf)
    best = r >= r.max() - 1e-9 * max(1.0, abs(r.max()))
    i, j = np.nonzero(best)
    return float(SHIFTS[i].mean()), float(SHIFTS[j].mean())


def log_errors(log_dir: Path, every: int) -> list[tuple[float, float, float]]:
    """`(|x| of the crossing's centre in the ego frame, edge1 error, edge2 error)` for every fitted view."""
    from av2.map.map_api import GroundHeightLayer

    ground = GroundHeightLayer.from_file(log_dir / "map")
    pose_ns, city_SE3_ego = read_poses(log_dir)
    crossings = painted_crossings(log_dir)
    heights = [ground.get_ground_height_at_xy(c) for c in crossings]
    centres = np.array([np.append(c.mean(0), [z.mean(), 1.0]) for c, z in zip(crossings, heights, strict=True)])
    rows = []
    for cam in read_rig(log_dir):
        paths = sorted((log_dir / "sensors" / "cameras" / cam.name).glob("*.jpg"))[::every]
        if not paths:
            continue
        w, h = Image.open(paths[0]).size
        K = np.diag([w / cam.width, h / cam.height, 1.0]) @ cam.K
        rays = camera_rays(K, (w, h))
        stamps = np.array([int(p.stem) for p in paths], dtype=np.int64)
        for path, ego in zip(paths, interpolate_poses(pose_ns, city_SE3_ego, stamps), strict=True):
            city_SE3_cam = ego @ cam.ego_SE3_cam
            idx, _, xy = ground_hits(ground, city_SE3_cam, rays)
            grey = np.asarray(Image.open(path), dtype=np.float64).reshape(-1, 3).mean(1)[idx]
            centres_ego = centres @ np.linalg.inv(ego).T  # (K, 4) the crossings' centres in the ego frame
            near = np.nonzero(np.abs(centres_ego[:, :2]).max(1) < BANDS[-1])[0]
            for k in near.tolist():
                fit = fit_edges(grey, xy, crossings[k])
                if fit is not None:
                    rows.append((abs(float(centres_ego[k, 0])), abs(fit[0]), abs(fit[1])))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", required=True, help="drive seeds (the demo's: seed·100003 + i)")
    parser.add_argument("--scales", type=float, nargs="+", default=[0.125, 0.25])
    parser.add_argument("--every", type=int, default=4, help="fit every this many images of each camera")
    args = parser.parse_args()
    print("| scale | \\|x\\| m | views | edge error median, m | both edges within 0.25 m | 0.5 m | 1.0 m |")
    print("|---|---|---|---|---|---|---|")
    bar = tqdm(total=len(args.scales) * len(args.seeds), desc="render and fit", unit="log")
    for scale in args.scales:
        rows = []
        for seed in args.seeds:
            world = replace(WorldConfig(render=True, real_changes=1), image_scale=scale)
            with tempfile.TemporaryDirectory() as folder:
                rows += log_errors(generate_log(Path(folder), seed, world), args.every)
            bar.update()
        r = np.array(rows).reshape(-1, 3)
        for lo, hi in itertools.pairwise(BANDS):
            s = r[(r[:, 0] >= lo) & (r[:, 0] < hi)]
            if not len(s):
                continue
            worst = s[:, 1:].max(1)
            print(
                f"| {scale} | {lo:.0f}–{hi:.0f} | {len(s)} | {np.median(s[:, 1:]):.2f} | {np.mean(worst < 0.25):.2f} | "
                f"{np.mean(worst < 0.5):.2f} | {np.mean(worst < 1.0):.2f} |"
            )


if __name__ == "__main__":
    main()
