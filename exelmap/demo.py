"""`exelmap demo`: the pipeline on a generated town in AV2 layout, runnable on a laptop in minutes.

Stages so far: generate AV2-layout logs (`exelmap.synth.world`) → `prepare` → `synth propose` (crossing proposals,
used as if a reviewer had accepted them) → `synth` (one random crossing deletion per log plus the proposals as manual
insertions) → the pass-through baseline's predictions → `evaluate` (strategies (a)–(i)). Later stages (train, the
model's predictions, show) join this function as they land, so the demo always runs everything exelmap can do.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from exelmap.data.prepare import PrepareConfig, PrepareSummary, prepare
from exelmap.eval.baselines import write_passthrough
from exelmap.eval.evaluate import Report, evaluate
from exelmap.synth.pairs import SynthConfig, SynthSummary, synthesize
from exelmap.synth.propose import propose
from exelmap.synth.world import WorldConfig, generate_log


@dataclass
class DemoSummary:
    """Paths and results of a demo run."""

    logs_root: Path
    dataset: Path
    pairs: Path
    prepare: PrepareSummary
    synth: SynthSummary
    report: Report


def run_demo(
    out: Path, logs: int = 6, seed: int = 0, val_fraction: float = 1 / 3, progress: bool = True
) -> DemoSummary:
    """Generate `logs` towns (train/ and val/ split folders) and prepare them.

    Args:
        out: demo folder; gets `logs/` (AV2 layout), `dataset/` (prepared shards), `proposals.geojson` and
            `pairs/` (stale/current pairs with change labels), `baseline/` (pass-through predictions and report).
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
    prepared = prepare(logs_root, out / "dataset", PrepareConfig(), progress=progress)
    propose(out / "dataset", out / "proposals.geojson", per_log=1, seed=seed, progress=progress)
    pairs = synthesize(
        out / "dataset",
        out / "pairs",
        SynthConfig(seed=seed, deletions_per_log=1),
        edits=[out / "proposals.geojson"],
        progress=progress,
    )
    write_passthrough(out / "pairs", out / "baseline" / "predictions.parquet")
    report = evaluate(out / "pairs", out / "baseline" / "predictions.parquet", out / "baseline", progress=progress)
    return DemoSummary(
        logs_root=logs_root, dataset=out / "dataset", pairs=out / "pairs", prepare=prepared, synth=pairs, report=report
    )
