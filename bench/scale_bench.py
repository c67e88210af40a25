"""Benchmark scale: prepare and synth on 1, 10, 100 and 1000 generated logs, with 1 and 2 workers and with Ray.

Logs are generated without images (`exelmap demo --no-images` layout; 16 s, 20 Hz poses, 7-camera rig). Each run is
its own process, so its peak resident memory is its own. The cost should grow linearly with the number of logs and
the memory stay flat (work is per log; nothing accumulates but one summary line per log).

    python bench/scale_bench.py [--logs 1 10 100 1000] [--no-ray]
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from datetime import date
from pathlib import Path

from common import cpu_name, isolated  # bench/common.py (the script's folder is on sys.path)


def run(stage: str, root: str, out: str, workers: int, executor: str) -> dict:
    from exelmap.data.prepare import prepare
    from exelmap.synth.pairs import synthesize

    start = time.perf_counter()
    if stage == "prepare":
        summary = prepare(Path(root), Path(out), workers=workers, progress=False, executor=executor)
    else:
        summary = synthesize(Path(root), Path(out), workers=workers, progress=False, executor=executor)
    seconds = time.perf_counter() - start
    assert not summary.failed, summary.failed[0].reason
    frames = summary.total("frames")
    return {
        "stage": stage,
        "logs": len(summary.results),
        "workers": workers,
        "executor": executor,
        "seconds": round(seconds, 2),
        "frames": frames,
        "frames_per_s": round(frames / seconds),
        "peak_rss_MiB": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--logs", type=int, nargs="+", default=[1, 10, 100, 1000])
    parser.add_argument("--no-ray", action="store_true")
    args = parser.parse_args()
    from exelmap.world.town import WorldConfig, generate_log

    print(f"# scale benchmark, {date.today()}, {cpu_name()}")
    with tempfile.TemporaryDirectory() as tmp:
        logs_root = Path(tmp) / "logs"
        made = 0
        start = time.perf_counter()
        for n in sorted(args.logs):
            while made < n:
                generate_log(logs_root / f"n{n}", made, WorldConfig(render=False))
                made += 1
            # Each size gets its own folder holding its first n logs (links, no copies).
            folder = Path(tmp) / f"set{n}"
            folder.mkdir()
            for i, log in enumerate(sorted(p for d in logs_root.iterdir() for p in d.iterdir())):
                if i < n:
                    (folder / log.name).symlink_to(log)
        print(f"generated {made} logs in {time.perf_counter() - start:.0f} s")
        executors = [(1, "local"), (2, "local")] + ([] if args.no_ray else [(2, "ray")])
        for n in sorted(args.logs):
            for workers, executor in executors:
                out = Path(tmp) / f"ds{n}_{workers}_{executor}"
                print(json.dumps(isolated(run, "prepare", str(Path(tmp) / f"set{n}"), str(out), workers, executor)))
                pairs = Path(tmp) / f"pairs{n}_{workers}_{executor}"
                print(json.dumps(isolated(run, "synth", str(out), str(pairs), workers, executor)))


if __name__ == "__main__":
    main()
