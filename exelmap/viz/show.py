"""`exelmap show`: pictures of the stale prior, the change map and the updated map (the paper's qualitative figure).

Per frame, one PNG: the 7 ring cameras arranged as the rig (when the frame has images), then bird's-eye panels in the
ego frame (forward up, left to the left; metres; ego marker; field-of-view box): the stale prior, the change map
(ground truth and prediction: insertions green, deletions dashed red, unchanged grey) and the updated map (ground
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
from PIL import Image
from tqdm import tqdm

from exelmap.data.dataset import PairsDataset, PreparedDataset
from exelmap.data.outputs import check_not_an_input
from exelmap.errors import UsageError
from exelmap.eval.predictions import FrameElements, frame_elements_from_lists, read_predictions

GREY, GREEN, RED = "#8a8a8a", "#00c800", "#e00000"
SCORE_THRESHOLD = 0.3
RIG_LAYOUT = {  # (row, column) of each ring camera in a 3 x 3 grid, front at the top
    "ring_front_left": (0, 0),
    "ring_front_center": (0, 1),
    "ring_front_right": (0, 2),
    "ring_side_left": (1, 0),
    "ring_side_right": (1, 2),
    "ring_rear_left": (2, 0),
    "ring_rear_right": (2, 2),
}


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


def _draw(ax: plt.Axes, e: FrameElements, colour: np.ndarray | None = None, dashed: np.ndarray | None = None) -> None:
    """Draw elements in the ego frame: boundaries solid (or dashed), centerline thin; plotted as (−y, x)."""
    for i in range(len(e)):
        c = GREY if colour is None else colour[i]
        style = "--" if dashed is not None and dashed[i] else "-"
        width = 2.2 if c != GREY else 1.0
        for k, lw in ((1, width), (2, width), (0, 0.5)):
            pts = e.points[i, k]
            ax.plot(pts[:, 1], pts[:, 0], style if k else ":", color=c, lw=lw, antialiased=False)


def _frame_axes(ax: plt.Axes, title: str, fov: tuple[float, float]) -> None:
    fx, fy = fov
    ax.plot([fy, -fy, -fy, fy, fy], [-fx, -fx, fx, fx, -fx], color="#444444", lw=0.8)
    ax.plot([0], [0], marker=(3, 0, 0), markersize=9, color="#1f4fff")
    ax.set_xlim(fy + 2, -fy - 2)  # left (+y) on the left
    ax.set_ylim(-fx - 2, fx + 2)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("y (m, left)", fontsize=7)
    ax.set_ylabel("x (m, forward)", fontsize=7)
    ax.tick_params(labelsize=6)


def _change_colours(e: FrameElements) -> tuple[np.ndarray, np.ndarray]:
    colour = np.full(len(e), GREY, dtype=object)
    colour[e.flagged_insert] = GREEN
    colour[e.flagged_delete] = RED
    return colour, e.flagged_delete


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

    Returns:
        Each bird's-eye panel's pixel box `(left, top, right, bottom)` in the PNG, by panel title.
    """
    panels = []
    if prior is not None:
        panels.append(("stale prior", prior, None))
    if target is not None:
        panels.append(("change map (ground truth)", target, _change_colours(target)))
    if pred is not None:
        confident = pred.select(pred.score >= SCORE_THRESHOLD)
        panels.append(("change map (prediction)", confident, _change_colours(confident)))
    if target is not None:
        panels.append(("updated map (ground truth)", target.select(~target.flagged_delete), None))
    if pred is not None:
        confident = pred.select(pred.score >= SCORE_THRESHOLD)
        panels.append(("updated map (prediction)", confident.select(~confident.flagged_delete), None))
    n = len(panels)
    has_cams = bool(cameras)
    fig = plt.figure(figsize=(3.2 * max(n, 3), 3.4 + (4.2 if has_cams else 0)), dpi=100)
    grid = fig.add_gridspec(2 if has_cams else 1, 1, height_ratios=[4.2, 3.4] if has_cams else [1])
    if has_cams:
        cam_grid = grid[0].subgridspec(3, 3)
        for name, image in cameras:
            r, c = RIG_LAYOUT.get(name, (1, 1))
            ax = fig.add_subplot(cam_grid[r, c])
            ax.imshow(Image.open(image))
            ax.set_title(name, fontsize=7)
            ax.axis("off")
    bev = (grid[1] if has_cams else grid[0]).subgridspec(1, n)
    axes = {}
    for k, (name, elements, style) in enumerate(panels):
        ax = fig.add_subplot(bev[0, k])
        _draw(ax, elements, *(style or (None, None)))
        _frame_axes(ax, name, fov)
        axes[name] = ax
    legend = [
        Line2D([0], [0], color=GREY, lw=1.5, label="unchanged"),
        Line2D([0], [0], color=GREEN, lw=2.5, label="inserted"),
        Line2D([0], [0], color=RED, lw=2.5, ls="--", label="deleted"),
        Line2D([0], [0], marker=(3, 0, 0), color="#1f4fff", lw=0, label="ego"),
    ]
    fig.legend(handles=legend, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 0.96))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    height = fig.get_size_inches()[1] * fig.dpi
    boxes = {}
    for name, ax in axes.items():
        box = ax.get_window_extent()
        boxes[name] = (int(box.x0), int(height - box.y1), int(box.x1), int(height - box.y0))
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
    pred = (
        read_predictions(predictions, keys, num_points, ignore_unknown=True).elements
        if predictions is not None
        else None
    )
    if pred is not None and src.kind != "pairs":
        raise UsageError("--pred needs a synth PAIRS folder (the change labels to compare with)")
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


def overview(src: _Source, log_id: str, path: Path) -> Path:
    """The whole stale map of a log (city frame), its trajectory and every change."""
    maps = src.folder.map_table(log_id)
    poses = np.asarray(src.frames(log_id)["city_SE3_ego"].to_pylist()).reshape(-1, 4, 4)
    fig, ax = plt.subplots(figsize=(8, 8), dpi=100)
    for left, right, kind in zip(
        maps["left_full"].to_pylist(), maps["right_full"].to_pylist(), maps["kind"].to_pylist(), strict=True
    ):
        for line in (left, right):
            pts = np.asarray(line).reshape(-1, 3)
            ax.plot(pts[:, 0], pts[:, 1], color=GREY if kind == 0 else "#555555", lw=0.8)
    ax.plot(poses[:, 0, 3], poses[:, 1, 3], color="#1f4fff", lw=2, label="trajectory")
    ax.plot(poses[0, 0, 3], poses[0, 1, 3], "o", color="#1f4fff")
    if isinstance(src.folder, PairsDataset):
        for row in src.folder.changes().to_pylist():
            if row["log_id"] != log_id:
                continue
            ring = np.asarray(row["polygon"]).reshape(-1, 3)
            insertion = row["type"] == "insertion"
            ax.fill(
                ring[:, 0],
                ring[:, 1],
                color=GREEN if insertion else RED,
                alpha=0.6,
                ls="-" if insertion else "--",
                lw=1.5,
                ec=GREEN if insertion else RED,
            )
    ax.set_aspect("equal")
    ax.set_xlabel("city x (m)")
    ax.set_ylabel("city y (m)")
    ax.set_title(f"log {log_id}: stale map, trajectory, changes (green inserted, red deleted)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
