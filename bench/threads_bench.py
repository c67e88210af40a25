"""Benchmark training speed against torch's thread count, on a quiet machine and beside another busy process.

Trains the tiny model for a fixed number of steps on a small generated demo world, in a fresh process per setting
(`exelmap train --threads N`), once alone and once while a competing process keeps one core busy; prints steps/s.

    python bench/threads_bench.py [--steps 60] [--threads 0 1 2]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

from common import cpu_name  # bench/common.py (the script's folder is on sys.path)

from exelmap.world.demo import run_demo

BUSY = "import time\nend = time.time() + 3600\nwhile time.time() < end:\n    pass\n"


def train_seconds(pairs: Path, run: Path, steps: int, threads: int) -> float:
    cmd = [sys.executable, "-m", "exelmap", "train", "--data", str(pairs), "--out", str(run), "--steps", str(steps)]
    cmd += ["--warmup-steps", "1", "--checkpoint-every", str(steps), "--threads", str(threads), "--quiet"]
    start = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--threads", type=int, nargs="+", default=[0, 1, 2])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        run_demo(root / "demo", logs=3, no_train=True, progress=False)
        pairs = root / "demo" / "pairs" / "train"
        train_seconds(pairs, root / "warm", 2, 0)  # imports and file caches
        print(f"# {date.today()} · {cpu_name()} · {os.cpu_count()} cores · {args.steps} steps of tiny, batch 1")
        print("| --threads | quiet steps/s | beside a busy process steps/s |")
        print("|---|---|---|")
        for threads in args.threads:
            quiet = train_seconds(pairs, root / f"q{threads}", args.steps, threads)
            busy = subprocess.Popen([sys.executable, "-c", BUSY])
            try:
                time.sleep(0.5)
                loaded = train_seconds(pairs, root / f"b{threads}", args.steps, threads)
            finally:
                busy.kill()
                busy.wait()
            label = f"{threads} (auto)" if threads == 0 else str(threads)
            print(f"| {label} | {args.steps / quiet:.2f} | {args.steps / loaded:.2f} |")


if __name__ == "__main__":
    main()
