"""`exelmap evaluate`: score predictions against the change labels of a `PAIRS` folder, strategies (a)–(i).

Writes `report.json` (metric version, config, counts and one object per table row) and `report.md` (the table laid
out like the paper's Table 2), and returns the same rows.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from exelmap import __version__
from exelmap.data.change import ALL, CHANGE_TYPES, DETECTED
from exelmap.data.checks import read_json
from exelmap.data.dataset import PairsDataset, load_pairs
from exelmap.data.elements import KIND_NAMES
from exelmap.data.outputs import check_output_folder
from exelmap.data.predictions import read_predictions
from exelmap.data.schema import write_json_atomic, write_text_atomic
from exelmap.errors import DataError, UsageError
from exelmap.eval.baselines import diff_against_prior
from exelmap.eval.events import event_rows, truth_events
from exelmap.eval.strategies import EvalConfig, ReportRow, all_strategies, frame_has
from exelmap.eval.visibility import visible_elements
from exelmap.update.fusion import FusedChange
from exelmap.update.update import read_update_report

METRIC_VERSION = "1.1"  # 1.1: "all" ((a), (b), (e), (g)) counts marking changes too; rows for marking


REPORT_NAMES = ("report.json", "report.md")


def read_update(update_dir: Path, pairs: Path) -> list[FusedChange]:
    """Every change hypothesis of an `exelmap update` output, which must be of these pairs."""
    doc = read_update_report(Path(update_dir))
    if doc.get("pairs_config_hash") != PairsDataset(pairs).config_hash:
        raise UsageError(f"{update_dir} was made from other pairs than {pairs}")
    try:
        return [FusedChange.from_record(r) for entry in doc["logs"].values() for r in entry.get("changes", [])]
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(f"malformed change record: {e}", path=Path(update_dir) / "update.json") from None


def pick(
    rows: list[ReportRow],
    strategy: str,
    change: str | None = None,
    epsilon: float | None = None,
    theta: float | None = None,
    obj: str | None = None,
) -> dict[str, Any]:
    """The metrics of the one report row with these keys (`obj`: the row's `object`).

    Raises:
        KeyError: no row, or more than one, has them.
    """
    keys = {"strategy": strategy, "change": change, "epsilon": epsilon, "theta": theta, "object": obj}
    found = [r for r in rows if all(getattr(r, k) == v for k, v in keys.items())]
    if len(found) != 1:
        raise KeyError(f"{len(found)} report rows with {keys}")
    return found[0].metrics


@dataclass
class Report:
    """An evaluation: its rows (`strategy`, `modality`, `change`, `object`, `epsilon`, `theta`, `metrics`)."""

    rows: list[ReportRow]
    counts: dict[str, Any]
    config: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        return {
            "metric_version": METRIC_VERSION,
            "exelmap_version": __version__,
            "config": self.config,
            "counts": self.counts,
            "rows": [asdict(r) for r in self.rows],
        }


def read_report(path: Path) -> Report:
    """A `report.json` as written by `evaluate`, with typed rows.

    Raises:
        DataError: unreadable, or written with another metric version (its numbers are not comparable).
    """
    doc = read_json(path, "evaluation report")
    if not isinstance(doc, dict) or doc.get("metric_version") != METRIC_VERSION:
        found = doc.get("metric_version") if isinstance(doc, dict) else None
        raise DataError(f"metric version {found!r}, expected {METRIC_VERSION!r}: evaluate again", path=path)
    try:
        rows = [ReportRow(**r) for r in doc["rows"]]
    except (KeyError, TypeError) as e:
        raise DataError(f"not a report row: {e}", path=path, field="rows") from None
    return Report(rows=rows, counts=doc["counts"], config=doc["config"])


def evaluate(
    pairs: Path,
    predictions: Path,
    out: Path | None = None,
    config: EvalConfig | None = None,
    diff_prior: bool = False,
    progress: bool = True,
    update_dir: Path | None = None,
) -> Report:
    """Score `predictions.parquet` against the pairs' change labels with strategies (a)–(i).

    Args:
        pairs: a `synth` output folder.
        predictions: predictions in the interchange format (`exelmap.data.predictions`).
        out: folder for `report.json` and `report.md` (nothing written when None).
        config: thresholds ε and θ.
        diff_prior: first turn the (prior-less) predictions into a change map by matching them to the prior
            (`exelmap.eval.baselines.diff_against_prior`).
        progress: show progress.
        update_dir: an `exelmap update` output for these pairs: adds strategy (j), its log-level change events
            against the ground-truth events (`exelmap.eval.events`).

    Raises:
        DataError: unreadable or invalid predictions, or predictions for frames the pairs do not have.
    """
    config = config or EvalConfig()
    config.validate()
    if out is not None:
        check_output_folder(Path(out), None, REPORT_NAMES, inputs=[pairs, predictions, update_dir])
    data = load_pairs(pairs, progress, cameras=config.visible_only)
    read = read_predictions(predictions, data.frames, data.num_points, log_digests=data.log_digests)
    pred = diff_against_prior(read.elements, data.prior) if diff_prior else read.elements
    visible = visible_elements(data.target, data.cameras) if config.visible_only else None
    if visible is not None and not any(data.cameras):
        raise UsageError(f"{pairs}: --visible-only needs camera calibrations, and these frames have none")
    rows = all_strategies(data.target, pred, data.log_of_frame, config, visible)
    if update_dir is not None:
        rows += event_rows(
            read_update(Path(update_dir), pairs), truth_events(PairsDataset(pairs).changes().to_pylist())
        )
    counts = {
        "logs": len(data.log_ids),
        "frames": len(data.frames),
        "frames_without_predictions": len(read.missing),
        **{
            f"frames_with_{c.noun}": int(np.count_nonzero(frame_has(data.target, data.target.flagged(c))))
            for c in DETECTED
        },
        **{f"gt_{c.noun}s": int(data.target.flagged(c).sum()) for c in DETECTED},
        "predicted_elements": len(pred),
        **(
            {f"visible_{c.noun}s": int((data.target.flagged(c) & visible).sum()) for c in DETECTED}
            if visible is not None
            else {}
        ),
    }
    report = Report(
        rows=rows,
        counts=counts,
        config={
            **asdict(config),
            "diff_prior": diff_prior,
            "pairs": str(pairs),
            "predictions": str(predictions),
            "update": None if update_dir is None else str(update_dir),
        },
    )
    if out is not None:
        out = Path(out)
        write_json_atomic(report.to_json(), out / "report.json")
        write_text_atomic(format_report(report) + "\n", out / "report.md")
    return report


def _fmt(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


# Marks of values that are undefined or vacuous, explained under each table of report.md.
VACUOUS = {
    "¹": "no changed frame or sequence: Acc⁺ (and mAcc) undefined",
    "²": "no unchanged frame or sequence: Acc⁻ (and mAcc) undefined",
    "³": "no detection at this ε: undefined",
    "⁴": "no ground truth and no prediction: AP 100 by the OpenLane-V2 devkit's rule, not a result",
    "⁵": "no ground truth, only predictions: AP 0",
}


def _acc_cell(m: dict[str, Any]) -> str:
    pos = _fmt(m["acc_pos"]) + ("¹" if m.get("positives") == 0 else "")
    neg = _fmt(m["acc_neg"]) + ("²" if m.get("negatives") == 0 else "")
    return f"{pos} / {neg} / **{_fmt(m['macc'])}**"


def _ap_cell(m: dict[str, Any]) -> str:
    mark = "⁴" if m.get("gt") == 0 and m.get("predictions") == 0 else "⁵" if m.get("gt") == 0 else ""
    return _fmt(m["ap"]) + mark


def _footnotes(cells: list[str]) -> list[str]:
    used = [k for k in VACUOUS if any(k in c for c in cells)]
    return ["", *[f"{k} {VACUOUS[k]}." for k in used]] if used else []


def format_report(report: Report) -> str:
    """The report as Markdown tables (values in %), laid out like the paper's Table 2."""
    rows = report.rows
    c = report.counts
    lines = [
        f"# exelmap evaluation (metric version {METRIC_VERSION})",
        "",
        f"{c['frames']} frames in {c['logs']} logs; frames with each change: "
        + ", ".join(f"{d.noun} {c.get(f'frames_with_{d.noun}', 0)}" for d in DETECTED)
        + "; changed elements: "
        + ", ".join(f"{c.get(f'gt_{d.noun}s', 0)} {d.name.lower()}" for d in DETECTED)
        + f"; {c['frames_without_predictions']} frames without predictions.",
        *(
            [
                "",
                "(a)–(f) count only the changes a camera of the frame sees (`--visible-only`): "
                + ", ".join(f"{c[f'visible_{d.noun}s']} {d.name.lower()}" for d in DETECTED)
                + " element pieces.",
            ]
            if "visible_insertions" in c
            else []
        ),
        "",
        "## Change detection accuracy (a)–(d): Acc⁺ / Acc⁻ / mAcc",
        "",
    ]
    epsilons = sorted({r.epsilon for r in rows if r.strategy in ("a", "b", "c", "d")})
    lines.append("| strategy | modality | change | " + " | ".join(f"ε = {e:g}" for e in epsilons) + " |")
    lines.append("|---|---|---|" + "---|" * len(epsilons))
    table: list[str] = []
    for strategy in "abcd":
        for change in CHANGE_TYPES:
            sel = [r for r in rows if r.strategy == strategy and r.change == change]
            if not sel:
                continue
            cells = [_acc_cell(next(r.metrics for r in sel if r.epsilon == e)) for e in epsilons]
            table += cells
            lines.append(f"| ({strategy}) | {sel[0].modality} | {change} | " + " | ".join(cells) + " |")
    lines += _footnotes(table)
    loc = [r for r in rows if r.strategy in ("e", "f")]
    thetas = sorted({r.theta for r in loc})
    lines += ["", f"## Change localisation (e), (f) at ε = {loc[0].epsilon:g}: Acc_loca / Acc_loca^c", ""]
    lines.append("| strategy | change | " + " | ".join(f"θ = {t:g}" for t in thetas) + " |")
    lines.append("|---|---|" + "---|" * len(thetas))
    table = []
    for change in CHANGE_TYPES:
        strategy = "e" if change == ALL else "f"
        cells = []
        for t in thetas:
            m = next(r.metrics for r in loc if r.strategy == strategy and r.change == change and r.theta == t)
            none = "³" if m.get("detections") == 0 else ""
            cells.append(f"{_fmt(m['acc_loca'])}{none} / {_fmt(m['acc_loca_c'])}{none}")
        table += cells
        lines.append(f"| ({strategy}) | {change} | " + " | ".join(cells) + " |")
    lines += _footnotes(table)
    lines += [
        "",
        "## Average precision (g)–(i), OpenLane-V2 lane-segment AP",
        "",
        "| strategy | what | lane | ped_crossing |",
        "|---|---|---|---|",
    ]
    what = {
        ("g", ALL): "changed elements",
        **{("h", c.noun): f"{c.name.lower()} elements" for c in DETECTED},
        ("i", None): "updated map vs current map",
    }
    table = []
    for (strategy, change), label in what.items():
        ap = {r.object: r.metrics for r in rows if r.strategy == strategy and r.change == change}
        cells = [_ap_cell(ap["lane"]), _ap_cell(ap["ped_crossing"])]
        table += cells
        lines.append(f"| ({strategy}) | {label} | {cells[0]} | {cells[1]} |")
    lines += _footnotes(table)
    events = [r for r in rows if r.strategy == "j"]
    if events:
        lines += [
            "",
            "## Log-level change events (j), after `exelmap update`: precision / recall / F1, localisation error (m)",
            "",
            "| change | " + " | ".join(KIND_NAMES) + " |",
            "|---|" + "---|" * len(KIND_NAMES),
        ]
        for change in CHANGE_TYPES:
            cells = []
            for name in KIND_NAMES:
                m = next(r.metrics for r in events if r.change == change and r.object == name)
                loc = "–" if m["loc_error_m"] is None else f"{m['loc_error_m']:.2f}"
                cells.append(
                    f"{_fmt(m['precision'])} / {_fmt(m['recall'])} / **{_fmt(m['f1'])}**, {loc} "
                    f"({m['tp']} TP, {m['fp']} FP, {m['fn']} FN)"
                )
            lines.append(f"| {change} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def headline(rows: list[ReportRow]) -> dict[str, float | None]:
    """The report rows most worth a glance: SF accuracies at ε = 0.3 and the updated-map APs."""
    out: dict[str, float | None] = {}
    for r in rows:
        if r.strategy in ("a", "c") and r.epsilon == 0.3:
            out[f"{r.strategy}_{r.change}_macc"] = r.metrics["macc"]
        if r.strategy == "i":
            out[f"i_ap_{r.object}"] = r.metrics["ap"]
    return out


def validation_scores(pairs: Path, predictions: Path, out: Path) -> dict[str, float | None]:
    """The training loop's scorer (`exelmap.model.train.Scorer`): evaluate into `out`, return the `headline`."""
    return headline(evaluate(pairs, predictions, out, progress=False).rows)
