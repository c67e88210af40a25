"""`exelmap show`: pictures of the stale prior, the change map and the updated map (the paper's qualitative figure).

Per frame, one PNG: the 7 ring cameras arranged as the rig (when the frame has images), then bird's-eye panels in the
ego frame (forward up, left to the left; metres; ego marker; field-of-view box): the stale prior, the change map
(ground truth and prediction: insertions green, deletions dashed red, the boundaries of a boundary-type change
orange, unchanged grey) and the updated map (ground
truth and prediction). Per log, an overview of the whole stale map in the city frame with the trajectory and every
change. Works on `synth` pairs (with or without predictions) and on `prepare` datasets (the map only).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pyarrow as pa
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from PIL import Image
from tqdm import tqdm

from exelmap.data.change import LEFT_SIDE, RIGHT_SIDE, SIDE_BITS, Change
from exelmap.data.dataset import PairsDataset, PreparedDataset
from exelmap.data.elements import PED_CROSSING
from exelmap.data.marks import DASHED, NONE, SOLID
from exelmap.data.outputs import check_not_an_input
from exelmap.data.predictions import FrameElements, frame_elements_from_lists, read_predictions
from exelmap.errors import UsageError
from exelmap.update.update import read_update_report

GREY, LANE_GREY, GREEN, RED, EGO_BLUE = "#8a8a8a", "#6e6e6e", "#00c800", "#e00000", "#1f4fff"
ORANGE = "#ff8c00"
CHANGE_COLOURS = {Change.INSERTED: GREEN, Change.DELETED: RED, Change.MARKING: ORANGE}
CROSSING_FILL, CROSSING_EDGE = "#a9c1e6", "#4d6fa8"
BOUNDARY_STYLE = {NONE: ":", SOLID: "-", DASHED: "--"}
SCORE_THRESHOLD = 0.3  # predictions below this score are not drawn (the panels say so)
CAMERA_ROWS = (  # the ring cameras in the rig's order, front row first
    ("ring_front_left", "ring_front_center", "ring_front_right"),
    ("ring_side_left", "ring_rear_left", "ring_rear_right", "ring_side_right"),
)


@dataclass
class _Source:
    kind: str  # "pairs" or "dataset"
    folder: PairsDataset | PreparedDataset
    image_root: Path | None  # None: each log's `prepare --root`

    @property
    def path(self) -> Path:
        return self.folder.path

    @property
    def manifest(self) -> dict:
        return self.folder.manifest

    def frames(self, log_id: str) -> pa.Table:
        return self.folder.frames(log_id)

    def image_dir(self, log_id: str) -> Path:
        if self.image_root is not None:
            return self.image_root
        data = self.folder.data() if isinstance(self.folder, PairsDataset) else self.folder
        return data.log_root(log_id)


def _open(data: Path, image_root: Path | None) -> _Source:
    for kind, cls in (("pairs", PairsDataset), ("dataset", PreparedDataset)):
        try:
            folder = cls(data)
        except UsageError:
            continue
        return _Source(kind, folder, image_root)
    raise UsageError(f"{data}: neither a synth PAIRS folder nor a prepare DATASET")


def _draw(ax: plt.Axes, e: FrameElements, colour: np.ndarray | None = None) -> None:
    """Draw elements in the ego frame, plotted as (−y, x), like the paper's Fig. 4: crossings as filled polygons,
    lanes as their two boundaries in their type's style (solid, dashed, dotted for none). `colour` gives a change
    colour per element (None: unchanged); deleted ones are drawn dashed; of a marking change (orange) only the
    changed boundaries are coloured (`changed_sides`; both where it is not known, as in predictions)."""
    for i in range(len(e)):
        c = None if colour is None else colour[i]
        left, right = e.points[i, 1], e.points[i, 2]
        if e.kind[i] == PED_CROSSING:
            ring = np.concatenate([left, right[::-1], left[:1]])
            ax.fill(
                ring[:, 1],
                ring[:, 0],
                facecolor=CROSSING_FILL if c is None else c,
                alpha=1.0 if c is None else 0.45,
                edgecolor=CROSSING_EDGE if c is None else c,
                lw=1.0 if c is None else 2.4,
                ls="--" if c == RED else "-",
                antialiased=False,
                zorder=2 if c is None else 4,
            )
            continue
        sides = (int(e.changed_sides[i]) or LEFT_SIDE | RIGHT_SIDE) if c == ORANGE else LEFT_SIDE | RIGHT_SIDE
        for bit, pts, boundary in ((LEFT_SIDE, left, e.left_type[i]), (RIGHT_SIDE, right, e.right_type[i])):
            c = None if colour is None or not sides & bit else colour[i]
            style = "--" if c == RED else BOUNDARY_STYLE.get(int(boundary), "-")
            ax.plot(
                pts[:, 1],
                pts[:, 0],
                style,
                color=LANE_GREY if c is None else c,
                lw=1.0 if c is None else 2.4,
                antialiased=False,
                zorder=1 if c is None else 3,
            )


def _frame_axes(ax: plt.Axes, title: str, fov: tuple[float, float]) -> None:
    fx, fy = fov
    ax.plot([fy, -fy, -fy, fy, fy], [-fx, -fx, fx, fx, -fx], color="#444444", lw=0.8)
    ax.plot([0], [0], marker=(3, 0, 0), markersize=9, color=EGO_BLUE, zorder=5)
    ax.set_xlim(fy + 2, -fy - 2)  # left (+y) on the left
    ax.set_ylim(-fx - 2, fx + 2)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("y (m, left)", fontsize=7)
    ax.set_ylabel("x (m, forward)", fontsize=7)
    ax.tick_params(labelsize=6)


def _change_colours(e: FrameElements) -> np.ndarray:
    colour = np.full(len(e), None, dtype=object)
    for change, c in CHANGE_COLOURS.items():
        colour[e.flagged(change)] = c
    return colour


def _camera_strip(fig: plt.Figure, area: object, cameras: list[tuple[str, Path]]) -> None:
    """The ring cameras as two rows in the rig's order (front left → front right, then the sides and the rear as
    seen from the driver's seat), each labelled inside its own image."""
    by_name = dict(cameras)
    rows = [[c for c in row if c in by_name] for row in CAMERA_ROWS]
    rows = [row for row in rows if row]
    extra = [n for n in by_name if not any(n in row for row in CAMERA_ROWS)]
    if extra:
        rows.append(extra)
    grid = area.subgridspec(len(rows), 1, hspace=0.04)
    for r, row in enumerate(rows):
        cells = grid[r].subgridspec(1, len(row), wspace=0.02)
        for k, name in enumerate(row):
            ax = fig.add_subplot(cells[0, k])
            ax.imshow(Image.open(by_name[name]))
            ax.text(
                0.02, 0.97, name, transform=ax.transAxes, va="top", ha="left", fontsize=8,
                bbox={"facecolor": "white", "alpha": 0.8, "linewidth": 0, "pad": 1.5},
            )  # fmt: skip
            ax.axis("off")


def render_frame(
    path: Path,
    title: str,
    fov: tuple[float, float],
    prior: FrameElements | None,
    target: FrameElements | None,
    pred: FrameElements | None,
    cameras: list[tuple[str, Path]] | None,
) -> dict[str, tuple[int, int, int, int]]:
    """Write one frame's PNG (see module docstring); `prior`/`target`/`pred` hold this frame's elements.

    Predictions are shown where their score reaches `SCORE_THRESHOLD`, as the prediction panels' titles say.

    Returns:
        Each bird's-eye panel's pixel box `(left, top, right, bottom)` in the PNG, by panel title.
    """
    panels = []
    if prior is not None:
        panels.append(("stale prior", prior, None))
    if target is not None:
        panels.append(("change map (ground truth)", target, _change_colours(target)))
    confident = None if pred is None else pred.select(pred.score >= SCORE_THRESHOLD)
    shown = f" (score ≥ {SCORE_THRESHOLD:g})"
    if confident is not None:
        panels.append(("change map (prediction)" + shown, confident, _change_colours(confident)))
    if target is not None:
        panels.append(("updated map (ground truth)", target.select(~target.flagged(Change.DELETED)), None))
    if confident is not None:
        panels.append(("updated map (prediction)" + shown, confident.select(~confident.flagged(Change.DELETED)), None))
    n = len(panels)
    has_cams = bool(cameras)
    width = 3.4 * max(n, 3)
    heights = ([6.4] if has_cams else []) + [3.6, 0.5]
    fig = plt.figure(figsize=(width, sum(heights)), dpi=100)
    grid = fig.add_gridspec(len(heights), 1, height_ratios=heights, hspace=0.12)
    if has_cams:
        _camera_strip(fig, grid[0], cameras)
    bev = grid[-2].subgridspec(1, n, wspace=0.3)
    axes = {}
    for k, (name, elements, colour) in enumerate(panels):
        ax = fig.add_subplot(bev[0, k])
        _draw(ax, elements, colour)
        _frame_axes(ax, name, fov)
        axes[name] = ax
    legend = [
        Patch(facecolor=CROSSING_FILL, edgecolor=CROSSING_EDGE, label="crossing"),
        Line2D([0], [0], color=LANE_GREY, lw=1.2, label="lane boundary: solid"),
        Line2D([0], [0], color=LANE_GREY, lw=1.2, ls="--", label="dashed"),
        Line2D([0], [0], color=LANE_GREY, lw=1.2, ls=":", label="none (virtual)"),
        Patch(facecolor=GREEN, edgecolor=GREEN, alpha=0.7, label="inserted"),
        Patch(facecolor=RED, edgecolor=RED, alpha=0.7, ls="--", label="deleted"),
        Line2D([0], [0], color=ORANGE, lw=2.4, label="boundary type changed"),
        Line2D([0], [0], marker=(3, 0, 0), color=EGO_BLUE, lw=0, label="ego"),
    ]
    legend_ax = fig.add_subplot(grid[-1])
    legend_ax.axis("off")
    legend_ax.legend(handles=legend, loc="center", ncol=len(legend), fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.04, right=0.99, top=1 - 0.45 / sum(heights), bottom=0.01)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    height = fig.get_size_inches()[1] * fig.dpi
    boxes = {}
    for name, ax in axes.items():
        box = ax.get_window_extent()
        boxes[name.removesuffix(shown)] = (int(box.x0), int(height - box.y1), int(box.x1), int(height - box.y0))
    plt.close(fig)
    return boxes


def _slice(e: FrameElements, f: int) -> FrameElements:
    a, b = e.frame_offsets[f], e.frame_offsets[f + 1]
    return e.take(np.arange(a, b), np.array([b - a]))


def show(
    data: Path,
    log_id: str,
    out: Path,
    frames: list[int] | None = None,
    predictions: Path | None = None,
    image_root: Path | None = None,
    gif: bool = False,
    progress: bool = False,
) -> list[Path]:
    """Write frame pictures and the log overview for `log_id`; returns the paths written.

    Args:
        data: a `synth` PAIRS folder or a `prepare` DATASET.
        log_id: the log.
        out: folder for the PNGs.
        frames: frame indices (default: all).
        predictions: a predictions.parquet to show beside the ground truth (pairs only).
        image_root: where camera image paths are relative to (default: the prepared dataset's root).
        gif: also assemble the frame pictures into `<log_id>.gif`.
        progress: show a progress bar over frames.
    """
    src = _open(data, image_root)
    if log_id not in src.folder.log_ids():
        known = ", ".join(src.folder.log_ids()[:5])
        raise UsageError(f"{data}: no converted log {log_id[:60]!r} (e.g. {known})")
    check_not_an_input(Path(out), [src.path, src.image_dir(log_id)])
    table = src.frames(log_id)
    cfg = src.manifest["config"] if src.kind == "dataset" else src.manifest["prepare_config"]
    fov, num_points = (cfg["fov_x"], cfg["fov_y"]), cfg["num_points"]
    keys = list(zip(table["log_id"].to_pylist(), table["timestamp_ns"].to_pylist(), strict=True))
    where = str(src.path / "frames" / f"{log_id}.parquet")
    if src.kind == "pairs":
        prior = frame_elements_from_lists(table["prior"], num_points, where, truth=True)
        target = frame_elements_from_lists(table["target"], num_points, where, truth=True)
    else:
        prior, target = frame_elements_from_lists(table["elements"], num_points, where, truth=True), None
    if predictions is not None and src.kind != "pairs":
        raise UsageError("--pred needs a synth PAIRS folder (the change labels to compare with)")
    pred = (
        read_predictions(predictions, keys, num_points, True, src.folder.log_digests()).elements
        if predictions is not None
        else None
    )
    cams = table["cameras"].to_pylist()
    chosen = list(range(len(keys))) if frames is None else frames
    bad = [f for f in chosen if not 0 <= f < len(keys)]
    if bad:
        raise UsageError(f"log {log_id} has frames 0-{len(keys) - 1}, not {bad[0]}")
    written = []
    for f in tqdm(chosen, desc="show", unit="frame", disable=not progress):
        images = [(c["name"], src.image_dir(log_id) / c["image_path"]) for c in cams[f] if c["image_path"]]
        images = [(n, p) for n, p in images if p.is_file()]
        path = Path(out) / f"{log_id}_{f:04d}.png"
        render_frame(
            path,
            f"log {log_id}  frame {f}  t = {keys[f][1]} ns",
            fov,
            _slice(prior, f),
            None if target is None else _slice(target, f),
            None if pred is None else _slice(pred, f),
            images,
        )
        written.append(path)
    written.append(overview(src, log_id, Path(out) / f"{log_id}_overview.png"))
    if gif and len(written) > 2:
        frames_png = [Image.open(p).convert("P", palette=Image.ADAPTIVE) for p in written[:-1]]
        gif_path = Path(out) / f"{log_id}.gif"
        frames_png[0].save(gif_path, save_all=True, append_images=frames_png[1:], duration=500, loop=0)
        written.append(gif_path)
    return written


def _stale_map_axes(src: _Source, log_id: str, size: float = 8.0) -> tuple[plt.Figure, plt.Axes]:
    """A figure with the log's whole stale map (city frame; crossings filled) and its trajectory."""
    maps = src.folder.map_table(log_id)
    poses = np.asarray(src.frames(log_id)["city_SE3_ego"].to_pylist()).reshape(-1, 4, 4)
    fig, ax = plt.subplots(figsize=(size, size), dpi=100)
    for left, right, kind in zip(
        maps["left_full"].to_pylist(), maps["right_full"].to_pylist(), maps["kind"].to_pylist(), strict=True
    ):
        left, right = np.asarray(left).reshape(-1, 3), np.asarray(right).reshape(-1, 3)
        if kind == PED_CROSSING:
            ring = np.concatenate([left, right[::-1]])
            ax.fill(ring[:, 0], ring[:, 1], facecolor=CROSSING_FILL, edgecolor=CROSSING_EDGE, lw=0.6)
            continue
        for pts in (left, right):
            ax.plot(pts[:, 0], pts[:, 1], color=GREY, lw=0.8)
    ax.plot(poses[:, 0, 3], poses[:, 1, 3], color=EGO_BLUE, lw=2, label="trajectory")
    ax.plot(poses[0, 0, 3], poses[0, 1, 3], "o", color=EGO_BLUE)
    ax.set_aspect("equal")
    ax.set_xlabel("city x (m)")
    ax.set_ylabel("city y (m)")
    return fig, ax


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def overview(src: _Source, log_id: str, path: Path) -> Path:
    """The whole stale map of a log (city frame), its trajectory and every change."""
    fig, ax = _stale_map_axes(src, log_id)
    if isinstance(src.folder, PairsDataset):
        for row in src.folder.changes().to_pylist():
            if row["log_id"] != log_id:
                continue
            ring = np.asarray(row["polygon"]).reshape(-1, 3)
            change = Change.from_noun(row["type"])
            ax.fill(
                ring[:, 0],
                ring[:, 1],
                color=CHANGE_COLOURS[change],
                alpha=0.6,
                ls="--" if change == Change.DELETED else "-",
                lw=1.5,
                ec=CHANGE_COLOURS[change],
            )
    ax.set_title(f"log {log_id}: stale map, trajectory, changes (green inserted, red deleted)", fontsize=9)
    return _save(fig, path)


def show_update(update_dir: Path, log_id: str, out: Path) -> Path:
    """The log overview of an `exelmap update`: the stale map, the trajectory and every fused change hypothesis,
    green inserted / red deleted / the retyped boundaries orange, shaded by confidence (accepted ones solid-edged,
    rejected ones dotted), each with its frames flagging it / frames that see it. Returns the PNG's path
    (`<log_id>_update.png`)."""
    report = read_update_report(Path(update_dir))
    if log_id not in report["logs"]:
        known = ", ".join(sorted(report["logs"])[:5])
        raise UsageError(f"{update_dir}: no log {log_id[:60]!r} (e.g. {known})")
    src = _open(Path(report["pairs"]), None)
    check_not_an_input(Path(out), [src.path, Path(update_dir)])
    fig, ax = _stale_map_axes(src, log_id)
    changes = report["logs"][log_id].get("changes", [])
    for r in changes:
        points = np.asarray(r["points"], dtype=np.float64)
        ring = np.concatenate([points[1], points[2][::-1], points[1][:1]])
        change = Change[r["change"].upper()]
        colour = CHANGE_COLOURS[change]
        if change == Change.MARKING:  # the retyped boundaries (both where the side is unknown)
            for bit, line in zip(SIDE_BITS, points[1:], strict=True):
                if r["changed_sides"] & bit or not r["changed_sides"]:
                    ax.plot(
                        line[:, 0],
                        line[:, 1],
                        color=colour,
                        alpha=0.25 + 0.75 * float(r["confidence"]),
                        lw=2.4 if r["accepted"] else 1.2,
                        ls="-" if r["accepted"] else ":",
                    )
        else:
            ax.fill(
                ring[:, 0],
                ring[:, 1],
                facecolor=colour,
                alpha=0.15 + 0.75 * float(r["confidence"]),
                edgecolor=colour,
                lw=2.0 if r["accepted"] else 1.0,
                ls="-" if r["accepted"] else ":",
            )
        ax.annotate(
            f"{r['frames_seen']}/{r['frames_visible']}",
            ring[:, :2].mean(axis=0),
            fontsize=7,
            ha="center",
            va="center",
            bbox={"facecolor": "white", "alpha": 0.7, "linewidth": 0, "pad": 1},
        )
    accepted = sum(r["accepted"] for r in changes)
    ax.set_title(
        f"log {log_id}: {accepted} of {len(changes)} fused changes accepted\n(green inserted, red deleted, orange "
        "boundary retyped;\n"
        "shade = confidence; label = frames flagging it / frames seeing it; rejected ones dotted)",
        fontsize=8,
    )
    return _save(fig, Path(out) / f"{log_id}_update.png")
