"""Boundary-type (marking) changes end to end on the real fixtures: random flips and GeoJSON retypes in `synth`,
their labels against the geometry, the evaluation rows, and the pictures."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from PIL import Image

from exelmap.data.change import LEFT_SIDE, RIGHT_SIDE, Change
from exelmap.data.dataset import PairsDataset, PreparedDataset
from exelmap.data.elements import LANE, PED_CROSSING
from exelmap.data.marks import DASHED, SOLID
from exelmap.data.predictions import FrameElements, element_ids, frame_elements_from_lists, one_hot, probabilities
from exelmap.errors import DataError
from exelmap.eval.strategies import EvalConfig, all_strategies
from exelmap.synth.edits import city_to_wgs84
from exelmap.synth.marking import shared_copies
from exelmap.synth.pairs import SynthConfig, synthesize
from exelmap.viz.show import ORANGE, render_frame
from tests.helpers import AV2_LOG_IDS

FLIPS = 2


@pytest.fixture(scope="module")
def flipped(prepared: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("flipped")
    summary = synthesize(prepared, out, SynthConfig(seed=4, deletions_per_log=0, flips_per_log=FLIPS), progress=False)
    assert not summary.failed, summary.failed
    return out


def types(elements) -> np.ndarray:
    return np.stack([elements.left_type, elements.right_type], axis=1)


@pytest.mark.parametrize("log", AV2_LOG_IDS)
def test_flips_retype_whole_lines_and_label_the_changed_sides(flipped: Path, prepared: Path, log: str) -> None:
    current = PreparedDataset(prepared).map_elements(log)
    pairs = PairsDataset(flipped)
    stale = pairs.map_elements(log)
    assert np.array_equal(stale.element_id, current.element_id) and np.array_equal(stale.left, current.left)
    before, after = types(current), types(stale)
    changed = before != after
    assert {(int(a), int(b)) for a, b in zip(before[changed], after[changed], strict=True)} <= {
        (SOLID, DASHED),
        (DASHED, SOLID),
    }
    # Every copy of a painted line goes together: a line whose copies agreed still agrees, and FLIPS lines changed.
    groups = {tuple(g) for g in shared_copies(current).values()}
    flipped_lines = 0
    for group in groups:
        was, now = {int(before[b]) for b in group}, {int(after[b]) for b in group}
        assert len(now) == len(was), group
        flipped_lines += any(changed[b] for b in group)
        assert all(changed[b] for b in group) or not any(changed[b] for b in group), group
    assert flipped_lines == FLIPS
    # Frames: a marking piece is its prior piece with the stale types, changed exactly on `changed_sides`.
    table = pairs.frames(log)
    for frame in table.to_pylist():
        prior = {(e["element_id"], tuple(e["centerline"])): e for e in frame["prior"]}
        assert frame["has_marking"] == any(e["change"] == Change.MARKING for e in frame["target"])
        for e in frame["target"]:
            p = prior[(e["element_id"], tuple(e["centerline"]))]
            sides = LEFT_SIDE * (p["left_type"] != e["left_type"]) | RIGHT_SIDE * (p["right_type"] != e["right_type"])
            assert e["changed_sides"] == sides
            assert (e["change"] == Change.MARKING) == (sides != 0) and e["change"] in (0, Change.MARKING)
            same = {k: v for k, v in e.items() if k not in ("change", "changed_sides", "left_type", "right_type")}
            assert same == {k: v for k, v in p.items() if k not in ("left_type", "right_type")}
    # The reader gives the labels and sides back exactly; every marking change is seen by at least one frame.
    target = frame_elements_from_lists(table["target"], 10, log, truth=True)
    assert np.array_equal(target.change, table["target"].combine_chunks().flatten().field("change").to_numpy())
    rows = [r for r in pairs.changes().to_pylist() if r["log_id"] == log and r["type"] == "marking"]
    assert {r["element_id"] for r in rows} == set(current.element_id[changed.any(axis=1)].tolist())
    assert all(r["kind"] == LANE and r["changed_sides"] in (1, 2, 3) for r in rows)
    assert any(r["frames_visible"] > 0 for r in rows)


def boundary_feature(log: str, lane_id: object, side: object, boundary_type: object, geometry=None) -> dict:
    props = {"log_id": log, "change": "retype_boundary", "lane_segment_id": lane_id, "side": side}
    return {"type": "Feature", "properties": props | {"boundary_type": boundary_type}, "geometry": geometry}


def test_retype_edits_and_their_bad_input(prepared: Path, tmp_path: Path) -> None:
    dataset = PreparedDataset(prepared)
    log = AV2_LOG_IDS[1]
    elements = dataset.map_elements(log)
    seen = set(dataset.frames(log, ["elements"])["elements"].combine_chunks().flatten().field("element_id").to_pylist())
    lanes = [k for k in range(len(elements)) if elements.kind[k] == LANE]
    k = next(k for k in lanes if elements.element_id[k] in seen and elements.left_type[k] == SOLID)
    unseen = next(k for k in lanes if elements.element_id[k] not in seen)
    crossing = int(np.nonzero(elements.kind == PED_CROSSING)[0][0])
    lane_id = elements.source_ids[k][0]
    a, b = elements.offsets[k], elements.offsets[k + 1]
    line = elements.left[a:b, :2]
    city = dataset.city(log)
    on_line = {"type": "LineString", "coordinates": city_to_wgs84(line, city).tolist()}
    off_line = {"type": "LineString", "coordinates": city_to_wgs84(line + 5.0, city).tolist()}

    def write(name: str, *features: dict) -> Path:
        path = tmp_path / f"{name}.geojson"
        path.write_text(json.dumps({"type": "FeatureCollection", "features": list(features)}))
        return path

    good = boundary_feature(log, lane_id, "left", "dashed", on_line)
    summary = synthesize(prepared, tmp_path / "good", SynthConfig(deletions_per_log=0), [write("good", good)])
    assert summary.total("markings") >= 1
    pairs = PairsDataset(tmp_path / "good")
    stale = pairs.map_elements(log)
    assert stale.left_type[k] == DASHED and elements.left_type[k] == SOLID
    rows = [r for r in pairs.changes().to_pylist() if r["element_id"] == int(elements.element_id[k])]
    assert rows[0]["type"] == "marking" and rows[0]["source"] == "manual" and rows[0]["changed_sides"] & LEFT_SIDE
    same = "solid"
    cases = {
        "unknown lane": (boundary_feature(log, 1, "left", "dashed"), "no lane segment 1", "lane_segment_id"),
        "string id": (boundary_feature(log, str(lane_id), "left", "dashed"), "expected an integer", "lane_segment_id"),
        "bool id": (boundary_feature(log, True, "left", "dashed"), "expected an integer", "lane_segment_id"),
        "crossing": (
            boundary_feature(log, elements.source_ids[crossing][0], "left", "dashed"),
            "is a crossing",
            "lane_segment_id",
        ),
        "side": (boundary_feature(log, lane_id, "up", "dashed"), "expected 'left' or 'right'", "side"),
        "type": (
            boundary_feature(log, lane_id, "left", "zigzag"),
            "expected one of none, solid, dashed",
            "boundary_type",
        ),
        "same type": (boundary_feature(log, lane_id, "left", same), "is solid already", "boundary_type"),
        "off the line": (
            boundary_feature(log, lane_id, "left", "dashed", off_line),
            "m from the left boundary",
            "geometry",
        ),
        "polygon": (
            boundary_feature(log, lane_id, "left", "dashed", {"type": "Polygon", "coordinates": []}),
            "expected null or a LineString",
            "geometry",
        ),
        "not visible": (
            boundary_feature(
                log,
                elements.source_ids[unseen][0],
                "left",
                "dashed" if elements.left_type[unseen] != DASHED else "solid",
            ),
            "not visible from any frame",
            None,
        ),
    }
    for name, (bad, message, field) in cases.items():
        path = write(name, good, bad)
        with pytest.raises(DataError) as info:
            synthesize(prepared, tmp_path / name, edits=[path], progress=False)
        text = str(info.value)
        assert f"{path}: feature 1" in text and message in text, (name, text)
        assert field is None or field in text, (name, text)
        assert not (tmp_path / name).exists()
    twice = write("twice", good, boundary_feature(log, lane_id, "left", "none"))
    with pytest.raises(DataError, match="retypes the same boundary as"):
        synthesize(prepared, tmp_path / "twice", edits=[twice], progress=False)


def lanes(per_frame: list[list[tuple[float, int]]], p_marking: list[float] | None = None) -> FrameElements:
    """Lanes from per-frame lists of (y offset, `Change` label): ground truth, or predictions with `p_marking`."""
    flat = [e for frame in per_frame for e in frame]
    n = len(flat)
    x = np.linspace(-20, 20, 10)
    points = np.stack(
        [np.stack([np.stack([x, np.full(10, y + d), np.zeros(10)], 1) for d in (0, 1.75, -1.75)]) for y, _ in flat]
    )
    change = np.asarray([c for _, c in flat])
    return FrameElements(
        frame_offsets=np.concatenate([[0], np.cumsum([len(f) for f in per_frame])]).astype(np.int64),
        kind=np.zeros(n, np.int8),
        points=points,
        left_type=np.ones(n, np.int8),
        right_type=np.ones(n, np.int8),
        score=np.ones(n, np.float32),
        p_change=one_hot(change) if p_marking is None else probabilities(n, p_marking=p_marking),
        changed_sides=np.where(change == Change.MARKING, LEFT_SIDE, 0).astype(np.int8),
    )


def pick(rows: list[dict], strategy: str, change: str, **extra: object) -> dict:
    return next(
        r.metrics
        for r in rows
        if r.strategy == strategy and r.change == change and all(getattr(r, k) == v for k, v in extra.items())
    )


def test_marking_rows_known_answers() -> None:
    # Frame 0 has a marking change, frames 1 and 2 none. The prediction finds it, and flags frame 2 falsely.
    target = lanes([[(0, Change.MARKING), (4, 0)], [(0, 0)], [(0, 0)]])
    pred = lanes([[(0, 0), (4, 0)], [(0, 0)], [(0, 0)]], p_marking=[0.9, 0.1, 0.2, 0.7])
    rows = all_strategies(target, pred, np.array([0, 0, 1]), EvalConfig())
    c = pick(rows, "c", "marking", epsilon=0.3)
    assert (c["acc_pos"], c["acc_neg"], c["macc"]) == (1.0, 0.5, 0.75)
    assert pick(rows, "a", "all", epsilon=0.3)["macc"] == 0.75  # the only change of the frames is the marking one
    assert pick(rows, "c", "insertion", epsilon=0.3)["positives"] == 0
    d = pick(rows, "d", "marking", epsilon=0.3)  # sequences: log 0 changed and flagged, log 1 unchanged but flagged
    assert (d["acc_pos"], d["acc_neg"]) == (1.0, 0.0)
    f = pick(rows, "f", "marking", theta=0.5)  # both detections overlap a marking element only in frame 0
    assert f["acc_loca"] == 0.5 and f["detections"] == 2
    assert pick(rows, "h", "marking", object="lane")["gt"] == 1


def test_changed_boundary_is_drawn_orange(tmp_path: Path) -> None:
    target = lanes([[(0, Change.MARKING), (6, 0)]])
    png = tmp_path / "m.png"
    boxes = render_frame(png, "t", (25.0, 25.0), target, target, None, None)
    rgb = np.array([int(ORANGE[i : i + 2], 16) for i in (1, 3, 5)])

    def orange(box: tuple[int, int, int, int]) -> int:
        x0, y0, x1, y1 = box
        img = np.asarray(Image.open(png).convert("RGB")).astype(int)[y0:y1, x0:x1]
        return int((np.abs(img - rgb).max(axis=-1) <= 30).sum())

    assert orange(boxes["change map (ground truth)"]) > 50
    assert orange(boxes["stale prior"]) == 0
    # Only the changed (left) boundary: with both sides changed there is about twice as much orange.
    one = orange(boxes["change map (ground truth)"])
    both = replace(target, changed_sides=np.array([LEFT_SIDE | RIGHT_SIDE, 0], np.int8))
    png = tmp_path / "both.png"
    boxes = render_frame(png, "t", (25.0, 25.0), both, both, None, None)
    assert orange(boxes["change map (ground truth)"]) > 1.6 * one


def test_stored_labels_are_range_checked_and_sides_agree_with_them(flipped: Path) -> None:
    log = AV2_LOG_IDS[0]
    target = PairsDataset(flipped).frames(log, ["target"])["target"].combine_chunks()
    struct = target.values
    children = {name: struct.field(name) for name in struct.type.names}
    n = len(struct)

    def with_field(name: str, values: list) -> pa.ListArray:
        fields = {**children, name: pa.array(values, children[name].type)}
        return pa.ListArray.from_arrays(target.offsets, pa.StructArray.from_arrays(list(fields.values()), list(fields)))

    change = children["change"].to_numpy()
    unchanged = int(np.nonzero(change == 0)[0][0])
    cases = {
        "label 4": (with_field("change", [4] + change[1:].tolist()), "change", "not one of 0, 1, 2, 3"),
        "side 4": (with_field("changed_sides", [4] + [0] * (n - 1)), "changed_sides", "not one of 0, 1, 2, 3"),
        "side on an unchanged element": (
            with_field("changed_sides", [LEFT_SIDE if k == unchanged else 0 for k in range(n)]),
            "changed_sides",
            "disagrees with the change label",
        ),
    }
    for name, (lists, field, message) in cases.items():
        with pytest.raises(DataError, match=message) as info:
            frame_elements_from_lists(lists, 10, "x.parquet", truth=True)
        assert f"elements.{field}" in str(info.value), name
    # The element ids, read beside the elements (network frames, the update), are checked alike.
    ids = children["element_id"].to_pylist()
    assert element_ids(target, "x.parquet").tolist() == ids
    for bad, message in (([None] + ids[1:], "null value"), ([float(i) for i in ids], "expected an integer")):
        kind = pa.float64() if message == "expected an integer" else children["element_id"].type
        fields = {**children, "element_id": pa.array(bad, kind)}
        lists = pa.ListArray.from_arrays(
            target.offsets, pa.StructArray.from_arrays(list(fields.values()), list(fields))
        )
        with pytest.raises(DataError, match=message) as info:
            element_ids(lists, "x.parquet")
        assert "elements.element_id" in str(info.value) and "x.parquet" in str(info.value)
