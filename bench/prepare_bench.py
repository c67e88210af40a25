"""Benchmark `prepare`: frames/s per core on the real AV2 fixture logs at 10 Hz, against a per-frame baseline.

The baseline is the straightforward converter: for every frame, av2's `get_nearby_lane_segments`, then per lane
its boundaries and centerline transformed to the ego frame, clipped to the box with shapely and resampled to 10
points with shapely's `interpolate` (no resegmentation, so it does less than `prepare`).

    python bench/prepare_bench.py [--fixtures ../shared/fixtures] [--rate 10] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
from datetime import date
from pathlib import Path
from time import perf_counter

import numpy as np
import shapely
from av2.geometry.interpolate import compute_midpoint_line
from av2.map.map_api import ArgoverseStaticMap
from common import cpu_name  # bench/common.py (the script's folder is on sys.path)

from exelmap.data.av2_map import read_log_map
from exelmap.data.fov import crop_to_fov
from exelmap.data.logs import find_logs
from exelmap.data.poses import read_poses, sample_timestamps
from exelmap.data.prepare import PrepareConfig, prepare_log
from exelmap.data.resegment import resegment


def baseline_frames_per_s(log_dir: Path, rate: float, fov: float = 25.0, max_frames: int = 60) -> float:
    """The per-frame loop: av2 nearby query + shapely clip + shapely resample, for each frame."""
    avm = ArgoverseStaticMap.from_map_dir(log_dir / "map")
    ts, poses = read_poses(log_dir)
    frames = np.searchsorted(ts, sample_timestamps(ts, rate))[:max_frames]
    box = shapely.box(-fov, -fov, fov, fov)
    start = perf_counter()
    for f in frames:
        city_SE3_ego = poses[f]
        rot, trans = city_SE3_ego[:3, :3], city_SE3_ego[:3, 3]
        for lane in avm.get_nearby_lane_segments(trans[:2], fov * np.sqrt(2)):
            left, right = lane.left_lane_boundary.xyz, lane.right_lane_boundary.xyz
            center, _ = compute_midpoint_line(left, right, num_interp_pts=10)
            for line in (left, right, center):
                ego = (line - trans) @ rot
                clipped = shapely.intersection(shapely.LineString(ego), box)
                if clipped.is_empty or clipped.length < 1.0:
                    continue
                parts = getattr(clipped, "geoms", [clipped])
                for part in parts:
                    [part.interpolate(d) for d in np.linspace(0, part.length, 10)]
        for pc in avm.get_scenario_ped_crossings():  # av2 has no nearby query for crossings
            if np.linalg.norm(pc.polygon[:, :2] - trans[:2], axis=1).min() > 2 * fov:
                continue
            for edge in (pc.edge1.xyz, pc.edge2.xyz):
                clipped = shapely.intersection(shapely.LineString((edge - trans) @ rot), box)
                if not clipped.is_empty:
                    [clipped.interpolate(d) for d in np.linspace(0, clipped.length, 10)]
    return len(frames) / (perf_counter() - start)


def stage_times(log_dir: Path, config: PrepareConfig) -> dict[str, float]:
    """Seconds per stage for one log (reading the map, resegmenting, poses, cropping all frames)."""
    out = {}
    t = perf_counter()
    log_map = read_log_map(log_dir)
    out["read map"] = perf_counter() - t
    t = perf_counter()
    elements = resegment(log_map.static_map)
    out["resegment"] = perf_counter() - t
    t = perf_counter()
    ts, poses = read_poses(log_dir)
    frame_poses = poses[np.searchsorted(ts, sample_timestamps(ts, config.rate_hz))]
    out["poses"] = perf_counter() - t
    t = perf_counter()
    crop_to_fov(elements, frame_poses, config.fov_x, config.fov_y, config.num_points, config.min_piece_length)
    out["crop all frames"] = perf_counter() - t
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    default = Path(os.environ.get("EXELMAP_FIXTURES", Path(__file__).resolve().parents[2] / "shared" / "fixtures"))
    parser.add_argument("--fixtures", type=Path, default=default)
    parser.add_argument("--rate", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    root = args.fixtures / "av2" / "sensor" / "val"
    logs = find_logs(root)
    config = PrepareConfig(rate_hz=args.rate)
    print(
        f"# prepare benchmark, {date.today()}, {cpu_name()}, 1 process, {len(logs)} real AV2 logs at {args.rate:g} Hz"
    )
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats + 1):  # the first run warms caches and imports
            start, frames = perf_counter(), 0
            for log in logs:
                result = prepare_log(log, root, Path(tmp), config, overwrite=True)
                assert result.status == "ok", result.reason
                frames += result.counts["frames"]
            runs.append(frames / (perf_counter() - start))
    runs = runs[1:]
    print(
        f"prepare end to end (read, resegment, crop, write parquet): {frames} frames, "
        f"median {statistics.median(runs):.0f} frames/s, best {max(runs):.0f}, worst {min(runs):.0f}"
    )

    stages = [stage_times(log.path, config) for log in logs for _ in range(args.repeats)]
    per_log = {k: statistics.median(s[k] for s in stages) * 1e3 for k in stages[0]}
    print("median per log (ms): " + ", ".join(f"{k} {v:.1f}" for k, v in per_log.items()))
    crop_fps = (frames / len(logs)) / (per_log["crop all frames"] / 1e3)
    print(f"per-frame stage alone (transform + clip + resample): {crop_fps:.0f} frames/s")

    base = [baseline_frames_per_s(log.path, args.rate) for log in logs]
    base_fps = statistics.mean(base)
    print(
        f"baseline per-frame loop (av2 nearby + shapely clip + resample): {base_fps:.1f} frames/s "
        f"({', '.join(f'{b:.1f}' for b in base)})"
    )
    print(
        f"speed-up end to end: {statistics.median(runs) / base_fps:.0f}x; per-frame stage: {crop_fps / base_fps:.0f}x"
    )


if __name__ == "__main__":
    main()
