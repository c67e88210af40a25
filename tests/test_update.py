"""`exelmap update`: log-level fusion, the GeoJSON change report, the updated AV2 map and the event-level metrics,
on the demo world and on real fixture logs with synthetic changes."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import shapely
from av2.map.lane_segment import LaneMarkType
from av2.map.map_api import ArgoverseStaticMap
from PIL import Image
from typer.testing import CliRunner

from exelmap.cli import app
from exelmap.data.change import LEFT_SIDE, Change
from exelmap.data.dataset import PairsDataset, PreparedDataset, load_pairs
from exelmap.data.elements import LANE, PED_CROSSING, MapElements
from exelmap.data.marks import BOUNDARY_TYPES, boundary_type, retyped_mark
from exelmap.data.predictions import FrameElements, passthrough, probabilities, read_predictions, write_predictions
from exelmap.data.prepare import prepare
from exelmap.errors import DataError, UsageError
from exelmap.eval.baselines import write_passthrough
from exelmap.eval.evaluate import evaluate, pick
from exelmap.eval.events import event_rows, truth_events
from exelmap.synth.edits import read_edits, wgs84_to_city
from exelmap.synth.marking import shared_copies
from exelmap.synth.pairs import SynthConfig, synthesize
from exelmap.update.av2_map import top_level_spans
from exelmap.update.fusion import FusedChange, FusionConfig, Rigs, fuse_log, image_area
from exelmap.update.update import marking_boundaries, stale_map_text, update
from exelmap.viz.show import show_update
from tests.helpers import AV2_LOG_IDS


def oracle(pairs: Path, out: Path) -> Path:
    """Perfect predictions: every frame's change map, flags as labelled, score 1."""
    data = load_pairs(pairs)
    write_predictions(out, data.frames, data.target)
    return out


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from exelmap.world.demo import run_demo

    out = tmp_path_factory.mktemp("update")
    run_demo(out, logs=4, no_train=True, progress=False)
    return out


def crossings_of(log_dir: Path, tmp: Path) -> list[np.ndarray]:
    """The crossings prepare makes of a log folder: `(4, 2)` rings (left start, left end, right end, right start)."""
    summary = prepare(log_dir, tmp, progress=False)
    assert not summary.failed, summary.failed[0].reason
    elements = PreparedDataset(tmp).map_elements(summary.results[0].log_id)
    out = []
    for k in np.nonzero(elements.kind == PED_CROSSING)[0]:
        a, b = elements.offsets[k], elements.offsets[k + 1]
        left, right = elements.left[a:b], elements.right[a:b]
        out.append(np.stack([left[0], left[-1], right[-1], right[0]])[:, :2])
    return out


def ends_seen(ring: np.ndarray, city_SE3_ego: np.ndarray, fov: float = 25.0) -> bool:
    """Whether each end of a crossing (its two corners there) lay inside the field of view of some frame."""
    ego = np.einsum("fij,cj->fci", np.linalg.inv(city_SE3_ego)[:, :2, [0, 1, 3]], np.c_[ring, np.ones(4)])
    inside = np.all(np.abs(ego) <= fov, axis=2)  # (frames, corners)
    return bool(np.any(inside[:, 0] & inside[:, 3]) and np.any(inside[:, 1] & inside[:, 2]))


def with_map(log_dir: Path, text: str, name: str, dst: Path) -> Path:
    """A copy of a log folder whose vector map is `text`."""
    shutil.copytree(log_dir, dst, ignore=shutil.ignore_patterns("sensors"))
    for old in (dst / "map").glob("log_map_archive_*.json"):
        old.unlink()
    (dst / "map" / name).write_text(text)
    return dst


def check_round_trip(pairs: Path, out: Path, tmp: Path) -> None:
    """Every log's updated map loads in av2, differs from the stale map only in its crossings, and prepares into
    the current map's crossings (the fusion of perfect predictions is right everywhere). The pairs must be
    synthetic (the log folder's map is the current map)."""
    dataset = PairsDataset(pairs)
    for log_id in dataset.log_ids():
        (updated,) = (out / "maps" / log_id).glob("log_map_archive_*.json")
        assert len(ArgoverseStaticMap.from_json(updated).vector_pedestrian_crossings) > 0
        name, stale, _ = stale_map_text(dataset, log_id)
        new = updated.read_text()
        s, n = top_level_spans(stale, "stale"), top_level_spans(new, "new")
        a, b = s["pedestrian_crossings"], n["pedestrian_crossings"]
        assert stale[: a[0]] == new[: b[0]] and stale[a[1] :] == new[b[1] :]  # every other byte as it was
        log_dir = dataset.data().log_dir(log_id)
        current = crossings_of(log_dir, tmp / f"current-{log_id}")
        got = crossings_of(with_map(log_dir, new, name, tmp / f"log-{log_id}" / log_id), tmp / f"updated-{log_id}")
        assert len(got) == len(current)
        poses = dataset.frames(log_id, ["city_SE3_ego"])["city_SE3_ego"].combine_chunks().flatten().to_numpy()
        poses = poses.reshape(-1, 4, 4)
        for ring in current:
            match = max(got, key=lambda g: shapely.Polygon(g).intersection(shapely.Polygon(ring)).area)
            if ends_seen(ring, poses):  # seen whole: the same crossing, to the centimetre
                assert (
                    np.abs(np.roll(match, -int(np.argmin(np.linalg.norm(match - ring[0], axis=1))), 0) - ring).max()
                    < 0.01
                )
            else:  # re-inserted from the parts that were seen: inside the real one, and most of it
                inside = shapely.Polygon(match).difference(shapely.Polygon(ring)).area
                assert inside < 0.01 * shapely.Polygon(match).area
                assert shapely.Polygon(match).area > 0.3 * shapely.Polygon(ring).area


def test_perfect_predictions_on_the_demo_world(demo: Path, tmp_path: Path) -> None:
    pairs = demo / "pairs" / "train"
    pred = oracle(pairs, tmp_path / "oracle.parquet")
    out = tmp_path / "update"
    summary = update(pairs, pred, out, progress=False)
    assert not summary.failed
    accepted = [c for c in summary.changes if c.accepted]
    truth = PairsDataset(pairs).changes().to_pylist()
    assert sorted(c.change.noun for c in accepted) == sorted(r["type"] for r in truth)
    check_round_trip(pairs, out, tmp_path)
    # The report: RFC 7946 polygons (closed, counterclockwise, lon/lat), within 0.1 m of the city-frame outline.
    doc = json.loads((out / "changes.geojson").read_text())
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == len(accepted)
    cities = {log_id: PairsDataset(pairs).data().city(log_id) for log_id in PairsDataset(pairs).log_ids()}
    for feature, change in zip(doc["features"], accepted, strict=True):
        props = feature["properties"]
        assert set(props) >= {"log_id", "change", "kind", "confidence", "frames_seen", "frames_visible"}
        assert props["first_timestamp_ns"] <= props["last_timestamp_ns"] and props["frames_seen"] >= 2
        (ring,) = feature["geometry"]["coordinates"]
        assert feature["geometry"]["type"] == "Polygon" and ring[0] == ring[-1] and len(ring) == 5
        lonlat = np.asarray(ring)
        assert np.all(np.abs(lonlat[:, 0]) <= 180) and np.all(np.abs(lonlat[:, 1]) <= 90)
        assert shapely.Polygon(lonlat).exterior.is_ccw
        xy = wgs84_to_city(lonlat[:-1], cities[props["log_id"]])
        corners = np.concatenate([change.points[1][[0, -1]], change.points[2][[0, -1]]])[:, :2]
        assert np.abs(np.sort(xy, axis=0) - np.sort(corners, axis=0)).max() < 0.1
    # GIS tools read it: geopandas (GDAL underneath, as QGIS) with its WGS84 CRS, every polygon valid.
    gpd = pytest.importorskip("geopandas", reason="geopandas is in the test extra")
    frame = gpd.read_file(out / "changes.geojson")
    assert frame.crs.to_epsg() == 4326 and len(frame) == len(accepted) and frame.geometry.is_valid.all()
    assert set(frame["change"]) == {"inserted", "deleted"}
    # Event-level evaluation: perfect predictions find every event; the pass-through prior finds none.
    report = evaluate(pairs, pred, tmp_path / "r", progress=False, update_dir=out)
    (j,) = [r for r in report.rows if r.strategy == "j" and r.change == "all" and r.object == "ped_crossing"]
    assert j.metrics["recall"] == 1.0 and j.metrics["precision"] == 1.0 and j.metrics["fn"] == 0
    assert "Log-level change events (j)" in (tmp_path / "r" / "report.md").read_text()
    write_passthrough(pairs, tmp_path / "prior.parquet")
    update(pairs, tmp_path / "prior.parquet", tmp_path / "prior_update", progress=False)
    prior = evaluate(
        pairs, tmp_path / "prior.parquet", tmp_path / "r2", progress=False, update_dir=tmp_path / "prior_update"
    )
    (j,) = [r for r in prior.rows if r.strategy == "j" and r.change == "all" and r.object == "ped_crossing"]
    assert j.metrics["recall"] == 0.0 and j.metrics["tp"] == 0
    # The picture of the update: the fused changes in their colours over the stale map.
    result = CliRunner().invoke(
        app, ["show", "--update", str(out), "--log", accepted[0].log_id, "--out", str(tmp_path / "s")]
    )
    assert result.exit_code == 0, result.output
    img = np.asarray(Image.open(result.output.strip()).convert("RGB")).astype(int)
    strong = (img[..., 1] > 150) & (img[..., 0] < 90) | (img[..., 0] > 180) & (img[..., 1] < 80) & (img[..., 2] < 80)
    assert strong.sum() > 50
    # A rerun skips every log fused from the same inputs; other settings fuse again.
    again = update(pairs, pred, out, progress=False)
    assert {r.status for r in again.results} == {"skipped"}
    assert {r.status for r in update(pairs, pred, out, FusionConfig(min_frames=3), progress=False).results} == {"ok"}


def test_the_updated_map_seen_from_every_frame(demo: Path, tmp_path: Path) -> None:
    """`UPDATE_DIR/predictions.parquet`: the fused answer per frame. Of perfect predictions it is the change map
    itself (every strategy perfect, the insertions cropped back as the ground truth crops them); of the pass-through
    prior it is the pass-through prediction, element for element."""
    pairs = demo / "pairs" / "train"
    data = load_pairs(pairs)
    out = tmp_path / "update"
    update(pairs, oracle(pairs, tmp_path / "oracle.parquet"), out, progress=False)
    fused = read_predictions(out / "predictions.parquet", data.frames).elements
    assert np.array_equal(fused.frame_offsets, data.target.frame_offsets)  # one piece per ground-truth piece
    order = np.lexsort((fused.points[:, 0, :, 0].round(3).sum(1), fused.kind, fused.frame_index()))
    truth = np.lexsort((data.target.points[:, 0, :, 0].round(3).sum(1), data.target.kind, data.target.frame_index()))
    assert np.array_equal(fused.change[order], data.target.change[truth])
    assert np.abs(fused.points[order] - data.target.points[truth]).max() < 0.05
    inserted = fused.flagged(Change.INSERTED)
    assert inserted.sum() > 0 and np.all(fused.score[~inserted] == 1.0) and np.all(fused.score[inserted] == 1.0)
    rows = evaluate(pairs, out / "predictions.parquet", tmp_path / "r", progress=False).rows
    for change in ("all", "insertion", "deletion"):
        assert pick(rows, "a" if change == "all" else "c", change, 0.3)["macc"] == 1.0
    assert pick(rows, "i", obj="ped_crossing")["ap"] == pytest.approx(1.0)
    # The prior: nothing accepted, so exactly what the pass-through baseline predicts.
    write_passthrough(pairs, tmp_path / "prior.parquet")
    update(pairs, tmp_path / "prior.parquet", tmp_path / "prior_update", progress=False)
    a = read_predictions(tmp_path / "prior_update" / "predictions.parquet", data.frames).elements
    b = read_predictions(tmp_path / "prior.parquet", data.frames).elements
    for name in ("frame_offsets", "kind", "points", "left_type", "right_type", "score", "p_change"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def _per_frame(parts: list[FrameElements]) -> list[FrameElements]:
    """Each frame of `parts` (concatenated in order) as its own one-frame `FrameElements`."""
    e = FrameElements.concatenate_frames(parts)
    o = e.frame_offsets
    return [e.take(np.arange(o[f], o[f + 1]), np.array([o[f + 1] - o[f]])) for f in range(e.num_frames)]


def _same(a: FrameElements, b: FrameElements) -> bool:
    names = ("frame_offsets", "kind", "points", "left_type", "right_type", "score", "p_change")
    return all(np.array_equal(getattr(a, n), getattr(b, n)) for n in names)


def test_the_online_update_reads_only_the_frames_so_far(demo: Path, tmp_path: Path) -> None:
    """`--online`: each frame's updated map is fused from that frame and the ones before it. Of perfect
    predictions, the first frame of a log accepts nothing yet (`min_frames` 2: the prior), the last is the whole
    log's answer, and predictions replaced by the prior from a quarter into each log on leave every frame before
    unchanged (and undo changes after it); the change report is the whole log's either way."""
    pairs = demo / "pairs" / "train"
    data = load_pairs(pairs)
    perfect = oracle(pairs, tmp_path / "oracle.parquet")
    update(pairs, perfect, tmp_path / "offline", progress=False)
    code = (
        CliRunner()
        .invoke(
            app,
            ["update", "--pairs", str(pairs), "--pred", str(perfect), "--out", str(tmp_path / "online"), "--online"],
        )
        .exit_code
    )
    assert code == 0 and "`predictions.parquet` is online" in (tmp_path / "online" / "update.md").read_text()
    assert "is online" not in (tmp_path / "offline" / "update.md").read_text()
    assert (tmp_path / "online" / "changes.geojson").read_bytes() == (
        tmp_path / "offline" / "changes.geojson"
    ).read_bytes()

    def frames_of(folder: Path) -> list[FrameElements]:
        return _per_frame([read_predictions(folder / "predictions.parquet", data.frames).elements])

    offline, online = frames_of(tmp_path / "offline"), frames_of(tmp_path / "online")
    prior, truth = _per_frame([passthrough(data.prior)]), _per_frame([data.target])
    firsts = [int(np.argmax(data.log_of_frame == i)) for i in range(len(data.log_ids))]
    lasts = [int(len(data.frames) - 1 - np.argmax(data.log_of_frame[::-1] == i)) for i in range(len(data.log_ids))]
    assert all(_same(online[f], prior[f]) for f in firsts)
    assert all(_same(online[f], offline[f]) for f in lasts)
    assert sum(not _same(online[f], offline[f]) for f in range(len(data.frames))) > 0  # earlier frames know less
    cut = [firsts[i] + (lasts[i] - firsts[i]) // 4 for i in data.log_of_frame]  # per frame: a quarter into its log
    garbled = [prior[f] if f > cut[f] else truth[f] for f in range(len(data.frames))]
    write_predictions(tmp_path / "garbled.parquet", data.frames, FrameElements.concatenate_frames(garbled))
    update(pairs, tmp_path / "garbled.parquet", tmp_path / "later", FusionConfig(online=True), progress=False)
    later = frames_of(tmp_path / "later")
    assert all(_same(later[f], online[f]) for f in range(len(data.frames)) if f <= cut[f])
    assert any(not _same(later[f], online[f]) for f in range(len(data.frames)) if f > cut[f])


def test_a_reviewer_keeps_a_detected_insertion_and_synth_accepts_it(demo: Path, tmp_path: Path) -> None:
    pairs = demo / "pairs" / "train"
    out = tmp_path / "update"
    update(pairs, oracle(pairs, tmp_path / "o.parquet"), out, progress=False)
    doc = json.loads((out / "changes.geojson").read_text())
    kept = [f for f in doc["features"] if f["properties"]["change"] == "inserted"]
    assert kept
    (tmp_path / "kept.geojson").write_text(json.dumps({**doc, "features": kept}))
    # The maintainer's stale map lacks the detected crossing: prepare the logs from their stale maps, then edit.
    dataset = PairsDataset(pairs)
    root = tmp_path / "stale_logs"
    for log_id in {f["properties"]["log_id"] for f in kept}:
        name, text, _ = stale_map_text(dataset, log_id)
        with_map(dataset.data().log_dir(log_id), text, name, root / log_id)
    prepare(root, tmp_path / "stale_ds", progress=False)
    edits = read_edits([tmp_path / "kept.geojson"], PreparedDataset(tmp_path / "stale_ds"))
    assert len(edits) == len(kept)
    (tmp_path / "all.geojson").write_text(json.dumps(doc))
    if len(kept) < len(doc["features"]):  # a detected deletion is no edit: the reviewer removes it
        with pytest.raises(DataError, match="remove other features"):
            read_edits([tmp_path / "all.geojson"], PreparedDataset(tmp_path / "stale_ds"))


def test_real_fixture_logs_with_synthetic_changes_round_trip(prepared: Path, tmp_path: Path) -> None:
    log = AV2_LOG_IDS[0]
    dataset = PreparedDataset(prepared)
    pose = dataset.frames(log, ["city_SE3_ego"])["city_SE3_ego"][0].as_py()
    x, y = pose[3] + 8.0, pose[7]
    square = [[x, y - 5], [x + 3, y - 5], [x + 3, y + 5], [x, y + 5]]
    edit = {
        "type": "FeatureCollection",
        "frame": "city",
        "features": [
            {
                "type": "Feature",
                "properties": {"log_id": log, "change": "insert_crossing"},
                "geometry": {"type": "Polygon", "coordinates": [square]},
            }
        ],
    }
    (tmp_path / "edit.geojson").write_text(json.dumps(edit))
    synthesize(prepared, tmp_path / "pairs", edits=[tmp_path / "edit.geojson"], progress=False)
    pairs = tmp_path / "pairs"
    out = tmp_path / "update"
    summary = update(pairs, oracle(pairs, tmp_path / "o.parquet"), out, progress=False)
    truth = PairsDataset(pairs).changes().to_pylist()
    accepted = [c for c in summary.changes if c.accepted]
    assert len(truth) >= 4 and sorted((c.log_id, c.change.noun) for c in accepted) == sorted(
        (r["log_id"], r["type"]) for r in truth
    )
    check_round_trip(pairs, out, tmp_path)


def segment_types(log_dir: Path, tmp: Path) -> dict[int, tuple[int, int]]:
    """Each AV2 lane segment of a log folder → its (left, right) boundary type as prepare converts it."""
    summary = prepare(log_dir, tmp, progress=False)
    assert not summary.failed, summary.failed[0].reason
    elements = PreparedDataset(tmp).map_elements(summary.results[0].log_id)
    return {
        lane_id: (int(elements.left_type[k]), int(elements.right_type[k]))
        for k in np.nonzero(elements.kind == LANE)[0]
        for lane_id in elements.source_ids[k]
    }


def test_marking_changes_fuse_and_are_written_to_the_map(prepared: Path, tmp_path: Path) -> None:
    """Real fixture logs with flipped lane boundaries: perfect predictions give exactly the labelled marking changes
    (element and sides) seen in enough frames, the stale map prepares into the pairs' stale types, and the updated
    map into the current map's types on every AV2 lane segment (a line's copy seen in one frame is retyped with
    it), with every byte outside the `lane_segments` layer kept."""
    pairs = tmp_path / "pairs"
    synthesize(prepared, pairs, SynthConfig(deletions_per_log=0, flips_per_log=2), progress=False)
    out = tmp_path / "update"
    summary = update(pairs, oracle(pairs, tmp_path / "o.parquet"), out, progress=False)
    assert not summary.failed
    dataset = PairsDataset(pairs)
    truth = [r for r in dataset.changes().to_pylist() if r["type"] == "marking"]
    accepted = [c for c in summary.changes if c.accepted]
    seen = [r for r in truth if r["frames_visible"] >= FusionConfig().min_frames]  # one frame is too few to accept
    assert len(seen) >= 4 and {c.change for c in accepted} == {Change.MARKING}
    assert sorted((c.log_id, c.element_id, c.changed_sides) for c in accepted) == sorted(
        (r["log_id"], r["element_id"], r["changed_sides"]) for r in seen
    )
    for log_id in sorted({r["log_id"] for r in truth}):
        log_dir = dataset.data().log_dir(log_id)
        name, stale, _ = stale_map_text(dataset, log_id)
        (updated,) = (out / "maps" / log_id).glob("log_map_archive_*.json")
        new = updated.read_text()
        s, n = top_level_spans(stale, "stale"), top_level_spans(new, "new")
        assert stale[: s["lane_segments"][0]] == new[: n["lane_segments"][0]]
        assert stale[s["lane_segments"][1] :] == new[n["lane_segments"][1] :]
        stale_map = dataset.map_elements(log_id)
        want_stale = {
            i: (int(stale_map.left_type[k]), int(stale_map.right_type[k]))
            for k in np.nonzero(stale_map.kind == LANE)[0]
            for i in stale_map.source_ids[k]
        }
        got_stale = segment_types(with_map(log_dir, stale, name, tmp_path / "s" / log_id), tmp_path / f"ds-s-{log_id}")
        got_new = segment_types(with_map(log_dir, new, name, tmp_path / "n" / log_id), tmp_path / f"ds-n-{log_id}")
        current = segment_types(log_dir, tmp_path / f"ds-c-{log_id}")
        assert got_stale == want_stale and got_stale != current
        # A line too briefly seen (every copy in fewer than min_frames frames) keeps its stale type.
        row = {int(e): k for k, e in enumerate(stale_map.element_id)}
        copies = shared_copies(stale_map)
        unseen = {r["element_id"] for r in truth if r["log_id"] == log_id}
        for r in seen:
            if r["log_id"] == log_id:
                for side in (0, 1):
                    unseen -= {int(stale_map.element_id[e]) for e, _ in copies.get((row[r["element_id"]], side), [])}
        kept = {i for e in unseen for i in stale_map.source_ids[row[e]]}
        assert got_new == {i: want_stale[i] if i in kept else t for i, t in current.items()}
    doc = json.loads((out / "changes.geojson").read_text())
    assert {f["properties"]["change"] for f in doc["features"]} == {"marking"}
    assert all("→" in f["properties"]["retyped"] for f in doc["features"])
    assert "marking (" in (out / "update.md").read_text()
    # The picture draws the retyped boundaries orange (#ff8c00), and nothing in the deletion red.
    picture = show_update(out, accepted[0].log_id, tmp_path / "pictures")
    img = np.asarray(Image.open(picture).convert("RGB")).astype(int)
    orange = (img[..., 0] > 200) & (np.abs(img[..., 1] - 140) < 30) & (img[..., 2] < 60)
    red = (img[..., 0] > 180) & (img[..., 1] < 80) & (img[..., 2] < 80)
    assert orange.sum() > 20 and red.sum() == 0
    # Event-level evaluation (j) counts them.
    report = evaluate(pairs, tmp_path / "o.parquet", tmp_path / "r", progress=False, update_dir=out)
    (j,) = [r for r in report.rows if r.strategy == "j" and r.change == "marking" and r.object == "lane"]
    assert (j.metrics["tp"], j.metrics["fp"], j.metrics["fn"]) == (len(seen), 0, len(truth) - len(seen))
    # The updated map seen from every frame: each retyped piece has the current map's types, labelled marking.
    data = load_pairs(pairs)
    fused = read_predictions(out / "predictions.parquet", data.frames).elements
    marked = np.nonzero(fused.flagged(Change.MARKING))[0]
    assert len(marked) > 0
    target_frame, fused_frame = data.target.frame_index(), fused.frame_index()
    for k in marked:
        same = np.nonzero(target_frame == fused_frame[k])[0]
        match = same[np.all(np.abs(data.target.points[same] - fused.points[k]) < 1e-4, axis=(1, 2, 3))]
        assert len(match) == 1 and data.target.change[match[0]] == Change.MARKING
        assert (fused.left_type[k], fused.right_type[k]) == (
            data.target.left_type[match[0]],
            data.target.right_type[match[0]],
        )


def test_marking_votes_and_new_types_known_answer() -> None:
    """A lane whose left boundary the stale map calls solid, seen in 3 frames: two flag a marking change and
    predict it dashed, one does not. Its sides and new types come from the flagging frames; a prediction that
    keeps the types gives a change without a side, which is never written."""
    lane = crossing(10, 0, length=10, width=3.5)
    prior = replace(_frames([[lane]] * 3, [[(0, 0)]] * 3), kind=np.zeros(3, np.int8), left_type=np.ones(3, np.int8))
    pred = replace(prior, left_type=np.array([2, 2, 1], np.int8))
    pred = replace(pred, p_change=probabilities(3, p_marking=np.array([0.9, 0.8, 0.1], np.float32)))
    stale = MapElements(
        element_id=np.array([42]),
        kind=np.zeros(1, np.int8),
        left_type=np.ones(1, np.int8),
        right_type=np.zeros(1, np.int8),
        is_intersection=np.zeros(1, bool),
        lane_type=np.array(["VEHICLE"], object),
        source_ids=[[42]],
        successors=[[]],
        offsets=np.array([0, 10]),
        left=lane[1],
        right=lane[2],
    )
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    (change,) = fuse_log("log", np.arange(3), poses, prior, np.full(3, 42), pred, stale, (25.0, 25.0), FusionConfig())
    assert change.change == Change.MARKING and change.accepted and change.frames_seen == 2
    assert change.changed_sides == LEFT_SIDE and change.new_types == (2, 0) and abs(change.confidence - 0.6) < 1e-6
    kept = replace(pred, left_type=np.ones(3, np.int8))
    (change,) = fuse_log("log", np.arange(3), poses, prior, np.full(3, 42), kept, stale, (25.0, 25.0), FusionConfig())
    assert change.accepted and change.changed_sides == 0
    assert marking_boundaries(stale, [change]) == {}
    # A tie between the flagging frames keeps the stale type, whichever it is.
    for stale_type, other in ((2, 1), (1, 2)):
        tied = replace(pred, left_type=np.array([other, stale_type, 0], np.int8))
        (change,) = fuse_log(
            "log",
            np.arange(3),
            poses,
            prior,
            np.full(3, 42),
            tied,
            replace(stale, left_type=np.int8([stale_type])),
            (25.0, 25.0),
            FusionConfig(),
        )
        assert change.changed_sides == 0 and change.new_types == (stale_type, 0)


def test_retyped_mark_gives_the_new_type_on_every_mark_and_side() -> None:
    for mark in LaneMarkType:
        for side in ("left", "right"):
            for new_type in BOUNDARY_TYPES:
                got = retyped_mark(mark, side, new_type)
                assert boundary_type(got, side) == new_type
                if new_type == boundary_type(mark, side):
                    assert got == mark
                elif new_type and mark.value.endswith("YELLOW"):
                    assert got.value.endswith("YELLOW")  # the colour stays
    assert retyped_mark(LaneMarkType.DOUBLE_SOLID_YELLOW, "left", 2) == LaneMarkType.DOUBLE_DASH_YELLOW
    with pytest.raises(ValueError, match="boundary type"):
        retyped_mark(LaneMarkType.SOLID_WHITE, "left", 3)


def _frames(points_per_frame: list[list[np.ndarray]], flags: list[list[tuple[float, float]]]) -> FrameElements:
    sizes = [len(p) for p in points_per_frame]
    n = sum(sizes)
    pts = np.concatenate([np.stack(p) for p in points_per_frame if p]) if n else np.zeros((0, 3, 10, 3))
    ins = np.array([f[0] for fs in flags for f in fs], np.float32)
    dele = np.array([f[1] for fs in flags for f in fs], np.float32)
    return FrameElements(
        frame_offsets=np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        kind=np.full(n, PED_CROSSING, np.int8),
        points=pts,
        left_type=np.zeros(n, np.int8),
        right_type=np.zeros(n, np.int8),
        score=np.ones(n, np.float32),
        p_change=probabilities(n, p_insert=ins, p_delete=dele),
        changed_sides=np.zeros(n, np.int8),
    )


def crossing(x: float, y: float, length: float = 6.0, width: float = 3.0) -> np.ndarray:
    t = np.linspace(-length / 2, length / 2, 10)
    left = np.stack([np.full(10, x - width / 2), y + t, np.zeros(10)], 1)
    right = np.stack([np.full(10, x + width / 2), y + t, np.zeros(10)], 1)
    return np.stack([(left + right) / 2, left, right])


def test_fusion_known_answer() -> None:
    """Four frames, the ego still at the origin: a crossing ahead is flagged inserted in 3 of the 4 frames (0.9,
    0.8, 0.7; unflagged 0.2 in the last), a second one once (0.6). Mean votes: 0.65 (accepted) and 0.15."""
    a, b = crossing(10, 0), crossing(-10, 5)
    pred = _frames([[a], [a], [a, b], [a]], [[(0.9, 0)], [(0.8, 0)], [(0.7, 0), (0.6, 0)], [(0.2, 0)]])
    poses = np.repeat(np.eye(4)[None], 4, axis=0)
    empty = _frames([[], [], [], []], [[], [], [], []])
    from exelmap.synth.changes import polygon_crossing

    stale = polygon_crossing(np.array([[0.0, 40, 0], [3, 40, 0], [3, 46, 0], [0, 46, 0]]), 7)
    fused = fuse_log(
        "log", np.arange(4) * 10, poses, empty, np.zeros(0, np.int64), pred, stale, (25.0, 25.0), FusionConfig()
    )
    by_frames = sorted(fused, key=lambda c: -c.frames_seen)
    first, second = by_frames
    assert first.change == Change.INSERTED and first.frames_seen == 3 and first.frames_visible == 4
    assert first.confidence == pytest.approx((0.9 + 0.8 + 0.7 + 0.2) / 4) and first.accepted
    assert second.frames_seen == 1 and second.confidence == pytest.approx(0.6 / 4) and not second.accepted
    assert [t for t, _ in first.votes] == [0, 10, 20, 30]


# One forward camera 1.6 m above the ego origin (the ground at z = 0 here), 640 × 480 pixels, f = 500.
FORWARD_CAMERA = {
    "K": [500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0],
    "ego_SE3_cam": [0.0, 0.0, 1.0, 1.5, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.6, 0.0, 0.0, 0.0, 1.0],
    "width": 640,
    "height": 480,
}


def _projected_area(element: np.ndarray) -> float:
    """The exact image area of a flat element `(3, P, 3)` (ego frame) in `FORWARD_CAMERA`: its corners projected."""
    corners = np.stack([element[1, 0], element[1, -1], element[2, -1], element[2, 0]])
    depth, right, down = corners[:, 0] - 1.5, -corners[:, 1], 1.6 - corners[:, 2]
    uv = np.stack([500 * right / depth + 320, 500 * down / depth + 240], 1)
    return float(shapely.Polygon(uv).area)


def test_image_area_is_the_elements_area_in_the_image() -> None:
    """A crossing's pixels in a camera, against its corners projected exactly: near and far, and none behind the
    camera or under the car, where the camera does not look."""
    rigs = Rigs.from_records([[FORWARD_CAMERA]])
    assert rigs is not None and Rigs.from_records([[], []]) is None
    identity = np.eye(4)[None]
    for x in (8.0, 12.0, 24.0):
        element = crossing(x, 0.0, length=4.0, width=3.0)
        assert image_area(element, identity, rigs)[0] == pytest.approx(_projected_area(element), rel=0.01), x
    near, far = (image_area(crossing(x, 0.0), identity, rigs)[0] for x in (8.0, 24.0))
    assert far < near / 15  # about (8 / 24)³ once foreshortened
    assert image_area(crossing(-10.0, 0.0), identity, rigs)[0] == 0.0  # behind the camera
    assert image_area(crossing(1.0, 0.0, width=1.0), identity, rigs)[0] == 0.0  # under the car: below the image


def test_votes_weigh_what_each_frame_sees() -> None:
    """A crossing inserted 10 m ahead of the first two frames, flagged there (0.9); the ego then backs away, 24 m from
    it for four frames that do not detect it (votes 0). Counted alike the mean vote is 0.3 (rejected); weighed by
    what the camera sees of it, the far frames count about a fifteenth each and the change is accepted. A frame
    without camera records makes every frame count alike; without `weigh_by_view` too."""
    a = crossing(10, 0)
    pred = _frames([[a], [a], [], [], [], []], [[(0.9, 0)], [(0.9, 0)], [], [], [], []])
    poses = np.repeat(np.eye(4)[None], 6, axis=0)
    poses[2:, 0, 3] = -14.0
    empty = _frames([[]] * 6, [[]] * 6)
    from exelmap.synth.changes import polygon_crossing

    stale = polygon_crossing(np.array([[0.0, 40, 0], [3, 40, 0], [3, 46, 0], [0, 46, 0]]), 7)

    def fused(rigs: Rigs | None, config: FusionConfig | None = None) -> FusedChange:
        (change,) = fuse_log(
            "log",
            np.arange(6) * 10,
            poses,
            empty,
            np.zeros(0, np.int64),
            pred,
            stale,
            (25.0, 25.0),
            config or FusionConfig(),
            rigs,
        )
        return change

    weighed = fused(Rigs.from_records([[FORWARD_CAMERA]] * 6))
    far = (_projected_area(crossing(24, 0)) / _projected_area(crossing(10, 0)),) * 4
    assert weighed.weights[:2] == [1.0, 1.0]
    assert weighed.weights[2:] == pytest.approx(far, rel=0.05)
    assert weighed.confidence == pytest.approx(1.8 / (2 + sum(weighed.weights[2:]))) and weighed.accepted
    assert FusedChange.from_record(weighed.to_record()).weights == pytest.approx(weighed.weights, abs=1e-6)
    for alike in (
        fused(Rigs.from_records([[FORWARD_CAMERA]] * 5 + [[]])),
        fused(None),
        fused(Rigs.from_records([[FORWARD_CAMERA]] * 6), FusionConfig(weigh_by_view=False)),
    ):
        assert alike.weights == [] and alike.confidence == pytest.approx(0.3) and not alike.accepted
    record = weighed.to_record()
    del record["vote_weights"]  # a record of an earlier version: its votes counted alike
    assert FusedChange.from_record(record).weights == []


def test_fused_crossing_is_robust_to_noisy_and_cut_detections() -> None:
    """A crossing inserted at x = 10 m, y 22–28 m (city frame). From the origin the field of view (±25 m) cuts it at
    y = 25 in 4 frames; from y = 5 it is seen whole in 4 more, each detection with 0.2 m of noise on every point and
    one of them 3 m too long. The fused crossing takes its far end from the whole views only, and the medians
    ignore the long one: every corner within 0.3 m of the truth."""
    rng = np.random.default_rng(0)
    truth = crossing(10, 25)
    cut = truth.copy()
    cut[:, :, 1] = np.linspace(22, 25, 10)[None]  # the piece inside the view from the origin
    views = [cut + rng.normal(0, 0.2, cut.shape) for _ in range(4)]
    ego = [truth - [0, 5, 0] + rng.normal(0, 0.2, truth.shape) for _ in range(4)]
    ego[1][:, :, 1] = np.linspace(17, 26, 10)[None]  # 3 m too long
    for v in views:
        v[:, -1, 1] = 25.0  # prepare-like: the cut end lies on the field-of-view edge
    poses = np.repeat(np.eye(4)[None], 8, axis=0)
    poses[4:, 1, 3] = 5.0
    pred = _frames([[v] for v in views + ego], [[(0.9, 0)]] * 8)
    empty = _frames([[]] * 8, [[]] * 8)
    from exelmap.synth.changes import polygon_crossing

    stale = polygon_crossing(np.array([[-20.0, -20, 0], [-17, -20, 0], [-17, -14, 0], [-20, -14, 0]]), 7)
    (fused,) = fuse_log(
        "log", np.arange(8), poses, empty, np.zeros(0, np.int64), pred, stale, (25.0, 25.0), FusionConfig()
    )
    assert fused.change == Change.INSERTED and fused.accepted and fused.frames_seen == 8
    corners = fused.points[1:][:, [0, -1], :2].reshape(-1, 2)
    want = truth[1:][:, [0, -1], :2].reshape(-1, 2)
    assert np.abs(np.sort(corners, axis=0) - np.sort(want, axis=0)).max() < 0.3


def test_fused_crossing_keeps_its_edge_directions_and_a_simple_outline() -> None:
    """Six detections of one crossing, 0.8 m apart along the road, whose two edges each lean by up to 12 degrees,
    each its own way, and one drawn turned by 90 degrees (its edges along the road): the fused crossing's edges run
    within 5 degrees of the truth's, its outline is a simple polygon (no bowtie for the AV2 map), and its corners
    lie near the truth."""
    rng = np.random.default_rng(1)
    truth = crossing(10, 0)

    def lean(edge: np.ndarray, degrees: float) -> np.ndarray:
        a = np.radians(degrees)
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        out = edge.copy()
        out[:, :2] = (edge[:, :2] - edge[:, :2].mean(0)) @ rot.T + edge[:, :2].mean(0)
        return out

    views = []
    for k in range(6):
        shift = np.array([0.8 * (k % 2) - 0.4, 0, 0])
        left, right = lean(truth[1] + shift, rng.uniform(-12, 12)), lean(truth[2] + shift, rng.uniform(-12, 12))
        views.append(np.stack([(left + right) / 2, left, right]))
    turned = np.stack([np.stack([np.linspace(8.6, 11.4, 10), np.full(10, y), np.zeros(10)], 1) for y in (0, 3, -3)])
    pred = _frames([[v] for v in [*views, turned]], [[(0.9, 0)]] * 7)
    poses = np.repeat(np.eye(4)[None], 7, axis=0)
    empty = _frames([[]] * 7, [[]] * 7)
    from exelmap.synth.changes import polygon_crossing

    stale = polygon_crossing(np.array([[0.0, 40, 0], [3, 40, 0], [3, 46, 0], [0, 46, 0]]), 7)
    (fused,) = fuse_log(
        "log", np.arange(7), poses, empty, np.zeros(0, np.int64), pred, stale, (25.0, 25.0), FusionConfig()
    )
    left, right = fused.points[1, :, :2], fused.points[2, :, :2]
    for edge in (left, right):
        run = edge[-1] - edge[0]
        assert np.degrees(np.arccos(abs(run[1]) / np.linalg.norm(run))) < 5  # the truth's edges run along y
    assert shapely.Polygon(np.concatenate([left, right[::-1]])).is_valid
    corners = fused.points[1:][:, [0, -1], :2].reshape(-1, 2)
    want = truth[1:][:, [0, -1], :2].reshape(-1, 2)
    assert np.abs(np.sort(corners, axis=0) - np.sort(want, axis=0)).max() < 0.5


def test_fused_crossing_keeps_its_width_when_views_lie_apart_along_the_road() -> None:
    """A 3 m wide crossing seen in six frames, its detections up to 2.4 m apart along the road (over half its width)
    and every other one with its sides named the other way round: the fused edges stay 3 m apart. (Telling a
    swapped piece by which edge of the largest one lies nearer put both fused edges in the middle.)"""
    truth = crossing(10, 0)
    views = []
    for k, shift in enumerate((0.0, 1.6, -0.8, 2.4, 0.8, -1.6)):
        view = truth + [shift, 0.0, 0.0]
        views.append(view[[0, 2, 1]] if k % 2 else view)
    pred = _frames([[v] for v in views], [[(0.9, 0)]] * 6)
    poses = np.repeat(np.eye(4)[None], 6, axis=0)
    empty = _frames([[]] * 6, [[]] * 6)
    from exelmap.synth.changes import polygon_crossing

    stale = polygon_crossing(np.array([[0.0, 40, 0], [3, 40, 0], [3, 46, 0], [0, 46, 0]]), 7)
    (fused,) = fuse_log(
        "log", np.arange(6), poses, empty, np.zeros(0, np.int64), pred, stale, (25.0, 25.0), FusionConfig()
    )
    width = np.abs(fused.points[2, :, 0] - fused.points[1, :, 0])
    assert np.allclose(width, 3.0, atol=0.3), width
    assert fused.outline().area == pytest.approx(18.0, rel=0.15)


def test_split_detections_of_one_crossing_are_merged() -> None:
    """Six frames, the ego still: one crossing detected alternately at x = 10 and 1.6 m further (each overlapping
    the other by 0.47 of its area, under `assoc_overlap`, so association starts a second hypothesis), and a second
    crossing at x = 20. Without merging each half of the first gets a vote in half the frames (0.3: rejected);
    merged, it is one crossing flagged in all six, beside the other one, which stays apart."""
    one = [crossing(10 + 1.6 * (f % 2), 0) for f in range(6)]
    pred = _frames([[a, crossing(20, 0)] for a in one], [[(0.6, 0), (0.7, 0)]] * 6)
    poses = np.repeat(np.eye(4)[None], 6, axis=0)
    empty = _frames([[]] * 6, [[]] * 6)
    from exelmap.synth.changes import polygon_crossing

    stale = polygon_crossing(np.array([[0.0, 40, 0], [3, 40, 0], [3, 46, 0], [0, 46, 0]]), 7)

    def fuse(config: FusionConfig) -> list:
        return fuse_log("log", np.arange(6), poses, empty, np.zeros(0, np.int64), pred, stale, (25.0, 25.0), config)

    merged = sorted(fuse(FusionConfig()), key=lambda c: c.points[0, :, 0].mean())
    assert [c.accepted for c in merged] == [True, True]
    assert [c.frames_seen for c in merged] == [6, 6]
    assert merged[0].confidence == pytest.approx(0.6) and merged[1].confidence == pytest.approx(0.7)
    assert 10 < merged[0].points[0, :, 0].mean() < 11.6 and merged[1].points[0, :, 0].mean() == pytest.approx(20)
    split = fuse(FusionConfig(merge_overlap=1.0, fragment_overlap=1.0))  # only identical outlines merge: it stays
    assert sorted(round(c.confidence, 6) for c in split) == [0.3, 0.3, 0.7]
    assert sum(c.accepted for c in split) == 1


def test_a_crossing_seen_in_part_at_an_angle_is_one_crossing() -> None:
    """Six frames, the ego still: a crossing at x = 10 (edges along y) detected whole in four frames and, in two,
    as a piece with its edges drawn along x (the model's view of its near end). The piece overlaps the crossing by
    0.375 of its area: under `assoc_overlap`, and at 90 degrees, so the parallel merge leaves it apart. Apart
    (`fragment_overlap` 1), neither half reaches a mean vote of 0.5; as the one crossing it is (an overlap above
    `fragment_overlap`, which the real AV2 maps' crossings do not reach at their corners), it is flagged in all six
    frames, and keeps the whole detections' outline."""
    whole = crossing(10, 0)
    t = np.linspace(6, 12, 10)  # 6 m along x, 2 m across: its long axis is x
    piece = np.stack([np.stack([t, np.full(10, y), np.zeros(10)], 1) for y in (2.5, 1.5, 3.5)])
    pred = _frames([[whole]] * 4 + [[piece]] * 2, [[(0.7, 0)]] * 6)
    poses = np.repeat(np.eye(4)[None], 6, axis=0)
    empty = _frames([[]] * 6, [[]] * 6)
    from exelmap.synth.changes import polygon_crossing

    stale = polygon_crossing(np.array([[0.0, 40, 0], [3, 40, 0], [3, 46, 0], [0, 46, 0]]), 7)

    def fuse(config: FusionConfig) -> list:
        return fuse_log("log", np.arange(6), poses, empty, np.zeros(0, np.int64), pred, stale, (25.0, 25.0), config)

    apart = fuse(FusionConfig(fragment_overlap=1.0))
    assert len(apart) == 2 and not any(c.accepted for c in apart)
    fused = fuse(FusionConfig())
    assert len(fused) == 1 and fused[0].accepted and fused[0].frames_seen == 6
    assert fused[0].confidence == pytest.approx(0.7)
    assert np.abs(fused[0].points - whole).max() < 1e-6


def test_crossings_of_a_real_map_that_meet_at_corners_stay_apart(fixtures: Path) -> None:
    """The real AV2 log 7fab2350's 11 crossings, each detected as inserted in two frames: at the intersection's
    corners 9 pairs of them overlap (by up to 0.12 of the smaller one, at 55-90 degrees), so an overlap alone would
    merge them; every one stays its own accepted crossing, in its own place."""
    log = fixtures / "av2" / "sensor" / "val" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
    static = ArgoverseStaticMap.from_json(next((log / "map").glob("log_map_archive_*.json")))
    t = np.linspace(0, 1, 10)[:, None]
    real = []
    for pc in static.vector_pedestrian_crossings.values():
        left, right = (e.xyz[0] + t * (e.xyz[-1] - e.xyz[0]) for e in (pc.edge1, pc.edge2))
        real.append(np.stack([(left + right) / 2, left, right]))
    centre = np.concatenate(real).reshape(-1, 3).mean(axis=0)
    poses = np.repeat(np.eye(4)[None], 2, axis=0)
    poses[:, :3, 3] = centre
    ego = [r - centre for r in real]
    pred = _frames([ego, ego], [[(0.9, 0)] * len(real)] * 2)
    empty = _frames([[], []], [[], []])
    from exelmap.synth.changes import polygon_crossing

    stale = polygon_crossing(np.array([[0.0, 0, 0], [3, 0, 0], [3, 6, 0], [0, 6, 0]]) + centre + 500, 7)
    fused = fuse_log(
        "log", np.arange(2), poses, empty, np.zeros(0, np.int64), pred, stale, (200.0, 200.0), FusionConfig()
    )
    assert len(fused) == len(real) == 11 and all(c.accepted for c in fused)
    found = np.stack([c.points[1:, :, :2].mean(axis=(0, 1)) for c in fused])
    want = np.stack([r[1:, :, :2].mean(axis=(0, 1)) for r in real])
    assert np.abs(np.sort(found, axis=0) - np.sort(want, axis=0)).max() < 1e-6


def test_deletion_evidence_only_from_frames_that_see_the_element() -> None:
    """A stale crossing in the prior of frames 0-2 (it left the view in frame 3): flagged deleted in 2 of them."""
    a = crossing(10, 0)
    prior = _frames([[a], [a], [a], []], [[(0, 0)], [(0, 0)], [(0, 0)], []])
    pred = _frames([[a], [a], [a], []], [[(0, 0.9)], [(0, 0.8)], [(0, 0.1)], []])
    from exelmap.synth.changes import polygon_crossing

    corners = np.array([[8.5, -3, 0], [11.5, -3, 0], [11.5, 3, 0], [8.5, 3, 0]])
    stale = polygon_crossing(corners, 42)
    poses = np.repeat(np.eye(4)[None], 4, axis=0)
    (change,) = fuse_log("log", np.arange(4), poses, prior, np.full(3, 42), pred, stale, (25.0, 25.0), FusionConfig())
    assert change.change == Change.DELETED and change.element_id == 42
    assert change.frames_visible == 3 and change.frames_seen == 2
    assert change.confidence == pytest.approx((0.9 + 0.8 + 0.1) / 3) and change.accepted


def test_event_matching_known_answer() -> None:
    box = crossing(0, 0)
    events = truth_events(
        [
            {"log_id": "a", "type": "insertion", "kind": 1, "polygon": _ring(box)},
            {"log_id": "a", "type": "deletion", "kind": 1, "polygon": _ring(crossing(20, 0))},
        ]
    )
    hit = FusedChange("a", Change.INSERTED, 1, -1, box + np.array([0.5, 0, 0]), confidence=0.9, accepted=True)
    wrong_log = FusedChange("b", Change.INSERTED, 1, -1, box, confidence=0.8, accepted=True)
    wrong_type = FusedChange("a", Change.DELETED, 1, 3, box, confidence=0.7, accepted=True)
    rejected = FusedChange("a", Change.DELETED, 1, 4, crossing(20, 0), confidence=0.2, accepted=False)
    rows = {(r.change, r.object): r.metrics for r in event_rows([hit, wrong_log, wrong_type, rejected], events)}
    ins = rows[("insertion", "ped_crossing")]
    assert (ins["tp"], ins["fp"], ins["fn"]) == (1, 1, 0) and ins["precision"] == 0.5 and ins["recall"] == 1.0
    assert ins["loc_error_m"] == pytest.approx(0.5)
    dels = rows[("deletion", "ped_crossing")]
    assert (dels["tp"], dels["fp"], dels["fn"]) == (0, 1, 1) and dels["f1"] == 0.0
    assert rows[("all", "ped_crossing")]["recall"] == 0.5
    assert rows[("all", "lane")]["precision"] is None and rows[("all", "lane")]["recall"] is None


def _ring(points: np.ndarray) -> list[float]:
    ring = np.concatenate([points[1], points[2][::-1], points[1][:1]])
    return ring.reshape(-1).tolist()


def test_bad_input_gives_one_line_and_writes_nothing(demo: Path, tmp_path: Path) -> None:
    pairs, other = demo / "pairs" / "train", demo / "pairs" / "val"
    runner = CliRunner()
    foreign = oracle(other, tmp_path / "other.parquet")  # frames not in these pairs
    empty = tmp_path / "empty.parquet"
    data = load_pairs(pairs)
    write_predictions(empty, [], data.target.take(np.zeros(0, np.int64), np.zeros(0, np.int64)))
    cases = [
        (["--pred", str(foreign)], "frames not in the pairs", 1),
        (["--pred", str(empty)], "no prediction for any frame", 1),
        (["--pred", str(oracle(pairs, tmp_path / "o.parquet")), "--min-frames", "0"], "min_frames", 2),
    ]
    for args, needle, code in cases:
        result = runner.invoke(app, ["update", "--pairs", str(pairs), "--out", str(tmp_path / "u"), *args, "--quiet"])
        assert result.exit_code == code and needle in result.output, result.output
        assert result.output.count("error: ") == 1 and "Traceback" not in result.output
    assert not (tmp_path / "u").exists()
    with pytest.raises(UsageError, match="is the input"):
        update(pairs, tmp_path / "o.parquet", pairs, progress=False)
    # The update's own frame predictions fed back in: refused, they would be overwritten while read.
    update(pairs, tmp_path / "o.parquet", tmp_path / "u2", progress=False)
    with pytest.raises(UsageError, match="holds the input"):
        update(pairs, tmp_path / "u2" / "predictions.parquet", tmp_path / "u2", progress=False)
    assert read_predictions(tmp_path / "u2" / "predictions.parquet", data.frames).missing == []


def test_inserted_crossings_take_the_height_of_the_stale_lanes_surface() -> None:
    """Stale lanes on the plane z = 2 + 0.05 x (two lanes, x 0-40 m, y 0-7 m), a crossing detected across them with
    heights 0.3 m too low and noisy: the fused crossing lies on the plane where it is over the lanes, and keeps its
    detected heights past their edge (y > 7) and where the detection is 3 m off the surface (another level)."""
    from exelmap.update.fusion import SURFACE_SNAP_M, on_surface, road_surface

    def plane(xy: np.ndarray) -> np.ndarray:
        return 2.0 + 0.05 * xy[..., 0]

    x = np.linspace(0.0, 40.0, 9)
    bounds = [np.stack([x, np.full(9, y), plane(np.stack([x, x], 1))], 1) for y in (0.0, 3.5, 7.0)]
    lanes = MapElements(
        element_id=np.array([1, 2]),
        kind=np.array([LANE, LANE], np.int8),
        left_type=np.zeros(2, np.int8),
        right_type=np.zeros(2, np.int8),
        is_intersection=np.zeros(2, bool),
        lane_type=np.array(["VEHICLE", "VEHICLE"], dtype=object),
        source_ids=[[1], [2]],
        successors=[[], []],
        offsets=np.array([0, 9, 18]),
        left=np.concatenate([bounds[1], bounds[2]]),
        right=np.concatenate([bounds[0], bounds[1]]),
    )
    rng = np.random.default_rng(0)
    detected = crossing(20.0, 3.5, length=9.0)  # y from -1 to 8: 1 m past the lanes on each side
    detected[..., 2] = plane(detected[..., :2]) - 0.3 + rng.normal(0, 0.05, detected.shape[:2])
    fused = on_surface(detected, road_surface(lanes))
    over = (detected[..., 1] >= 0) & (detected[..., 1] <= 7)
    assert over.sum() >= 20 and (~over).sum() >= 4
    assert np.abs(fused[..., 2] - plane(fused[..., :2]))[over].max() < 1e-9
    assert np.array_equal(fused[~over], detected[~over])
    assert np.array_equal(fused[..., :2], detected[..., :2])
    below = detected.copy()
    below[..., 2] = plane(below[..., :2]) - 3 * SURFACE_SNAP_M
    assert np.array_equal(on_surface(below, road_surface(lanes)), below)
    assert road_surface(lanes.take(np.array([], np.int64))) is None
