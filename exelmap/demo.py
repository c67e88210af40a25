"""`exelmap demo`: the pipeline on a generated town in AV2 layout, runnable on a laptop in minutes.

Stages so far: generate AV2-layout logs (`exelmap.synth.world`) → `prepare`. Later stages (synth, train, predict,
evaluate, show) join this function as they land, so the demo always runs everything exelmap can do.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from exelmap.data.prepare import PrepareConfig, PrepareSummary, prepare
from exelmap.synth.world import WorldConfig, generate_log


@dataclass
class DemoSummary:
    """Paths and results of a demo run."""

    logs_root: Path
    dataset: Path
    prepare: PrepareSummary


def run_demo(
    out: Path, logs: int = 6, seed: int = 0, val_fraction: float = 1 / 3, progress: bool = True
) -> DemoSummary:
    """Generate `logs` towns (train/ and val/ split folders) and prepare them.

    Args:
        out: demo folder; gets `logs/` (AV2 layout) and `dataset/` (prepared shards).
        logs: number of generated logs.
        seed: seed of the whole demo; log i uses seed `seed * 100003 + i`.
        val_fraction: share of the logs written to `val/` (held out), at least one when `logs >= 2`.
        progress: show progress bars.
    """
    out = Path(out)
    logs_root = out / "logs"
    num_val = max(1, round(logs * val_fraction)) if logs >= 2 else 0
    for i in tqdm(range(logs), desc="generate", unit="log", disable=not progress):
        split = "val" if i >= logs - num_val else "train"
        generate_log(logs_root / split, seed * 100003 + i, WorldConfig())
    summary = prepare(logs_root, out / "dataset", PrepareConfig(), progress=progress)
    return DemoSummary(logs_root=logs_root, dataset=out / "dataset", prepare=summary)
