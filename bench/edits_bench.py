"""Benchmark GeoJSON edit validation: features/s against the number of features (it should stay flat).

Generated AV2-layout logs (no images) are prepared; `synth propose` writes valid, non-overlapping crossings for
each; `exelmap.synth.edits.read_edits` then validates the first N of them, for growing N.

    python bench/edits_bench.py [--logs 40] [--per-log 120] [--sizes 500 1000 2000 4000]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from datetime import date
from pathlib import Path
from time import perf_counter

from common import cpu_name  # bench/common.py (the script's folder is on sys.path)

from exelmap.data.dataset import PreparedDataset
from exelmap.data.prepare import prepare
from exelmap.synth.edits import read_edits
from exelmap.synth.propose import propose
from exelmap.world.town import WorldConfig, generate_log


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--logs", type=int, default=40)
    parser.add_argument("--per-log", type=int, default=120)
    parser.add_argument("--sizes", type=int, nargs="+", default=[500, 1000, 2000, 4000])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for seed in range(args.logs):
            generate_log(root / "logs", seed, WorldConfig(render=False))
        prepare(root / "logs", root / "ds", progress=False)
        propose(root / "ds", root / "all.geojson", per_log=args.per_log, progress=False)
        doc = json.loads((root / "all.geojson").read_text())
        total = len(doc["features"])
        dataset = PreparedDataset(root / "ds")
        print(f"# {date.today()} · {cpu_name()} · {args.logs} logs, {total} proposals")
        print("| features | seconds | features/s |")
        print("|---|---|---|")
        for n in [s for s in args.sizes if s <= total] or [total]:
            path = root / f"edits{n}.geojson"
            path.write_text(json.dumps({**doc, "features": doc["features"][:n]}))
            start = perf_counter()
            edits = read_edits([path], dataset)
            seconds = perf_counter() - start
            print(f"| {len(edits)} | {seconds:.2f} | {len(edits) / seconds:.0f} |")


if __name__ == "__main__":
    main()
