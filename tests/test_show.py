"""`exelmap show`: the pictures have the right content, checked on pixels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image
from typer.testing import CliRunner

from exelmap.cli import app
from exelmap.data.predictions import frame_elements_from_lists
from exelmap.viz.show import render_frame, show


def green(png: Path, box: tuple[int, int, int, int] | None = None) -> int:
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    if box is not None:
        x0, y0, x1, y1 = box
        img = img[y0:y1, x0:x1]
    return int(((img[..., 1] > 150) & (img[..., 0] < 90) & (img[..., 2] < 90)).sum())


def crossing_fill(png: Path, box: tuple[int, int, int, int]) -> int:
    from exelmap.viz.show import CROSSING_FILL

    x0, y0, x1, y1 = box
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)[y0:y1, x0:x1]
    rgb = np.array([int(CROSSING_FILL[i : i + 2], 16) for i in (1, 3, 5)])
    return int((np.abs(img - rgb).max(axis=-1) <= 4).sum())


def red(png: Path, box: tuple[int, int, int, int]) -> int:
    x0, y0, x1, y1 = box
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)[y0:y1, x0:x1]
    return int(((img[..., 0] > 180) & (img[..., 1] < 80) & (img[..., 2] < 80)).sum())


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from exelmap.world.demo import run_demo

    out = tmp_path_factory.mktemp("show")
    run_demo(out, logs=3, no_train=True, progress=False)
    return out


def test_change_panels_are_green_exactly_where_insertions_are(demo: Path, tmp_path: Path) -> None:
    pairs = demo / "pairs" / "train"
    frames_file = next((pairs / "frames").iterdir())
    table = pq.read_table(frames_file)
    target = frame_elements_from_lists(table["target"], 10, str(frames_file), truth=True)
    prior = frame_elements_from_lists(table["prior"], 10, str(frames_file), truth=True)
    has_ins = table["has_insertion"].to_pylist()
    has_del = table["has_deletion"].to_pylist()
    with_insertion = has_ins.index(True)
    without = next(i for i, (a, b) in enumerate(zip(has_ins, has_del, strict=True)) if not a and not b)
    from exelmap.viz.show import _slice

    for f, expect_green in ((with_insertion, True), (without, False)):
        png = tmp_path / f"{f}.png"
        boxes = render_frame(png, "t", (25.0, 25.0), _slice(prior, f), _slice(target, f), None, None)
        gt_box = boxes["change map (ground truth)"]
        assert (green(png, gt_box) > 50) == expect_green
        assert green(png, boxes["stale prior"]) == 0  # the prior panel has no change colours
        assert red(png, boxes["updated map (ground truth)"]) == 0
        # Crossings are filled polygons (the paper's Fig. 4), as many as the prior has in view.
        has_crossing = bool((_slice(prior, f).kind == 1).any())
        assert (crossing_fill(png, boxes["stale prior"]) > 30) == has_crossing
    sizes = np.diff(prior.frame_offsets)
    crossings = np.bincount(prior.frame_index()[prior.kind == 1], minlength=len(sizes))
    assert crossings.max() > 0
    png = tmp_path / "crossings.png"
    boxes = render_frame(png, "t", (25.0, 25.0), _slice(prior, int(np.argmax(crossings))), None, None, None)
    assert crossing_fill(png, boxes["stale prior"]) > 100
    deletion = has_del.index(True)
    png = tmp_path / "del.png"
    boxes = render_frame(png, "t", (25.0, 25.0), _slice(prior, deletion), _slice(target, deletion), None, None)
    assert red(png, boxes["change map (ground truth)"]) > 20


def test_show_command_on_pairs_dataset_and_with_cameras(demo: Path, tmp_path: Path) -> None:
    pairs = demo / "pairs" / "val"
    log = next((pairs / "frames").iterdir()).stem
    result = CliRunner().invoke(
        app, ["show", "--data", str(pairs), "--log", log, "--out", str(tmp_path / "a"), "--frame", "3", "--frame", "5"]
    )
    assert result.exit_code == 0, result.output
    written = [Path(line) for line in result.output.split()]
    assert [p.name for p in written] == [f"{log}_0003.png", f"{log}_0005.png", f"{log}_overview.png"]
    frame = np.asarray(Image.open(written[0]).convert("RGB")).astype(int)
    assert frame.shape[0] > 600  # camera rows above the bird's-eye panels
    sky = (frame[..., 2] - frame[..., 0] > 25).sum()
    assert sky > 1000  # the rendered camera images (blue sky) are in the picture
    assert green(written[-1]) > 0 or red_any(written[-1])  # the overview marks the log's changes
    dataset = demo / "dataset" / "val"
    paths = show(dataset, log, tmp_path / "b", frames=[0, 1, 2], gif=True)  # a prepare DATASET: the map only
    assert len(paths) == 3 + 2 and paths[-1].suffix == ".gif"
    bad = CliRunner().invoke(app, ["show", "--data", str(pairs), "--log", "nope", "--out", str(tmp_path / "c")])
    assert bad.exit_code == 2 and "no converted log 'nope'" in bad.output


def red_any(png: Path) -> bool:
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    return bool(((img[..., 0] > 180) & (img[..., 1] < 80) & (img[..., 2] < 80)).any())
