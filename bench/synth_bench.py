"""Benchmark `synth`: frames/s per core on the real AV2 fixture logs prepared at 10 Hz.

Each run reads the prepared shards, chooses 2 random crossing deletions per log, applies 2 manual insertion edits per
log (proposals), crops the change map for every frame and writes the stale maps, the frames and changes.parquet.

    python bench/synth_bench.py [--fixtures ../shared/fixtures] [--rate 10] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
from datetime import date
from pathlib import Path
from time import perf_counter

from common import cpu_name  # bench/common.py (the script's folder is on sys.path)

from exelmap.data.prepare import PrepareConfig, prepare
from exelmap.synth.pairs import SynthConfig, synthesize
from exelmap.synth.propose import propose


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    default = Path(os.environ.get("EXELMAP_FIXTURES", Path(__file__).resolve().parents[2] / "shared" / "fixtures"))
    parser.add_argument("--fixtures", type=Path, default=default)
    parser.add_argument("--rate", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        prepare(args.fixtures / "av2" / "sensor" / "val", data, PrepareConfig(rate_hz=args.rate), progress=False)
        edits = Path(tmp) / "edits.geojson"
        propose(data, edits, per_log=2, progress=False)
        config = SynthConfig(seed=0, deletions_per_log=2)
        runs, frames = [], 0
        for i in range(args.repeats + 1):  # the first run warms caches and imports
            start = perf_counter()
            summary = synthesize(data, Path(tmp) / f"pairs{i}", config, edits=[edits], progress=False)
            runs.append(summary.total("frames") / (perf_counter() - start))
            frames = summary.total("frames")
        runs = runs[1:]
    print(f"# synth benchmark, {date.today()}, {cpu_name()}, 1 process, 3 real AV2 logs at {args.rate:g} Hz")
    print(
        f"synth end to end ({frames} frames, {summary.total('insertions')} insertions, "
        f"{summary.total('deletions')} deletions, edits validated each run): median {statistics.median(runs):.0f} "
        f"frames/s, best {max(runs):.0f}, worst {min(runs):.0f}"
    )


if __name__ == "__main__":
    main()
