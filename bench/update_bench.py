"""What `exelmap update` costs per log: the fusion, the online update, and the road surface under it.

For the logs of a PAIRS folder and a predictions file for them (e.g. a demo folder's
`predictions/val_model.parquet`): per log, the seconds of one fusion of the whole log (`fuse_log`) and of the online
update (`online_frames`: one fusion per frame). Then the road surface that gives inserted crossings their heights,
on every log's stale map: `RoadSurface` against scipy's `LinearNDInterpolator` over the same triangulation, at
points scattered over the lanes (largest height difference, whether both leave the same points uncovered, seconds
per log). Run it on an idle machine and again beside a training run: scipy's barycentric transforms go through
threaded BLAS/LAPACK, which stalls when the cores are busy.

    python bench/update_bench.py --pairs DEMO/pairs/val --pred DEMO/predictions/val_model.parquet
"""

from __future__ import annotations

import argparse
import time
from datetime import date
from pathlib import Path

import numpy as np
from common import cpu_name
from scipy.interpolate import LinearNDInterpolator

from exelmap.data import schema
from exelmap.data.dataset import PairsDataset, load_pairs
from exelmap.data.elements import LANE
from exelmap.data.predictions import element_ids, frame_elements_from_lists, read_predictions
from exelmap.update.fusion import FusionConfig, Rigs, fuse_log, road_surface
from exelmap.update.update import online_frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=Path, required=True)
    parser.add_argument("--pred", type=Path, required=True)
    args = parser.parse_args()
    pairs, data = PairsDataset(args.pairs), load_pairs(args.pairs)
    read = read_predictions(args.pred, data.frames, data.num_points, log_digests=data.log_digests).elements
    cfg = pairs.manifest["prepare_config"]
    fov, min_length = (float(cfg["fov_x"]), float(cfg["fov_y"])), float(cfg["min_piece_length"])
    fused_s, online_s, frames, ours_s, scipy_s, diff, same_nan = [], [], [], [], [], [], True
    rng = np.random.default_rng(0)
    for i, log_id in enumerate(data.log_ids):
        rows = np.nonzero(data.log_of_frame == i)[0]
        counts = np.diff(read.frame_offsets)[rows]
        pred = read.take(np.arange(read.frame_offsets[rows[0]], read.frame_offsets[rows[0]] + counts.sum()), counts)
        table = pairs.frames(log_id, ["timestamp_ns", "city_SE3_ego", "prior", "cameras"])
        poses = table["city_SE3_ego"].combine_chunks().flatten().to_numpy().reshape(-1, 4, 4)
        prior = frame_elements_from_lists(table["prior"], data.num_points, log_id, truth=True)
        ids, timestamps = element_ids(table["prior"], log_id), table["timestamp_ns"].to_numpy()
        stale = schema.map_elements_from_table(pairs.map_table(log_id))
        rigs = Rigs.from_records(table["cameras"].to_pylist())
        start = time.perf_counter()
        fuse_log(log_id, timestamps, poses, prior, ids, pred, stale, fov, FusionConfig(), rigs)
        fused_s.append(time.perf_counter() - start)
        start = time.perf_counter()
        online_frames(log_id, timestamps, poses, prior, ids, pred, stale, fov, FusionConfig(), rigs, min_length)
        online_s.append(time.perf_counter() - start)
        frames.append(len(timestamps))
        lanes = stale.take(np.nonzero(stale.kind == LANE)[0])
        points = np.unique(np.concatenate([lanes.left, lanes.right]), axis=0)
        xy = points[rng.integers(0, len(points), 300), :2] + rng.normal(scale=3.0, size=(300, 2))
        start = time.perf_counter()
        ours = road_surface(stale)(xy)
        ours_s.append(time.perf_counter() - start)
        start = time.perf_counter()
        theirs = LinearNDInterpolator(points[:, :2], points[:, 2])(xy)
        scipy_s.append(time.perf_counter() - start)
        same_nan &= bool(np.array_equal(np.isnan(ours), np.isnan(theirs)))
        diff.append(float(np.nanmax(np.abs(ours - theirs))) if np.isfinite(theirs).any() else 0.0)
    print(f"{date.today()}, {cpu_name()}, {len(data.log_ids)} logs of {args.pairs}, {sum(frames)} frames")
    print("| per log | mean s | max s |")
    print("|---|---|---|")
    for name, values in (
        ("fusion of the whole log", fused_s),
        ("online update (one fusion per frame)", online_s),
        ("road surface, built and read at 300 points", ours_s),
        ("scipy LinearNDInterpolator, the same", scipy_s),
    ):
        print(f"| {name} | {np.mean(values):.3f} | {np.max(values):.3f} |")
    print(f"\nheights: largest difference {max(diff):.1e} m; the same points uncovered: {same_nan}")


if __name__ == "__main__":
    main()
