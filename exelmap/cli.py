"""The `exelmap` command line: parses options and calls one documented Python function per command."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from dataclasses import replace
from functools import wraps
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from exelmap.errors import DataError, UsageError, first_line

if TYPE_CHECKING:
    from exelmap.data.change import Change

app = typer.Typer(
    help="exelmap: explainable, element-based HD-map change detection and update (Argoverse 2 / TbV).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


ThreadsOption = Annotated[
    int, typer.Option(help="CPU threads for torch (0: all cores this process may use but one, at least 1).")
]


@app.callback()
def _root() -> None:
    """exelmap: explainable, element-based HD-map change detection and update (Argoverse 2 / TbV).

    Every command is a thin wrapper over a documented Python function; see `exelmap COMMAND --help`.
    """


def _handle_errors(command: Callable[..., Any]) -> Callable[..., Any]:
    """Turn exelmap errors into one line on stderr and an exit code (2 usage, 1 data), never a traceback."""

    @wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except UsageError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        except DataError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(1) from None
        except OSError as e:  # the filesystem refused (permissions, a full disk): not a bug, one line
            where = f"{e.filename}: " if e.filename else ""
            typer.echo(f"error: {where}{e.strerror or first_line(e)}", err=True)
            raise typer.Exit(1) from None

    return wrapper


@app.command()
@_handle_errors
def prepare(
    root: Annotated[
        Path,
        typer.Option(
            "--root",
            help="A log folder, a split folder of logs, or a dataset root "
            "holding train/ val/ test/ (AV2 sensor layout; TbV uses the same).",
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="Dataset folder to write: manifest.json, maps/, frames/.")],
    preset: Annotated[
        str, typer.Option(help="Config preset: exelmap (±25 m, 2 Hz) or lanesegnet (±51.2 × ±25.6 m).")
    ] = "exelmap",
    fov: Annotated[
        float | None,
        typer.Option(help="Half size of the square field of view, metres \\[default: the preset's, 25 for exelmap]."),
    ] = None,
    rate: Annotated[
        float | None, typer.Option(help="Frames per second sampled from each log \\[default: the preset's, 2].")
    ] = None,
    min_length: Annotated[
        float | None, typer.Option(help="Drop cropped pieces shorter than this, metres \\[default: the preset's, 1].")
    ] = None,
    on_bad_element: Annotated[
        str | None,
        typer.Option(
            help="fail: a bad lane or crossing fails its log; drop: drop the element and record a warning "
            "\\[default: the preset's, fail]."
        ),
    ] = None,
    workers: Annotated[int, typer.Option(help="Processes working on logs in parallel.")] = 1,
    executor: Annotated[
        str, typer.Option(help="local (processes here) or ray (one Ray task per log; needs exelmap\\[ray]).")
    ] = "local",
    ray_address: Annotated[str | None, typer.Option(help="Ray cluster to join (default: a local instance).")] = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Convert every log again; replaces a dataset of another config.")
    ] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
) -> None:
    """Convert AV2/TbV logs into per-frame lane-segment shards (lanes and crossings, ego frame, cropped)."""
    from exelmap.data.prepare import PRESETS, format_summary
    from exelmap.data.prepare import prepare as run

    if preset not in PRESETS:
        raise UsageError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    config = PRESETS[preset]
    overrides: dict[str, Any] = {"rate_hz": rate, "min_piece_length": min_length, "on_bad_element": on_bad_element}
    if fov is not None:
        overrides |= {"fov_x": fov, "fov_y": fov}
    config = replace(config, **{k: v for k, v in overrides.items() if v is not None})
    summary = run(
        root,
        out,
        config,
        workers=workers,
        overwrite=overwrite,
        progress=not quiet,
        executor=executor,
        ray_address=ray_address,
    )
    typer.echo(format_summary(summary))
    if summary.failed:
        raise typer.Exit(1)


synth_app = typer.Typer(
    help="Make stale/current map pairs with element-level change labels; subcommands propose and tbv.",
    no_args_is_help=False,
    invoke_without_command=True,
)
app.add_typer(synth_app, name="synth")


@synth_app.callback()
@_handle_errors
def synth(
    ctx: typer.Context,
    data: Annotated[Path | None, typer.Option(help="A prepared dataset (the output of `exelmap prepare`).")] = None,
    out: Annotated[Path | None, typer.Option(help="PAIRS folder to write.")] = None,
    delete_rate: Annotated[
        float | None, typer.Option(help="Delete each visible crossing with this probability.")
    ] = None,
    deletions_per_log: Annotated[
        int | None,
        typer.Option(help="Delete this many visible crossings per log (default 1 unless --delete-rate is given)."),
    ] = None,
    flips_per_log: Annotated[
        int,
        typer.Option(
            help="Flip this many visible painted lane boundaries per log, solid <-> dashed (marking changes)."
        ),
    ] = 0,
    edits: Annotated[
        list[Path] | None,
        typer.Option(help="GeoJSON file of manual crossing insertions and boundary retypes (repeatable)."),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the random changes (same seed, same bytes).")] = 0,
    workers: Annotated[int, typer.Option(help="Processes working on logs in parallel.")] = 1,
    executor: Annotated[str, typer.Option(help="local or ray (one Ray task per log).")] = "local",
    ray_address: Annotated[str | None, typer.Option(help="Ray cluster to join (default: a local instance).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
) -> None:
    """Make stale/current pairs: random crossing deletions (insertions to detect), boundary flips and GeoJSON
    edits: crossing insertions (deletions to detect), boundary retypes (marking changes). Subcommands: `propose`
    (candidate edits), `tbv` (the real TbV changes)."""
    if ctx.invoked_subcommand is not None:
        return
    from exelmap.synth.pairs import SynthConfig, format_summary, synthesize

    if data is None or out is None:
        raise UsageError("synth needs --data and --out (or a subcommand: propose, tbv)")
    if delete_rate is not None and deletions_per_log is not None:
        raise UsageError("give --delete-rate or --deletions-per-log, not both")
    if delete_rate is None and deletions_per_log is None:
        deletions_per_log = SynthConfig().deletions_per_log
    config = SynthConfig(
        seed=seed, delete_rate=delete_rate, deletions_per_log=deletions_per_log, flips_per_log=flips_per_log
    )
    summary = synthesize(
        data,
        out,
        config,
        edits=edits or [],
        workers=workers,
        progress=not quiet,
        executor=executor,
        ray_address=ray_address,
    )
    typer.echo(format_summary(summary))
    if summary.failed:
        raise typer.Exit(1)


@synth_app.command("propose")
@_handle_errors
def synth_propose(
    data: Annotated[Path, typer.Option(help="A prepared dataset.")],
    out: Annotated[Path, typer.Option(help="GeoJSON file to write (WGS84).")],
    per_log: Annotated[int, typer.Option(help="Proposals per log.")] = 3,
    seed: Annotated[int, typer.Option(help="Seed (same seed, same proposals).")] = 0,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
) -> None:
    """Propose crossing insertions for human review: edit them in a GIS, then pass the file to `synth --edits`."""
    from exelmap.synth.propose import propose

    proposals = propose(data, out, per_log=per_log, seed=seed, progress=not quiet)
    typer.echo(f"{len(proposals)} proposals in {len({p.log_id for p in proposals})} logs written to {out}")


@synth_app.command("tbv")
@_handle_errors
def synth_tbv(
    data: Annotated[Path, typer.Option(help="A prepared dataset of TbV logs.")],
    annotations: Annotated[Path, typer.Option(help="TbV labels, e.g. tbv_val_split_annotations.json.")],
    out: Annotated[Path, typer.Option(help="PAIRS folder to write.")],
    workers: Annotated[int, typer.Option(help="Processes working on logs in parallel.")] = 1,
    no_change_logs: Annotated[
        str,
        typer.Option(
            help="Annotated logs without any change, written as negatives: all (TbV val: 6), summer2020 (4 of them, "
            "a guess at the paper's four), none."
        ),
    ] = "all",
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
) -> None:
    """Build the real-change evaluation set from TbV's labelled crosswalk insertions and deletions, and the
    annotated logs without any change."""
    from exelmap.synth.pairs import format_summary, synthesize_tbv

    summary = synthesize_tbv(data, annotations, out, workers=workers, progress=not quiet, no_change_logs=no_change_logs)
    typer.echo(format_summary(summary))
    if summary.failed:
        raise typer.Exit(1)


def _model_config(preset: str, overrides: list[str] | None) -> Any:
    """A model preset with `KEY=VALUE` overrides (values parsed as JSON where they parse)."""
    from exelmap.model.config import PRESETS, ModelConfig

    if preset not in PRESETS:
        raise UsageError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    values: dict[str, Any] = {}
    for item in overrides or []:
        key, sep, raw = item.partition("=")
        if not sep:
            raise UsageError(f"--set {item!r}: expected KEY=VALUE")
        try:
            values[key] = json.loads(raw)
        except json.JSONDecodeError:
            values[key] = raw
    try:
        config = ModelConfig.from_dict({**PRESETS[preset].to_dict(), **values})
        config.validate()
    except (TypeError, ValueError) as e:
        raise UsageError(f"--set: {e}") from None
    return config


@app.command()
@_handle_errors
def train(
    data: Annotated[Path, typer.Option(help="Training PAIRS folder (frames with camera images).")],
    out: Annotated[Path, typer.Option(help="Run folder: config.json, metrics.jsonl, checkpoints/, model.pt.")],
    preset: Annotated[str, typer.Option(help="Model preset: tiny (CPU, demo) or paper.")] = "tiny",
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set", help="Override a model config field, KEY=VALUE (repeatable), e.g. --set prior_mode=none."
        ),
    ] = None,
    train_preset: Annotated[
        str,
        typer.Option(
            help="Training schedule: default, or paper (20 epochs, batch 8, AdamW 2e-4); the options below override it."
        ),
    ] = "default",
    epochs: Annotated[int | None, typer.Option(help="Passes over the data \\[default: the schedule's].")] = None,
    steps: Annotated[int | None, typer.Option(help="Optimizer steps (instead of --epochs).")] = None,
    batch_size: Annotated[
        int | None, typer.Option(help="Samples per step and process \\[default: the schedule's, 1 or 8].")
    ] = None,
    lr: Annotated[
        float | None, typer.Option(help="Learning rate, the backbone gets x0.1 \\[default: the schedule's, 2e-4].")
    ] = None,
    warmup_steps: Annotated[
        int | None, typer.Option(help="Warm-up steps, at most a tenth of the run \\[default: the schedule's, 500].")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of initialisation, data order and dropout.")] = 0,
    val: Annotated[Path | None, typer.Option(help="PAIRS folder to validate on with the evaluate metrics.")] = None,
    val_every: Annotated[int, typer.Option(help="Validate every N steps (0: at the end).")] = 0,
    checkpoint_every: Annotated[int, typer.Option(help="Write checkpoints/last.pt every N steps.")] = 50,
    image_root: Annotated[
        Path | None, typer.Option(help="Folder image paths are relative to (default: the prepared dataset's root).")
    ] = None,
    backbone_weights: Annotated[
        Path | None, typer.Option(help="torchvision ResNet state dict for the backbone.")
    ] = None,
    workers: Annotated[int, typer.Option(help="DataLoader worker processes.")] = 0,
    skip_missing: Annotated[bool, typer.Option("--skip-missing", help="Drop frames whose images are missing.")] = False,
    augment_drop: Annotated[
        float, typer.Option(help="Chance that each unchanged prior crossing is dropped (online insertion).")
    ] = 0.0,
    augment_fake: Annotated[
        float, typer.Option(help="Chance that each fake crossing candidate is added to the prior (online deletion).")
    ] = 0.0,
    augment_undo: Annotated[
        float, typer.Option(help="Chance that each of the pairs' own changes is undone in a training sample.")
    ] = 0.0,
    augment_flip: Annotated[
        float,
        typer.Option(
            help="Chance that each painted line of the prior is flipped solid <-> dashed (online marking change)."
        ),
    ] = 0.0,
    ema_decay: Annotated[
        float,
        typer.Option(
            help="Validate and write model.pt with an exponential moving average of the weights of this decay "
            "(e.g. 0.999); 0: the raw weights."
        ),
    ] = 0.0,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue the run in --out from its last checkpoint.")
    ] = False,
    threads: ThreadsOption = 0,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
) -> None:
    """Train the ExelMap network on stale/current pairs (multi-GPU: torchrun --nproc_per_node N -m exelmap train)."""
    from exelmap.eval.evaluate import validation_scores
    from exelmap.model.train import TRAIN_PRESETS
    from exelmap.model.train import train as run

    if train_preset not in TRAIN_PRESETS:
        raise UsageError(f"unknown training schedule {train_preset!r}; choose from {', '.join(TRAIN_PRESETS)}")
    given = {"batch_size": batch_size, "lr": lr, "warmup_steps": warmup_steps}
    schedule = replace(TRAIN_PRESETS[train_preset], **{k: v for k, v in given.items() if v is not None})
    if steps is not None and epochs is None:  # --steps replaces the schedule's epochs
        schedule = replace(schedule, epochs=None)
    config = replace(
        schedule,
        epochs=epochs if epochs is not None else schedule.epochs,
        steps=steps,
        seed=seed,
        val_every=val_every,
        checkpoint_every=checkpoint_every,
        num_workers=workers,
        skip_missing=skip_missing,
        augment_drop=augment_drop,
        augment_fake=augment_fake,
        augment_undo=augment_undo,
        augment_flip=augment_flip,
        ema_decay=ema_decay,
    )
    result = run(
        data,
        out,
        _model_config(preset, set_),
        config,
        image_root=image_root,
        val_pairs=val,
        scorer=validation_scores if val is not None else None,
        resume=resume,
        backbone_weights=backbone_weights,
        progress=not quiet,
        threads=threads,
    )
    if int(os.environ.get("RANK", "0")) == 0:
        typer.echo(
            f"{result.steps} steps, last loss {result.last_loss:.4f}; model written to {result.run / 'model.pt'}"
        )
        for k, v in result.validation.items():
            typer.echo(f"val {k}: {'–' if v is None else f'{v:.3f}'}")


def _flag_thresholds(values: list[str]) -> dict[Change, float]:
    """`--flag-threshold CHANGE=T` values → thresholds by detected change; `UsageError` for a malformed one."""
    from exelmap.data.change import DETECTED, Change

    thresholds: dict[Change, float] = {}
    for value in values:
        noun, _, number = value.partition("=")
        try:
            change = Change.from_noun(noun.strip())
            if change not in DETECTED:
                raise ValueError(f"{noun!r} is not a detected change")
            threshold = float(number)  # no "=": float("") fails here
        except ValueError as e:
            raise UsageError(f"--flag-threshold {value!r}: give CHANGE=T, e.g. insertion=0.4 ({e})") from None
        if change in thresholds:
            raise UsageError(f"--flag-threshold {value!r}: give CHANGE=T once per change, e.g. insertion=0.4")
        thresholds[change] = threshold
    return thresholds


@app.command()
@_handle_errors
def predict(
    data: Annotated[Path, typer.Option(help="PAIRS folder (the output of `exelmap synth`).")],
    out: Annotated[Path, typer.Option(help="predictions.parquet to write.")],
    checkpoint: Annotated[Path | None, typer.Option(help="A model.pt or checkpoint of `exelmap train`.")] = None,
    baseline: Annotated[
        str | None, typer.Option(help="passthrough: the stale prior as the prediction, no change flagged.")
    ] = None,
    image_root: Annotated[Path | None, typer.Option(help="Folder image paths are relative to.")] = None,
    batch_size: Annotated[int, typer.Option(help="Frames per batch.")] = 1,
    skip_missing: Annotated[
        bool, typer.Option("--skip-missing", help="Skip frames whose images are missing (counted).")
    ] = False,
    threads: ThreadsOption = 0,
    images_from: Annotated[
        str,
        typer.Option(
            help="frame, or other-log: a control that gives each frame the cameras of the frame at its place in "
            "the next log."
        ),
    ] = "frame",
    flag_threshold: Annotated[
        list[str] | None,
        typer.Option(
            help="CHANGE=T (repeatable; insertion, deletion or marking): flag that change where its head says T or "
            "more, instead of the checkpoint's threshold; no retraining."
        ),
    ] = None,
    refine_passes: Annotated[
        int | None,
        typer.Option(
            help="Run the checkpoint's edge refiner this many times, each pass from the last's geometry, instead "
            "of its edge_refine_passes; no retraining."
        ),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
) -> None:
    """Write predictions in the interchange format: a trained model's, or a baseline's."""
    if (checkpoint is None) == (baseline is None):
        raise UsageError("give either --checkpoint or --baseline passthrough")
    if flag_threshold and baseline is not None:
        raise UsageError("--flag-threshold needs --checkpoint: a baseline flags nothing")
    if refine_passes is not None and baseline is not None:
        raise UsageError("--refine-passes needs --checkpoint: a baseline refines nothing")
    if baseline is not None:
        from exelmap.eval.baselines import write_passthrough

        if baseline != "passthrough":
            raise UsageError(f"unknown baseline {baseline!r} (known: passthrough)")
        frames = write_passthrough(data, out)
        typer.echo(f"{frames} frames of pass-through predictions written to {out}")
        return
    from exelmap.model.train import predict as run

    frames = run(
        checkpoint,
        data,
        out,
        image_root=image_root,
        batch_size=batch_size,
        skip_missing=skip_missing,
        progress=not quiet,
        threads=threads,
        images_from=images_from.replace("-", "_"),
        flag_thresholds=_flag_thresholds(flag_threshold or []),
        refine_passes=refine_passes,
    )
    typer.echo(f"{frames} frames of predictions written to {out}")


@app.command("evaluate")
@_handle_errors
def evaluate_command(
    pairs: Annotated[Path, typer.Option(help="PAIRS folder with the change labels.")],
    pred: Annotated[Path, typer.Option(help="predictions.parquet (interchange format, docs/format.md).")],
    out: Annotated[Path, typer.Option(help="Folder for report.json and report.md.")],
    epsilon: Annotated[
        list[float] | None,
        typer.Option(help="Score thresholds of strategies (a)-(d) (repeatable; default 0.2 0.3 0.4)."),
    ] = None,
    theta: Annotated[
        list[float] | None, typer.Option(help="IoU thresholds of (e), (f) (repeatable; default 0.3 0.5 0.8).")
    ] = None,
    diff_prior: Annotated[
        bool,
        typer.Option(
            "--diff-prior",
            help="Derive change flags by matching prior-less predictions to the prior (post-hoc baseline).",
        ),
    ] = False,
    visible_only: Annotated[
        bool,
        typer.Option(
            "--visible-only",
            help="In (a)-(f), count a change only where a camera of the frame sees it (TbV's frustum test).",
        ),
    ] = False,
    update_dir: Annotated[
        Path | None,
        typer.Option(
            "--update", help="An `exelmap update` output of these predictions: adds the log-level events (j)."
        ),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
) -> None:
    """Score predictions with the paper's nine change-detection strategies (a)-(i)."""
    from exelmap.eval.evaluate import evaluate, format_report
    from exelmap.eval.strategies import EvalConfig

    config = EvalConfig(visible_only=visible_only)
    if epsilon:
        config = replace(config, epsilons=tuple(epsilon))
    if theta:
        config = replace(config, thetas=tuple(theta))
    report = evaluate(pairs, pred, out, config, diff_prior=diff_prior, progress=not quiet, update_dir=update_dir)
    typer.echo(format_report(report))
    typer.echo(f"\nreport written to {out / 'report.md'} and {out / 'report.json'}")


@app.command("update")
@_handle_errors
def update_command(
    pairs: Annotated[Path, typer.Option(help="PAIRS folder the predictions are for.")],
    pred: Annotated[Path, typer.Option(help="predictions.parquet (interchange format, docs/format.md).")],
    out: Annotated[
        Path,
        typer.Option(
            help="UPDATE_DIR to write: changes.geojson, maps/, logs/, update.json, update.md, and predictions.parquet "
            "(the updated map seen from every frame, for evaluate --pred)."
        ),
    ],
    min_frames: Annotated[int, typer.Option(help="Frames that must flag a change for it to be accepted.")] = 2,
    min_confidence: Annotated[
        float,
        typer.Option(
            help="Mean vote over the frames that see the element (weighed, see --weigh-by-view), needed to accept "
            "a change."
        ),
    ] = 0.5,
    weigh_by_view: Annotated[
        bool,
        typer.Option(
            help="Weigh each frame's vote by the element's area in its camera images, over the frame that sees it "
            "best; --no-weigh-by-view: every frame of evidence counts alike."
        ),
    ] = True,
    online: Annotated[
        bool,
        typer.Option(
            "--online",
            help="The updated map seen from each frame (predictions.parquet) is fused from that frame and the ones "
            "before it only, as the vehicle would know it then; the change report and maps still fuse the whole log.",
        ),
    ] = False,
    min_score: Annotated[float, typer.Option(help="Detections with a lower element score are ignored.")] = 0.3,
    assoc_overlap: Annotated[
        float, typer.Option(help="Overlap (intersection over the smaller polygon) that makes two detections one.")
    ] = 0.5,
    merge_overlap: Annotated[
        float,
        typer.Option(
            help="Overlap at which two parallel crossing hypotheses, each joined from its detections, are one."
        ),
    ] = 0.1,
    fragment_overlap: Annotated[
        float,
        typer.Option(
            help="Overlap at which two crossing hypotheses are one whatever their directions (pieces of one crossing "
            "drawn at another angle; a map's crossings overlap at their corners by less)."
        ),
    ] = 0.25,
    workers: Annotated[int, typer.Option(help="Processes working on logs in parallel.")] = 1,
    executor: Annotated[str, typer.Option(help="local or ray (one Ray task per log).")] = "local",
    ray_address: Annotated[str | None, typer.Option(help="Ray cluster to join (default: a local instance).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
) -> None:
    """Fuse frame-level predictions per log into map changes: a GeoJSON change report, updated AV2 maps, and the
    updated map cropped back into every frame."""
    from exelmap.update.fusion import FusionConfig
    from exelmap.update.update import format_summary, update

    config = FusionConfig(
        min_score=min_score,
        assoc_overlap=assoc_overlap,
        merge_overlap=merge_overlap,
        fragment_overlap=fragment_overlap,
        min_frames=min_frames,
        min_confidence=min_confidence,
        weigh_by_view=weigh_by_view,
        online=online,
    )
    summary = update(
        pairs, pred, out, config, workers=workers, progress=not quiet, executor=executor, ray_address=ray_address
    )
    typer.echo(format_summary(summary))
    if summary.failed:
        raise typer.Exit(1)


export_app = typer.Typer(help="Export exelmap data to other tools' formats.", no_args_is_help=True)
app.add_typer(export_app, name="export")


@export_app.command("openlanev2")
@_handle_errors
def export_openlanev2(
    pairs: Annotated[Path, typer.Option(help="PAIRS folder.")],
    out: Annotated[Path, typer.Option(help="Pickle to write: {'ground_truth': ..., 'predictions': ...}.")],
    pred: Annotated[Path | None, typer.Option(help="predictions.parquet to export too.")] = None,
) -> None:
    """Write the current map (and the predicted updated map) in the OpenLane-V2 devkit's dict format."""
    from exelmap.eval.export import export_openlanev2 as run

    frames = run(pairs, out, pred)
    typer.echo(f"{frames} frames exported to {out}")


@app.command()
@_handle_errors
def show(
    log: Annotated[str, typer.Option(help="The log to show.")],
    out: Annotated[Path, typer.Option(help="Folder for the PNGs.")],
    data: Annotated[Path | None, typer.Option(help="A synth PAIRS folder or a prepare DATASET.")] = None,
    frame: Annotated[
        list[int] | None, typer.Option(help="Frame index to show (repeatable) \\[default: 0, the first frame].")
    ] = None,
    all_frames: Annotated[bool, typer.Option("--all", help="Show every frame of the log.")] = False,
    pred: Annotated[Path | None, typer.Option(help="predictions.parquet to show beside the ground truth.")] = None,
    image_root: Annotated[Path | None, typer.Option(help="Folder camera image paths are relative to.")] = None,
    gif: Annotated[bool, typer.Option("--gif", help="Also write an animated GIF of the frames.")] = False,
    update_dir: Annotated[
        Path | None,
        typer.Option("--update", help="An `exelmap update` output: draw the log's fused changes (instead of --data)."),
    ] = None,
) -> None:
    """Draw the stale prior, the cameras, the change map and the updated map of frames, and a log overview; or,
    with --update, the log's fused changes over its stale map."""
    from exelmap.viz.show import show as run
    from exelmap.viz.show import show_update

    if update_dir is not None:
        if data is not None or frame or all_frames or pred is not None or gif:
            raise UsageError("--update draws the log overview of an update; give it with --log and --out only")
        typer.echo(str(show_update(update_dir, log, out)))
        return
    if data is None:
        raise UsageError("give --data (a PAIRS folder or a DATASET) or --update")
    if frame and all_frames:
        raise UsageError("give --frame or --all, not both")
    frames = None if all_frames else (frame or [0])
    for path in run(data, log, out, frames, pred, image_root, gif, progress=all_frames):
        typer.echo(str(path))


@app.command()
@_handle_errors
def demo(
    out: Annotated[
        Path, typer.Option(help="Demo folder: logs/, dataset/, pairs/, run/, predictions/, reports/, update/.")
    ] = Path("exelmap-demo"),
    logs: Annotated[
        int,
        typer.Option(
            help="Generated drives: a third to train on; 2/15 to validate on and the rest to test on, each "
            "with real changes and again as its unchanged twin."
        ),
    ] = 30,
    seed: Annotated[int, typer.Option(help="Seed of the whole demo (same seed, same output).")] = 0,
    steps: Annotated[
        int | None, typer.Option(help="Training steps of the tiny network \\[default: the demo's own, DEMO_TRAINING].")
    ] = None,
    flips_per_log: Annotated[
        int, typer.Option(help="Boundary-type changes (solid <-> dashed) per train log; 0: none.")
    ] = 0,
    no_train: Annotated[
        bool, typer.Option("--no-train", help="Stop after making the pairs (a scale generator).")
    ] = False,
    no_images: Annotated[
        bool, typer.Option("--no-images", help="Do not render camera images (implies --no-train).")
    ] = False,
    workers: Annotated[int, typer.Option(help="Processes for generating the logs, prepare and synth.")] = 2,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="Override a tiny model config field, KEY=VALUE, over the demo's own settings "
            "(exelmap.world.demo.DEMO_MODEL_OVERRIDES: the stale map's elements as decoder queries, two-stage "
            "query selection, the insertion head's weight, the change flags' thresholds); "
            "--set prior_mode=cross_attention for ExelMap's own.",
        ),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bars.")] = False,
) -> None:
    """Run the whole pipeline on generated towns in AV2 layout (no dataset download needed)."""
    from exelmap.data.prepare import format_summary as prepare_summary
    from exelmap.synth.pairs import format_summary as synth_summary
    from exelmap.world.demo import format_comparison, format_events, run_demo

    if logs < 1:
        raise UsageError(f"--logs must be at least 1, got {logs}")
    from exelmap.world.demo import DEMO_MODEL_OVERRIDES

    overrides = dict(DEMO_MODEL_OVERRIDES)
    if set_:
        base = _model_config("tiny", [f"{k}={json.dumps(v)}" for k, v in overrides.items()] + list(set_))
        tiny = _model_config("tiny", None)
        overrides = {k: v for k, v in base.to_dict().items() if v != tiny.to_dict()[k]}
    summary = run_demo(
        out,
        logs=logs,
        seed=seed,
        train_steps=steps,
        flips_per_log=flips_per_log,
        no_train=no_train,
        images=not no_images,
        workers=workers,
        progress=not quiet,
        model_overrides=overrides,
    )
    for split, s in summary.prepare.items():
        typer.echo(f"\nprepare {split}\n" + prepare_summary(s))
    for split, s in summary.synth.items():
        typer.echo(f"\nsynth {split}\n" + synth_summary(s))
    if summary.training is not None:
        typer.echo(
            f"\ntrained {summary.training.steps} steps, last loss {summary.training.last_loss:.3f}: "
            f"{out / 'run' / 'model.pt'}"
        )
    if summary.reports:
        typer.echo("\nchange detection on held-out logs: the trained model against the pass-through prior\n")
        typer.echo(format_comparison(summary.reports, summary.twins))
        typer.echo(f"\nfull reports: {out / 'reports'}/<set>/<predictions>/report.md")
    if summary.updates:
        typer.echo("\nmap update (`exelmap update`): log-level crossing changes against the real ones\n")
        typer.echo(format_events(summary.reports))
        typer.echo(
            f"\nchange reports and updated AV2 maps: {out / 'update'}/<set>/<predictions>/changes.geojson, update.md, "
            "maps/"
        )
    if summary.pictures:
        typer.echo("\npictures:\n" + "\n".join(str(p) for p in summary.pictures))
    if any(s.failed for s in (*summary.prepare.values(), *summary.synth.values())):
        raise typer.Exit(1)


def main() -> None:
    """Entry point that also works as `python -m exelmap`."""
    app(prog_name="exelmap")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
