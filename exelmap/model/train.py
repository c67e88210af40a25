"""`exelmap train` and `exelmap predict`.

Training: AdamW (lr 2e-4, backbone × 0.1, weight decay 0.01), gradient clipping at 35, linear warm-up then cosine
decay, bf16 autocast on GPU; seeded. The data order of epoch e is a permutation drawn from `(seed, e)` alone, so a
resumed run sees exactly the batches an uninterrupted one would. Checkpoints (`RUN/checkpoints/last.pt`, written
to a temporary name and renamed) hold the model, optimizer, scheduler, step, epoch, position in the epoch, every RNG
state and both configs; `resume` restores them all and drops `metrics.jsonl` lines written after the checkpoint,
so a run killed with SIGKILL and resumed ends with the same weights and loss curve. Checkpoints are loaded with
`torch.load(weights_only=True)`.

Distributed: `torchrun --nproc_per_node N -m exelmap train ...` (or across nodes with torchrun's rendezvous options)
runs one process per device: each takes every N-th sample of the epoch's permutation, DistributedDataParallel
averages the gradients, rank 0 logs, validates and writes checkpoints.
"""

from __future__ import annotations

import json
import math
import os
import random
import sys
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.optim.swa_utils import AveragedModel
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from exelmap import __version__
from exelmap.data.change import DETECTED, Change
from exelmap.data.outputs import check_output_folder, remove_own_temporaries, writer_lock
from exelmap.data.predictions import FrameElements, check_predictions_out, merge_frames, passthrough, write_predictions
from exelmap.errors import DataError, UsageError
from exelmap.model.config import ModelConfig
from exelmap.model.data import FrameDataset, Sample, collate
from exelmap.model.losses import total_loss
from exelmap.model.network import (
    ExelMap,
    build_model,
    full_precision,
    load_model,
    outputs_to_elements,
    read_checkpoint,
    reconfigured,
    save_model,
)

Scorer = Callable[[Path, Path, Path], dict[str, float | None]]
"""`(pairs, predictions.parquet, report folder) -> headline metrics`: how validation is scored
(`exelmap.eval.evaluate.validation_scores`)."""


@dataclass(frozen=True)
class TrainConfig:
    """Configuration of a training run (the model's is a `ModelConfig`).

    Args:
        epochs: passes over the data (or give `steps`, not both).
        steps: optimizer steps (or give `epochs`).
        batch_size: samples per step and process.
        lr: learning rate of everything but the backbone.
        backbone_lr_mult: the backbone's learning rate factor.
        weight_decay: AdamW weight decay.
        grad_clip: gradient norm clipping.
        warmup_steps: linear warm-up steps (capped at a tenth of the run).
        min_lr_ratio: the cosine decays to `lr · min_lr_ratio`.
        seed: seed of initialisation, data order and dropout.
        val_every: validate every this many steps (0: only at the end, when validation data is given).
        checkpoint_every: write `checkpoints/last.pt` every this many steps (and at the end).
        num_workers: DataLoader worker processes.
        bf16: bf16 autocast on CUDA (ignored on CPU).
        skip_missing: drop frames with missing images instead of failing.
        augment_drop: chance that each unchanged prior crossing of a training sample is dropped from its prior
            (an online insertion; `exelmap.model.augment`).
        augment_fake: chance that each fake candidate of a training sample (a crossing placed by the proposals'
            rule where there is no paint) is added to its prior (an online deletion).
        augment_undo: chance that each of the pairs' own changes is undone in a training sample.
        augment_flip: chance that each painted line (solid or dashed, every copy of it) of a training sample's
            prior is flipped to the other type (an online marking change).
        ema_decay: with a value in (0, 1), validation and `model.pt` use an exponential moving average of the
            weights (`torch.optim.swa_utils.AveragedModel`, buffers copied), its decay warmed up as
            `min(ema_decay, (1 + n) / (10 + n))` after n updates; the raw weights train unchanged. 0: off.
    """

    epochs: int | None = None
    steps: int | None = None
    batch_size: int = 1
    lr: float = 2e-4
    backbone_lr_mult: float = 0.1
    weight_decay: float = 0.01
    grad_clip: float = 35.0
    warmup_steps: int = 500
    min_lr_ratio: float = 1e-3
    seed: int = 0
    val_every: int = 0
    checkpoint_every: int = 50
    num_workers: int = 0
    bf16: bool = True
    skip_missing: bool = False
    augment_drop: float = 0.0
    augment_fake: float = 0.0
    augment_undo: float = 0.0
    augment_flip: float = 0.0
    ema_decay: float = 0.0

    def validate(self) -> None:
        """Raise `UsageError` for settings that cannot train: give exactly one of epochs and steps, counts >= 1,
        rates > 0, chances within [0, 1]."""
        if (self.epochs is None) == (self.steps is None):
            raise UsageError("give either --epochs or --steps, not both" if self.epochs else "give --epochs or --steps")
        positive = {"epochs": self.epochs, "steps": self.steps, "batch_size": self.batch_size}
        positive |= {"checkpoint_every": self.checkpoint_every}
        for name, value in positive.items():
            if value is not None and value < 1:
                raise UsageError(f"{name} must be at least 1, got {value}")
        for name, value in (("warmup_steps", self.warmup_steps), ("val_every", self.val_every)):
            if value < 0:
                raise UsageError(f"{name} must be >= 0, got {value}")
        if self.num_workers < 0:
            raise UsageError(f"num_workers must be >= 0, got {self.num_workers}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise UsageError(f"lr must be a positive number, got {self.lr}")
        for name in ("augment_drop", "augment_fake", "augment_undo", "augment_flip"):
            if not 0 <= getattr(self, name) <= 1:
                raise UsageError(f"{name} must be a chance within [0, 1], got {getattr(self, name)}")
        if not 0 <= self.ema_decay < 1:
            raise UsageError(f"ema_decay must be within [0, 1), got {self.ema_decay}")


TRAIN_PRESETS: dict[str, TrainConfig] = {
    "default": TrainConfig(),
    # The paper's schedule: 20 epochs, batch 8 (one GPU), AdamW 2e-4 with the backbone at x0.1, weight decay 0.01,
    # clipping at 35, 500 warm-up steps then cosine, bf16 on GPU.
    "paper": TrainConfig(epochs=20, batch_size=8),
}

RUN_NAMES = ("config.json", "metrics.jsonl", "checkpoints", "model.pt", "tensorboard", "validation")


@dataclass
class TrainResult:
    """What `train` did."""

    run: Path
    steps: int
    last_loss: float
    validation: dict[str, float | None]


def _world() -> tuple[int, int]:
    """`(rank, world size)`, initialising the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return rank, world


def _device() -> torch.device:
    if torch.cuda.is_available():
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device("cpu")


def epoch_order(n: int, seed: int, epoch: int, rank: int, world: int) -> list[int]:
    """This process's samples of epoch `epoch`: a permutation drawn from `(seed, epoch)`, every `world`-th."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    perm = torch.randperm(n, generator=g).tolist()
    perm = perm[: len(perm) - len(perm) % world] if world > 1 else perm
    return perm[rank::world]


def lr_factor(step: int, total: int, config: TrainConfig) -> float:
    """Linear warm-up to 1, then cosine decay to `min_lr_ratio`."""
    warmup = min(config.warmup_steps, max(1, total // 10))
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return config.min_lr_ratio + (1 - config.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def _rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), *np_state[2:]],
        "python": random.getstate(),
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if torch.cuda.is_available() and state["cuda"]:
        torch.cuda.set_rng_state_all(state["cuda"])
    name, key, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((name, key.numpy().astype(np.uint32), pos, has_gauss, gauss))
    random.setstate(_tuples(state["python"]))


def _tuples(x: Any) -> Any:
    return tuple(_tuples(v) for v in x) if isinstance(x, list | tuple) else x


def _seed(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _config_diff(a: ModelConfig, b: ModelConfig) -> list[str]:
    return [f.name for f in fields(ModelConfig) if getattr(a, f.name) != getattr(b, f.name)]


class _Log:
    """`metrics.jsonl` (and TensorBoard when installed), written by rank 0 only."""

    def __init__(self, run: Path, active: bool, keep_until: int | None) -> None:
        self.path = run / "metrics.jsonl"
        self.active = active
        self.tb = None
        if not active:
            return
        if keep_until is not None and self.path.exists():  # drop lines written after the resumed checkpoint
            lines = [ln for ln in self.path.read_text().splitlines() if ln and json.loads(ln)["step"] <= keep_until]
            self.path.write_text("".join(ln + "\n" for ln in lines))
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run / "tensorboard"))
        except ImportError:
            self.tb = None

    def write(self, record: dict[str, Any]) -> None:
        if not self.active:
            return
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        if self.tb is not None:
            for k, v in record.items():
                if isinstance(v, float | int) and k != "step":
                    self.tb.add_scalar(k, v, record["step"])


def configure_threads(threads: int = 0) -> int:
    """Set torch's CPU (intra-op) threads and return the number set.

    With 0, `OMP_NUM_THREADS` when it is set (torchrun sets 1 per process), else all cores this process may run
    on but one, and at least one. On 2 cores, one thread trains the tiny
    model 10 % slower than two on a quiet machine, but as fast beside another busy process, where two threads
    run 2.8 times slower (docs/benchmarks.md, `bench/threads_bench.py`).
    """
    if threads < 0:
        raise UsageError(f"threads must be >= 0, got {threads}")
    if threads == 0 and os.environ.get("OMP_NUM_THREADS"):
        return torch.get_num_threads()
    n = threads or max(1, len(os.sched_getaffinity(0)) - 1)
    torch.set_num_threads(n)
    return n


def train(
    pairs: Path,
    out: Path,
    model_config: ModelConfig,
    config: TrainConfig | None = None,
    image_root: Path | None = None,
    val_pairs: Path | None = None,
    scorer: Scorer | None = None,
    resume: bool = False,
    backbone_weights: Path | None = None,
    progress: bool = True,
    threads: int = 0,
) -> TrainResult:
    """Train the network on the frames of a `PAIRS` folder (see module docstring).

    The run folder `out` is checked (not an input, holding only a run's files) and locked for the whole run
    by rank 0, so two runs never write one folder.

    Args:
        pairs: training pairs (with camera images under `image_root`).
        out: the run folder: `config.json`, `metrics.jsonl`, `checkpoints/last.pt`, `model.pt`.
        model_config: the network (a preset, possibly with overrides).
        config: optimisation settings.
        image_root: where image paths are relative to (default: the prepared dataset's root).
        val_pairs: pairs to validate on, every `config.val_every` steps and at the end.
        scorer: scores the validation predictions (`exelmap.eval.evaluate.validation_scores`); needed with
            `val_pairs`. Passed in, so that the model package does not depend on the evaluation.
        resume: continue from `out/checkpoints/last.pt`.
        backbone_weights: a torchvision ResNet state dict for the backbone (fresh runs only).
        progress: show a progress bar.
        threads: CPU threads for torch (`configure_threads`; 0: all cores but one).

    Raises:
        UsageError: conflicting settings, a run folder that exists without `resume`, a checkpoint of another
            model config.
        DataError: missing images (without `skip_missing`), shards of another schema or config.
    """
    config = config or TrainConfig()
    config.validate()
    if val_pairs is not None and scorer is None:
        raise UsageError("validation pairs need a scorer (exelmap.eval.evaluate.validation_scores)")
    configure_threads(threads)
    if backbone_weights is not None and model_config.backbone == "tiny":
        raise UsageError("--backbone-weights: the tiny backbone has no torchvision weights (use a resnet preset)")
    rank, _ = _world()
    out = Path(out)
    if rank != 0:
        return _train(
            pairs, out, model_config, config, image_root, (val_pairs, scorer), resume, backbone_weights, progress
        )
    check_output_folder(out, None, RUN_NAMES, inputs=[pairs, val_pairs, image_root, backbone_weights])
    with writer_lock(out):
        remove_own_temporaries(out, ("", "checkpoints"))  # a checkpoint a killed run did not finish
        return _train(
            pairs, out, model_config, config, image_root, (val_pairs, scorer), resume, backbone_weights, progress
        )


def _open_run(
    out: Path, resume: bool, model_config: ModelConfig, config: TrainConfig, rank: int
) -> tuple[dict[str, Any] | None, TrainConfig]:
    """The checkpoint to resume from (None for a new run) and the training config it was made with."""
    last = out / "checkpoints" / "last.pt"
    if not resume and last.exists():
        raise UsageError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    checkpoint = read_checkpoint(last) if resume else None
    if checkpoint is None:
        return None, config
    saved = ModelConfig.from_dict(checkpoint["config"])
    if saved != model_config:
        raise UsageError(
            f"{last} was trained with another model config (differs in "
            f"{', '.join(_config_diff(saved, model_config))}); resume with the same preset and --set"
        )
    if rank == 0:
        tqdm.write(f"resuming {out} from step {checkpoint['step']} of {last}", file=sys.stderr)
    return checkpoint, TrainConfig(**{**checkpoint["train_config"], "num_workers": config.num_workers})


def _training_data(
    pairs: Path, model_config: ModelConfig, config: TrainConfig, image_root: Path | None, rank: int
) -> FrameDataset:
    """The training frames with the config's online prior changes; what the loader leaves out is reported."""
    dataset = FrameDataset(
        pairs,
        model_config,
        image_root,
        skip_missing=config.skip_missing,
        augment=(config.augment_drop, config.augment_fake, config.augment_undo, config.augment_flip),
        seed=config.seed,
    )
    if len(dataset) == 0:
        raise DataError("no frames to train on", path=pairs)
    if rank == 0:
        for note in dataset.notes():
            tqdm.write(f"warning: {note}", file=sys.stderr)
    return dataset


def _warn_random_backbone(model_config: ModelConfig) -> None:
    tqdm.write(
        f"warning: the {model_config.backbone} backbone starts from random weights, with its first stage and its "
        "BatchNorm frozen (as in LaneSegNet and the paper, which start from ImageNet weights): give a torchvision "
        f"{model_config.backbone} state dict with --backbone-weights",
        file=sys.stderr,
    )


def _optimizer(model: ExelMap, config: TrainConfig) -> torch.optim.AdamW:
    """AdamW with the backbone at `backbone_lr_mult` of the learning rate (as LaneSegNet)."""
    backbone = [p for p in model.backbone.parameters() if p.requires_grad] if model.backbone is not None else []
    others = [p for n, p in model.named_parameters() if p.requires_grad and not n.startswith("backbone.")]
    return torch.optim.AdamW(
        [{"params": backbone, "lr": config.lr * config.backbone_lr_mult}, {"params": others, "lr": config.lr}],
        weight_decay=config.weight_decay,
    )


def _write_run_config(out: Path, model_config: ModelConfig, config: TrainConfig, pairs: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "exelmap_version": __version__,
        "model": model_config.to_dict(),
        "train": asdict(config),
        "pairs": str(pairs),
    }
    (out / "config.json").write_text(json.dumps(doc, indent=2) + "\n")


@dataclass
class _State:
    """What a checkpoint holds besides the weights: where the run is."""

    step: int = 0
    epoch: int = 0
    position: int = 0  # batches of the current epoch done


def _save_checkpoint(
    path: Path,
    model: ExelMap,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    state: _State,
    config: TrainConfig,
    ema: AveragedModel | None,
) -> None:
    """`checkpoints/last.pt` with every rank's random state and the weights' average (collective: every rank
    calls it)."""
    rank, world = _world()
    states: list[Any] = [None] * world
    local = _rng_state()
    if world > 1:
        dist.all_gather_object(states, local)
    else:
        states = [local]
    if rank == 0:
        extra = {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), **asdict(state)}
        if ema is not None:
            extra["ema"] = ema.state_dict()
        save_model(path, model, {**extra, "rng": states, "train_config": asdict(config)})
    if world > 1:
        dist.barrier()


def _train(
    pairs: Path,
    out: Path,
    model_config: ModelConfig,
    config: TrainConfig,
    image_root: Path | None,
    validation_data: tuple[Path | None, Scorer | None],
    resume: bool,
    backbone_weights: Path | None,
    progress: bool,
) -> TrainResult:
    val_pairs, scorer = validation_data
    rank, world = _world()
    device = _device()
    out = Path(out)
    checkpoint, config = _open_run(out, resume, model_config, config, rank)
    _seed(config.seed)
    dataset = _training_data(pairs, model_config, config, image_root, rank)
    fresh = checkpoint is None
    if rank == 0 and fresh and backbone_weights is None and model_config.backbone != "tiny" and model_config.images:
        _warn_random_backbone(model_config)
    model = build_model(model_config, backbone_weights if fresh else None).to(device)
    optimizer = _optimizer(model, config)
    ema = _averaged(model, config.ema_decay) if config.ema_decay else None
    per_epoch = len(epoch_order(len(dataset), 0, 0, rank, world)) // config.batch_size
    if per_epoch == 0:
        raise UsageError(
            f"{pairs}: {len(dataset)} training samples for {world} process(es), fewer than batch_size "
            f"{config.batch_size} each"
        )
    total = config.steps if config.steps is not None else config.epochs * per_epoch
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, total, config))
    state = _State()
    if checkpoint is not None:
        model.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        scheduler.load_state_dict(checkpoint["scheduler"])
        state = _State(checkpoint["step"], checkpoint["epoch"], checkpoint["position"])
        if ema is not None:
            ema.load_state_dict(checkpoint["ema"])
        _set_rng_state(checkpoint["rng"][rank] if isinstance(checkpoint["rng"], list) else checkpoint["rng"])
    if rank == 0:
        _write_run_config(out, model_config, config, pairs)
    log = _Log(out, rank == 0, -1 if fresh else state.step)
    net: torch.nn.Module = DistributedDataParallel(model) if world > 1 else model
    autocast = device.type == "cuda" and config.bf16
    bar = tqdm(total=total, initial=state.step, desc="train", unit="step", disable=not progress or rank != 0)
    last_loss = float("nan")
    validation: dict[str, float | None] = {}
    used: ExelMap = ema.module if ema is not None else model  # validated and written as model.pt
    net.train()
    # One loader for the whole run (its workers start once), over batches of `(epoch, sample)` keys from where the
    # state stands; `plan` walks the same batches beside it to keep the state's epoch and position.
    plan = _Plan(len(dataset), config, state, rank, world)
    loader = DataLoader(
        _EpochSamples(dataset),
        batch_sampler=plan,
        collate_fn=collate,
        num_workers=config.num_workers,
        generator=torch.Generator().manual_seed(config.seed + state.epoch),
    )
    batches = zip(plan.positions(), loader, strict=True)
    for (epoch, position), (inputs, targets, _) in batches if state.step < total else ():  # () if resumed finished
        state.epoch, state.position = epoch, position
        inputs = inputs.to(device)
        targets = [_target_to(t, device) for t in targets]
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=autocast):
            outputs = net(inputs)
        loss, terms = total_loss([full_precision(o) for o in outputs], targets, model_config)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        scheduler.step()
        if ema is not None:
            ema.update_parameters(model)
        state.step += 1
        state.position += 1
        last_loss = float(loss.detach())
        lr = scheduler.get_last_lr()[1]
        log.write(
            {
                "step": state.step,
                "epoch": state.epoch,
                "lr": lr,
                "loss": last_loss,
                "grad_norm": float(grad_norm),
                **terms,
            }
        )
        bar.update()
        bar.set_postfix(loss=f"{last_loss:.3f}", **{k: f"{v:.2f}" for k, v in terms.items()})
        if state.step % config.checkpoint_every == 0 or state.step == total:
            _save_checkpoint(out / "checkpoints" / "last.pt", model, optimizer, scheduler, state, config, ema)
        due = (config.val_every and state.step % config.val_every == 0) or state.step == total
        if val_pairs is not None and rank == 0 and due:
            folder = out / "validation" / f"step_{state.step}"
            saved = _rng_state()  # validating draws from the generators (its DataLoader's seed): train on as if not
            validation = validate(used, val_pairs, folder, image_root, config.skip_missing, scorer)
            _set_rng_state(saved)
            log.write({"step": state.step, **{f"val/{k}": v for k, v in validation.items()}})
            net.train()
        if state.step >= total:
            break
    bar.close()
    if rank == 0:
        save_model(out / "model.pt", used, {"step": state.step, "ema_decay": config.ema_decay})
    if world > 1:
        dist.barrier()
    return TrainResult(run=out, steps=state.step, last_loss=last_loss, validation=validation)


def _averaged(model: ExelMap, decay: float) -> AveragedModel:
    """The exponential moving average of `model`'s parameters (`TrainConfig.ema_decay`)."""

    def average(averaged: torch.Tensor, current: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        d = torch.clamp((1 + n) / (10 + n), max=decay).to(averaged.dtype)
        return averaged * d + current * (1 - d)

    return AveragedModel(model, avg_fn=average)


def _batches(order: list[int], batch_size: int) -> list[list[int]]:
    return [order[i : i + batch_size] for i in range(0, len(order) - batch_size + 1, batch_size)]


class _Plan:
    """The training batches from `state`'s epoch and position on, epoch after epoch (`epoch_order`, full batches
    only): as `(epoch, sample)` keys (iterating: a DataLoader's batch sampler), or as `(epoch, position)`."""

    def __init__(self, n: int, config: TrainConfig, state: _State, rank: int, world: int) -> None:
        self.n, self.seed, self.batch_size = n, config.seed, config.batch_size
        self.epoch, self.position, self.rank, self.world = state.epoch, state.position, rank, world

    def _walk(self) -> Iterator[tuple[int, int, list[int]]]:
        epoch, position = self.epoch, self.position
        while True:
            batches = _batches(epoch_order(self.n, self.seed, epoch, self.rank, self.world), self.batch_size)
            for p in range(position, len(batches)):
                yield epoch, p, batches[p]
            epoch, position = epoch + 1, 0

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        return ([(epoch, i) for i in batch] for epoch, _, batch in self._walk())

    def positions(self) -> Iterator[tuple[int, int]]:
        return ((epoch, p) for epoch, p, _ in self._walk())


class _EpochSamples(Dataset):
    """A training dataset keyed by `(epoch, sample)`: each sample gets that epoch's online prior changes, so that
    one loader and its workers serve every epoch."""

    def __init__(self, dataset: FrameDataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]) -> Sample:
        self.dataset.epoch, i = key
        return self.dataset[i]


def _target_to(t: Any, device: torch.device) -> Any:
    return type(t)(**{k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in t.__dict__.items()})


def predict_elements(
    model: ExelMap, dataset: FrameDataset, batch_size: int = 1, progress: bool = False
) -> Iterator[tuple[list[tuple[str, int]], FrameElements]]:
    """Run the model over a dataset: per batch, the frame keys and the predicted elements, each frame's followed
    by the prior elements the network did not see (beyond `max_prior_elements`), passed through unchanged."""
    device = next(model.parameters()).device
    model.eval()
    loader = DataLoader(dataset, batch_size=batch_size, collate_fn=collate)
    autocast = device.type == "cuda"
    done = 0
    with torch.no_grad():
        for inputs, _, keys in tqdm(loader, desc="predict", unit="batch", disable=not progress):
            batch = inputs.to(device)
            with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=autocast):
                outputs = model(batch)
            unseen = passthrough(dataset.left_out_prior(list(range(done, done + len(keys)))))
            done += len(keys)
            last = full_precision(outputs[-1])
            elements = outputs_to_elements(last, model.config, batch.prior_kind, batch.prior_mask)
            yield keys, merge_frames(elements, unseen)


def predict(
    checkpoint: Path,
    pairs: Path,
    out: Path,
    image_root: Path | None = None,
    batch_size: int = 1,
    skip_missing: bool = False,
    progress: bool = True,
    threads: int = 0,
    images_from: str = "frame",
    flag_thresholds: dict[Change, float] | None = None,
    refine_passes: int | None = None,
) -> int:
    """`exelmap predict`: write the model's predictions for every frame of `pairs`; returns frames predicted.

    Frames dropped for missing images (with `skip_missing`) get no row: evaluate reports them. `images_from`
    "other_log" is a control: each frame gets the cameras of the frame at its place in the next log
    (`FrameDataset`). Without retraining, `flag_thresholds` replaces the checkpoint's `ModelConfig.flag_threshold`
    of the changes it names (the head probability from which each is flagged), and `refine_passes` its
    `edge_refine_passes` (the checkpoint must have an edge refiner). The file's metadata records the checkpoint,
    the thresholds and the refinement passes used (0: no refiner).
    """
    if batch_size < 1:
        raise UsageError(f"--batch-size must be at least 1, got {batch_size}")
    check_predictions_out(out, [pairs])
    configure_threads(threads)
    model, _ = load_model(checkpoint)
    config = model.config
    if flag_thresholds:
        try:
            config = config.with_flag_thresholds(flag_thresholds)
        except ValueError as e:
            raise UsageError(f"--flag-threshold: {e}") from None
    if refine_passes is not None:
        if not config.edge_refine_points:
            raise UsageError(f"--refine-passes: {checkpoint} has no edge refiner (edge_refine_points 0)")
        config = replace(config, edge_refine_passes=refine_passes)
        try:
            config.validate()
        except ValueError as e:
            raise UsageError(f"--refine-passes: {e}") from None
    if config != model.config:
        model = reconfigured(model, config)
    model.to(_device())
    dataset = FrameDataset(pairs, model.config, image_root, skip_missing=skip_missing, images_from=images_from)
    for note in dataset.notes():
        tqdm.write(f"warning: {note}", file=sys.stderr)
    keys, parts = [], []
    for k, e in predict_elements(model, dataset, batch_size, progress):
        keys += k
        parts.append(e)
    elements = FrameElements.concatenate_frames(parts) if parts else None
    if elements is None:
        raise DataError("no frames to predict", path=pairs)
    thresholds = {c.noun: model.config.flag_threshold(c) for c in DETECTED}
    passes = config.edge_refine_passes if config.edge_refine_points else 0
    metadata = {
        "exelmap.checkpoint": str(checkpoint),
        "exelmap.flag_thresholds": json.dumps(thresholds),
        "exelmap.refine_passes": json.dumps(passes),
    }
    write_predictions(out, keys, elements, metadata, dataset.pairs.log_digests())
    return len(keys)


def validate(
    model: ExelMap, pairs: Path, out: Path, image_root: Path | None, skip_missing: bool, scorer: Scorer
) -> dict[str, float | None]:
    """Predict on `pairs` and score with `scorer`, its report in `out`."""
    dataset = FrameDataset(pairs, model.config, image_root, skip_missing=skip_missing)
    keys, parts = [], []
    for k, e in predict_elements(model, dataset):
        keys += k
        parts.append(e)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "predictions.parquet"
        write_predictions(path, keys, FrameElements.concatenate_frames(parts), log_digests=dataset.pairs.log_digests())
        return scorer(pairs, path, out)
