"""`exelmap demo`: the whole pipeline on generated towns in AV2 layout, on a laptop in minutes.

1. generate logs with rendered camera images (`exelmap.world.town`, `exelmap.world.render`): `train/` logs whose
   map matches the painted world, and `val/` and `test/` logs where it does not (real changes, listed in the TbV
   label format), each beside its unchanged twin (the same drive and map, painted as mapped);
2. `prepare` each split;
3. `synth propose` (crossing proposals, accepted as if reviewed) and `synth` (random crossing deletions plus the
   proposals as manual insertions) for train; `synth tbv` for the val and test logs' real changes;
4. `train` the `tiny` network on train with online prior changes (`DEMO_TRAINING`), by default with the prior
   elements as decoder queries and two-stage query selection (`DEMO_MODEL_OVERRIDES`), and beside it, in a
   second process, the same network without its camera branch (`images=False`): the no-image control. The
   image model, the longest step, starts as soon as the train pairs exist, in a process of its own; steps 1–3 of
   val and test, the control's training and its predictions take the other core meanwhile;
5. `predict` on val and test with both, with the model given the cameras of another log (the image-swap
   control), and the pass-through baseline;
6. `evaluate` both against val's and test's labels, and score the twin pairs (`exelmap.world.twins`,
   `reports/<set>/<predictions>/twins.json`);
7. `update`: fuse the model's and the no-image control's frames per log (`update/<set>/<predictions>/`: the
   GeoJSON change report, the updated AV2 maps) and evaluate the updated maps seen from every frame, with their
   log-level change events (j) (`reports/<set>/<predictions>_fused/`);
8. `show` a few frames with changes (cameras, prior, change map and updated map, ground truth and prediction).

`no_train` stops after step 3 (a scale generator for benchmarking prepare and synth); `images=False` skips rendering.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from exelmap.data.logs import SPLITS
from exelmap.data.prepare import PrepareConfig, PrepareSummary, prepare
from exelmap.data.schema import write_json_atomic
from exelmap.errors import UsageError
from exelmap.eval.baselines import write_passthrough
from exelmap.eval.evaluate import Report, evaluate, pick, validation_scores
from exelmap.eval.events import EVENT_IOU
from exelmap.model.config import PRESETS, ModelConfig
from exelmap.model.train import TrainConfig, TrainResult, predict, train
from exelmap.parallel import die_with_parent
from exelmap.synth.pairs import SynthConfig, SynthSummary, synthesize, synthesize_tbv
from exelmap.synth.propose import propose
from exelmap.update.update import UpdateSummary, update
from exelmap.world.town import WorldConfig, generate_log
from exelmap.world.twins import PAIRED, twin_accuracy


@dataclass
class DemoSummary:
    """Paths and results of a demo run."""

    out: Path
    prepare: dict[str, PrepareSummary] = field(default_factory=dict)
    synth: dict[str, SynthSummary] = field(default_factory=dict)
    training: TrainResult | None = None
    control: TrainResult | None = None
    reports: dict[str, Report] = field(default_factory=dict)
    twins: dict[str, dict[str, dict]] = field(default_factory=dict)
    updates: dict[str, UpdateSummary] = field(default_factory=dict)
    pictures: list[Path] = field(default_factory=list)

    @property
    def pairs(self) -> Path:
        """The validation pairs (synthetic changes on held-out logs)."""
        return self.out / "pairs" / "val"


DEMO_MODEL_OVERRIDES: dict[str, object] = {
    "prior_mode": "queries",
    "num_queries": 40,
    "selected_queries": 10,
    "insert_pos_weight": 2.0,
    # Flag thresholds chosen on the val logs of five seeds (docs/benchmarks.md, "The insertion flag's threshold",
    # "The deletion flag's threshold"; `bench/flag_threshold_bench.py`).
    "insert_flag_threshold": 0.4,
    "delete_flag_threshold": 0.7,
}
DEMO_TRAINING = TrainConfig(
    steps=2000, batch_size=2, lr=1e-3, warmup_steps=100, augment_drop=0.2, augment_fake=0.1, augment_undo=0.5
)
DEMO_FLIP = 0.1  # `augment_flip` of the demo's training when its pairs hold marking changes (`flips_per_log`)


def split_sizes(logs: int) -> dict[str, int]:
    """Drives per split: a third for training, 2/15 held out for validation, the rest for testing. Each val and test
    drive is written twice, with real changes (one of each kind) and as its unchanged twin: on the default 30, 8 val
    logs with 8 changes and 32 test logs with 32."""
    if logs < 3:
        return {"train": 1, "val": logs - 1, "test": 0}
    train, val = max(1, round(logs / 3)), max(1, round(logs * 2 / 15))
    return {"train": train, "val": val, "test": logs - train - val}


def _checked_sizes(sizes: dict[str, int], no_train: bool) -> dict[str, int]:
    """`run_demo`'s `sizes`, refused unless it names the three splits with whole counts ≥ 0 and, to train, holds
    ≥ 1 train drive and ≥ 1 held-out one."""
    if set(sizes) != set(SPLITS) or any(type(n) is not int or n < 0 for n in sizes.values()):
        raise UsageError(f"demo sizes must give each of {', '.join(SPLITS)} a whole number of drives ≥ 0: {sizes}")
    if not no_train and (sizes["train"] < 1 or sizes["val"] + sizes["test"] < 1):
        raise UsageError(f"training the demo needs ≥ 1 train drive and ≥ 1 held-out drive: {sizes}")
    return {split: sizes[split] for split in SPLITS}


def format_comparison(reports: dict[str, Report], twins: dict[str, dict[str, dict]] | None = None) -> str:
    """Model against its controls and pass-through, per evaluation set: the headline rows of the report and, with
    `twins` (`exelmap.world.twins.twin_accuracy` by the same `"split/who"` keys), the paired accuracies on the
    matched logs (values in %, accuracies with their 95 % interval over logs)."""

    def pct(v: float | None) -> str:
        return "–" if v is None else f"{100 * v:.1f}"

    def acc(metrics: dict, key: str = "macc") -> str:
        if metrics.get(key) is None:
            return "–"
        ci = metrics.get(f"{key}_ci95")
        return pct(metrics[key]) + ("" if not ci else f" [{pct(ci[0])}, {pct(ci[1])}]")

    columns = {
        "(a) SF mAcc ε=0.3": lambda r: pick(r.rows, "a", "all", 0.3),
        "(c) insertion mAcc": lambda r: pick(r.rows, "c", "insertion", 0.3),
        "(c) deletion mAcc": lambda r: pick(r.rows, "c", "deletion", 0.3),
        "(c) marking mAcc": lambda r: pick(r.rows, "c", "marking", 0.3),
        "(b) MF mAcc": lambda r: pick(r.rows, "b", "all", 0.3),
        "(i) AP lane": lambda r: pick(r.rows, "i", obj="lane"),
        "(i) AP crossing": lambda r: pick(r.rows, "i", obj="ped_crossing"),
    }
    values = {name: {c: f(report) for c, f in columns.items()} for name, report in reports.items()}
    # A column undefined for every set (MF mAcc when every log has a change: no negative sequence) is left out.
    shown = [c for c in columns if any(v[c].get("macc", v[c].get("ap")) is not None for v in values.values())]
    lines = ["| set | predictions | " + " | ".join(shown) + " |", "|---|---|" + "---|" * len(shown)]
    twins = twins or {}
    paired = [c.noun for c in PAIRED if any(c.noun in t for t in twins.values())]
    lines[0] += "".join(f" twin pairs: {c} |" for c in paired)
    lines[1] += "---|" * len(paired)
    for name, v in values.items():
        split, who = name.split("/")
        cells = [acc(v[c]) if "macc" in v[c] else pct(v[c]["ap"]) for c in shown]
        cells += [acc(twins.get(name, {}).get(c, {}), "acc") for c in paired]
        lines.append(f"| {split} | {who} | " + " | ".join(cells) + " |")
    if len(shown) < len(columns):
        left_out = ", ".join(c for c in columns if c not in shown)
        lines.append(f"\n{left_out}: undefined on every set (no frame or log with that change, or none without one).")
    return "\n".join(lines)


def run_demo(
    out: Path,
    logs: int = 30,
    seed: int = 0,
    train_steps: int | None = None,
    changes_per_log: int = 1,
    flips_per_log: int = 0,
    no_train: bool = False,
    images: bool = True,
    workers: int = 1,
    progress: bool = True,
    model_overrides: dict[str, object] | None = None,
    sizes: dict[str, int] | None = None,
) -> DemoSummary:
    """Run the demo (see module docstring) into `out`.

    The two trainings run in spawned processes: from a script, call this under `if __name__ == "__main__":`
    (notebooks and `exelmap demo` need nothing).

    Args:
        out: demo folder: `logs/`, `dataset/`, `pairs/`, `run/`, `predictions/`, `reports/`, `update/`.
        logs: generated drives in all (`split_sizes`; each val and test drive is written twice, with its
            unchanged twin).
        seed: seed of everything; drive i uses seed `seed * 100003 + i`.
        train_steps: training steps of the `tiny` network (default `DEMO_TRAINING.steps`, of 2 samples each).
        changes_per_log: synthetic crossing changes of each kind per train log (random deletions, and
            proposals accepted as manual insertions); one of each leaves about a third of the frames unchanged.
        flips_per_log: boundary-type changes per train log (painted lines flipped solid ↔ dashed); with any,
            training flips lines online too (`augment_flip = DEMO_FLIP`).
        no_train: stop after the pairs are made.
        images: render camera images (training needs them).
        workers: processes for generating the logs, prepare and synth.
        progress: show progress bars.
        model_overrides: fields of the `tiny` model config to change (default `DEMO_MODEL_OVERRIDES`).
        sizes: drives per split (`{"train": ..., "val": ..., "test": ...}`) instead of `split_sizes(logs)`, e.g.
            a world of more training drives only, whose `pairs/train` another world's model trains on (with
            another `seed`, so that no drive repeats a held-out one: `bench/learning_bench.py --train-world`).
    """
    out = Path(out)
    summary = DemoSummary(out=out)
    sizes = split_sizes(logs) if sizes is None else _checked_sizes(sizes, no_train or not images)
    data = (seed, images, changes_per_log, flips_per_log)
    if no_train or not images:
        _make_data(out, summary, sizes, SPLITS, *data, workers, progress)
        return summary
    overrides = DEMO_MODEL_OVERRIDES if model_overrides is None else model_overrides
    model = replace(PRESETS["tiny"], **overrides)
    steps = DEMO_TRAINING.steps if train_steps is None else train_steps
    training = replace(
        DEMO_TRAINING,
        steps=steps,
        seed=seed,
        checkpoint_every=max(100, steps // 5),
        augment_flip=DEMO_FLIP if flips_per_log else 0.0,
    )
    _make_data(out, summary, sizes, ("train",), *data, workers, progress)
    train_pairs = out / "pairs" / "train"
    # The image model's training is the demo's longest step: it starts as soon as the train pairs exist and has a
    # core to itself; the other core makes the held-out sets, trains the no-image control and predicts with it.
    with _spawn_pool(2) as pool:
        image_run = pool.submit(train, train_pairs, out / RUNS["model"], model, training, progress=progress, threads=1)
        _make_data(out, summary, sizes, ("val", "test"), *data, max(1, workers - 1), progress=False)
        control = model.without_images()
        control_run = pool.submit(
            train, train_pairs, out / RUNS["no-image model"], control, training, progress=False, threads=1
        )
        splits = {
            split: _predictions(out, split, many_logs=count > 1)
            for split, count in sizes.items()
            if count and split != "train"
        }
        jobs = _prediction_jobs(out, splits)
        summary.control = control_run.result()
        for future in [_submit_prediction(pool, *job) for job in jobs["no-image model"]]:
            future.result()
        # While the image model trains: the prior's and the control's scores, and the control's update.
        early = [_score(out, split, preds, ("no-image model", "passthrough"), False) for split, preds in splits.items()]
        summary.training = image_run.result()
        futures = [_submit_prediction(pool, *job) for job in jobs["model"]]
        for future in tqdm(as_completed(futures), total=len(futures), desc="predict", unit="set", disable=not progress):
            future.result()
    late = [
        _score(out, split, preds, tuple(n for n in ("model", SWAPPED) if n in preds), progress)
        for split, preds in splits.items()
    ]
    reports, twins, updates = {}, {}, {}
    for r, t, u in [*early, *late]:
        reports, twins, updates = reports | r, twins | t, updates | u
    for split, preds in splits.items():  # the table's order: per set, the model, its controls, the prior, fused
        for key in (f"{split}/{name}" for name in [*PREDICTIONS, "model, fused", "no-image model, fused"]):
            if key in reports:
                summary.reports[key], summary.twins[key] = reports[key], twins[key]
            if key in updates:
                summary.updates[key] = updates[key]
        summary.pictures += _pictures(out / "pairs" / split, preds["model"], out / "pictures" / split)
    return summary


def _make_data(
    out: Path,
    summary: DemoSummary,
    sizes: dict[str, int],
    splits: tuple[str, ...],
    seed: int,
    images: bool,
    changes_per_log: int,
    flips_per_log: int,
    workers: int,
    progress: bool,
) -> None:
    """Steps 1–3 for `splits` of `sizes`: generate their logs, prepare them and make their pairs (into `summary`)."""
    mine = {split: count if split in splits else 0 for split, count in sizes.items()}
    _generate_logs(out / "logs", sizes, splits, seed, images, workers, progress)
    for split, count in mine.items():
        if count:
            summary.prepare[split] = prepare(
                out / "logs" / split, out / "dataset" / split, PrepareConfig(), workers=workers, progress=progress
            )
    summary.synth |= _make_pairs(out, mine, seed, changes_per_log, flips_per_log, workers, progress)


def _generate_logs(
    folder: Path,
    sizes: dict[str, int],
    splits: tuple[str, ...],
    seed: int,
    images: bool,
    workers: int,
    progress: bool,
) -> None:
    """The logs of `splits`: drive i of all of `sizes` uses seed `seed * 100003 + i`. The train logs' worlds match
    their maps; each val and test drive's world differs from its map (`WorldConfig.real_changes`), and it comes with
    its unchanged twin (`WorldConfig.twin`): both held-out splits are drawn alike, and a model that does not read
    the images ties on every pair (`exelmap.world.twins`)."""
    jobs, drive = [], 0
    for split, count in sizes.items():
        world = WorldConfig(render=images, real_changes=0 if split == "train" else 1)
        for _ in range(count):
            if split in splits:
                for config in (world,) if split == "train" else (world, replace(world, twin=True)):
                    jobs.append((folder / split, seed * 100003 + drive, config))
            drive += 1
    with tqdm(total=len(jobs), desc="generate", unit="log", disable=not progress) as bar:
        if workers <= 1:
            for job in jobs:
                generate_log(*job)
                bar.update()
            return
        with _spawn_pool(workers) as pool:
            for future in as_completed([pool.submit(generate_log, *job) for job in jobs]):
                future.result()
                bar.update()


def _make_pairs(
    out: Path,
    sizes: dict[str, int],
    seed: int,
    changes_per_log: int,
    flips_per_log: int,
    workers: int,
    progress: bool,
) -> dict[str, SynthSummary]:
    """Synthetic changes for train (accepted proposals, random deletions and flips); the val and test logs' real
    changes from their TbV-format labels."""
    done = {}
    if sizes["train"]:
        edits = out / "edits" / "train.geojson"
        propose(out / "dataset" / "train", edits, per_log=changes_per_log, seed=seed, progress=progress)
        done["train"] = synthesize(
            out / "dataset" / "train",
            out / "pairs" / "train",
            SynthConfig(seed=seed, deletions_per_log=changes_per_log, flips_per_log=flips_per_log),
            edits=[edits],
            workers=workers,
            progress=progress,
        )
    for split in ("val", "test"):
        if sizes[split]:
            labels = [json.loads(p.read_text()) for p in sorted((out / "logs" / split).glob("*/map_changes.json"))]
            annotations = out / "logs" / f"{split}_annotations.json"
            annotations.write_text(json.dumps(labels, indent=1))
            done[split] = synthesize_tbv(
                out / "dataset" / split, annotations, out / "pairs" / split, workers=workers, progress=progress
            )
    return done


def _predictions(out: Path, split: str, many_logs: bool) -> dict[str, Path]:
    """The predictions files of one split, by who made them (`PREDICTIONS`); the image-swap control needs another
    drive (`many_logs`)."""
    return {
        who: out / "predictions" / f"{split}_{slug}.parquet"
        for who, slug in PREDICTIONS.items()
        if many_logs or who != SWAPPED
    }


def _prediction_jobs(out: Path, splits: dict[str, dict[str, Path]]) -> dict[str, list[tuple[Path, Path, Path, str]]]:
    """`(checkpoint, pairs, predictions, images_from)` of every split's predictions by each network (`"model"`,
    its image-swap control included, and `"no-image model"`), test's first; the pass-through ones are written."""
    jobs: dict[str, list[tuple[Path, Path, Path, str]]] = {"model": [], "no-image model": []}
    for split in sorted(splits, key=lambda s: s != "test"):
        pairs = out / "pairs" / split
        write_passthrough(pairs, splits[split]["passthrough"])
        for who, path in splits[split].items():
            if who != "passthrough":
                network = "no-image model" if who == "no-image model" else "model"
                images_from = "other_log" if who == SWAPPED else "frame"
                jobs[network].append((out / RUNS[network] / "model.pt", pairs, path, images_from))
    return jobs


def _submit_prediction(
    pool: ProcessPoolExecutor, checkpoint: Path, pairs: Path, path: Path, images_from: str
) -> Future[int]:
    return pool.submit(
        predict, checkpoint, pairs, path, batch_size=4, progress=False, threads=1, images_from=images_from
    )


def _score(
    out: Path, split: str, preds: dict[str, Path], who: tuple[str, ...], progress: bool
) -> tuple[dict[str, Report], dict[str, dict[str, dict]], dict[str, UpdateSummary]]:
    """The predictions `who` of one split (`_predictions`) evaluated and scored on the twin pairs (`twins.json`
    beside each report); the networks' among them (`"model"`, `"no-image model"`) also fused per log
    (`update/<set>/<who>/`), their updated maps evaluated with their change events (j) and scored on the twins.
    By `"split/who"` (`"split/who, fused"`): the reports, the paired accuracies and the updates' summaries. The
    update runs in this process: a pool's start costs more than it saves on the demo's logs (test: 9.3 s with two
    workers, 6.9 s in one process)."""
    pairs = out / "pairs" / split
    reports, scored, updates = {}, {}, {}
    for name in who:
        reports[name] = evaluate(pairs, preds[name], out / "reports" / split / PREDICTIONS[name], progress=progress)
        scored[name] = preds[name]
        if name in ("model", "no-image model"):
            folder = out / "update" / split / PREDICTIONS[name]
            updates[f"{name}, fused"] = update(pairs, preds[name], folder, progress=progress)
            report_dir = out / "reports" / split / f"{PREDICTIONS[name]}_fused"
            fused = folder / "predictions.parquet"
            reports[f"{name}, fused"] = evaluate(pairs, fused, report_dir, progress=progress, update_dir=folder)
            scored[f"{name}, fused"] = fused
    twins = twin_accuracy(pairs, scored)
    for name, paired in twins.items():
        if name in preds:
            write_json_atomic(paired, out / "reports" / split / PREDICTIONS[name] / "twins.json")
    return (
        {f"{split}/{k}": v for k, v in reports.items()},
        {f"{split}/{k}": v for k, v in twins.items()},
        {f"{split}/{k}": v for k, v in updates.items()},
    )


def format_events(reports: dict[str, Report]) -> str:
    """The crossing change events (j) of the reports that have them (those evaluated with an `update_dir`), by the
    reports' `"split/who"` keys: per change, precision / recall in % and the counts of true and false positives and
    of missed events."""

    def cell(rows: list, change: str) -> str:
        m = pick(rows, "j", change, theta=EVENT_IOU, obj="ped_crossing")
        pct = ["–" if m[k] is None else f"{100 * m[k]:.0f}" for k in ("precision", "recall")]
        return f"{pct[0]} / {pct[1]} ({m['tp']}, {m['fp']}, {m['fn']})"

    lines = [
        "| set | predictions | (j) inserted crossings P / R (TP, FP, FN) | (j) deleted crossings P / R (TP, FP, FN) |",
        "|---|---|---|---|",
    ]
    for name, report in reports.items():
        if any(r.strategy == "j" for r in report.rows):
            split, who = name.split("/")
            lines.append(f"| {split} | {who} | {cell(report.rows, 'insertion')} | {cell(report.rows, 'deletion')} |")
    return "\n".join(lines)


RUNS = {"model": "run", "no-image model": "run_no_images"}
"""Run folder of the demo's model and of its no-image control."""
SWAPPED = "model, other log's images"
"""The image-swap control: the model given the cameras of another log."""
PREDICTIONS = {
    "model": "model",
    "no-image model": "no_image_model",
    SWAPPED: "model_other_log_images",
    "passthrough": "passthrough",
}
"""The predictions each evaluation set is scored on (and their file and report names): the model, its two
controls (one trained without images, one run on the cameras of another log), and the stale map passed through."""


def train_side_by_side(
    pairs: Path,
    out: Path,
    runs: dict[str, ModelConfig],
    training: TrainConfig,
    progress: bool,
    val_pairs: Path | None = None,
) -> list[TrainResult]:
    """Train each model config into `out / run` in its own process with one thread (two runs on two cores take as
    long as one); the first shows its progress. Returns the results in the order of `runs`."""
    with _spawn_pool(len(runs)) as pool:
        futures = [
            pool.submit(
                train,
                pairs,
                out / run,
                config,
                training,
                val_pairs=val_pairs,
                scorer=validation_scores if val_pairs is not None else None,
                progress=progress and i == 0,
                threads=1,
            )
            for i, (run, config) in enumerate(runs.items())
        ]
        return [f.result() for f in futures]


def _spawn_pool(workers: int) -> ProcessPoolExecutor:
    """A pool of `workers` spawned processes that die with this one."""
    context = multiprocessing.get_context("spawn")
    return ProcessPoolExecutor(workers, mp_context=context, initializer=die_with_parent, initargs=(os.getpid(),))


def _pictures(pairs: Path, predictions: Path, out: Path, count: int = 3) -> list[Path]:
    """Pictures of the first log's frames with changes (evenly spread), and its overview."""
    from exelmap.data.dataset import PairsDataset
    from exelmap.viz.show import show

    dataset = PairsDataset(pairs)
    log_id = dataset.log_ids()[0]
    table = dataset.frames(log_id, ["has_insertion", "has_deletion"])
    flags = zip(table["has_insertion"].to_pylist(), table["has_deletion"].to_pylist(), strict=True)
    changed = [i for i, (a, b) in enumerate(flags) if a or b]
    chosen = [changed[int(k)] for k in np.linspace(0, len(changed) - 1, min(count, len(changed)))] if changed else [0]
    return show(pairs, log_id, out, frames=sorted(set(chosen)), predictions=predictions)
