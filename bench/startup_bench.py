"""Benchmark the whole `exelmap prepare` process, start-up included, on a split of 20 real logs at 10 Hz, against
the naive per-frame loop (av2 `get_nearby_lane_segments` + shapely clip + resample, `prepare_bench.py`) measured in
the same run.

The split is the real fixture logs linked under 20 names (every log converted as its own). Also printed: the
process's import time (`python -X importtime`), and per log the share of the map's JSON decoding with the
duplicate-key check.

    python bench/startup_bench.py [--fixtures ../shared/fixtures] [--logs 20] [--repeats 5] [--workers 1 2]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from datetime import date
from pathlib import Path
from time import perf_counter

from common import cpu_name
from prepare_bench import baseline_frames_per_s

from exelmap.data.av2_map import _unique_keys, find_map_file, read_log_map
from exelmap.data.logs import find_logs


def import_seconds(module: str) -> float:
    """Cumulative import time of `module` in a fresh interpreter."""
    done = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", f"import {module}"], capture_output=True, text=True
    )
    line = [row for row in done.stderr.splitlines() if row.rstrip().endswith(f"| {module}")][-1]
    return int(line.split("|")[1]) / 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    default = Path(os.environ.get("EXELMAP_FIXTURES", Path(__file__).resolve().parents[2] / "shared" / "fixtures"))
    parser.add_argument("--fixtures", type=Path, default=default)
    parser.add_argument("--logs", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    logs = find_logs(args.fixtures / "av2" / "sensor" / "val")
    print(f"# prepare start-up benchmark, {date.today()}, {cpu_name()}, {args.logs} logs at 10 Hz")
    with tempfile.TemporaryDirectory() as tmp:
        split = Path(tmp) / "split"
        split.mkdir()
        for i in range(args.logs):
            log = logs[i % len(logs)].path
            (split / f"{log.name[:28]}{i:08d}").symlink_to(log, target_is_directory=True)
        frames, whole = 0, {}
        for workers in args.workers:
            times = []
            for r in range(args.repeats + 1):  # the first run warms the file cache
                out = Path(tmp) / f"out_{workers}_{r}"
                command = [sys.executable, "-m", "exelmap", "prepare", "--root", str(split), "--out", str(out)]
                start = perf_counter()
                subprocess.run([*command, "--rate", "10", "--workers", str(workers), "--quiet"], check=True)
                times.append(perf_counter() - start)
                manifest = json.loads((out / "manifest.json").read_text())
                frames = sum(v["counts"]["frames"] for v in manifest["logs"].values())
            whole[workers] = statistics.median(times[1:])
            print(f"whole process, --workers {workers}: median {whole[workers]:.2f} s ({frames} frames)")
    base = statistics.mean(baseline_frames_per_s(log.path, 10.0) for log in logs)
    naive = frames / base
    print(f"naive per-frame loop: {base:.1f} frames/s, so {naive:.1f} s for the {frames} frames")
    for workers, seconds in whole.items():
        print(f"speed-up, whole process with --workers {workers}: {naive / seconds:.0f}x")
    print(f"import exelmap.data.prepare: {import_seconds('exelmap.data.prepare'):.2f} s")
    for log in logs:
        raw = find_map_file(log.path).read_bytes()
        start = perf_counter()
        for _ in range(20):
            json.loads(raw, object_pairs_hook=_unique_keys)
        decode = (perf_counter() - start) / 20
        start = perf_counter()
        for _ in range(20):
            read_log_map(log.path)
        total = (perf_counter() - start) / 20
        print(f"{log.path.name[:8]}: map JSON decode {1e3 * decode:.1f} ms of {1e3 * total:.1f} ms reading the map")


if __name__ == "__main__":
    main()
