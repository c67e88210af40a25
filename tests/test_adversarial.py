"""The adversarial user: every bad input of each class ends in one clear line and a non-zero exit, or follows a
documented rule; nothing outside `--out` is touched, no input is overwritten, corruption and stale shards are
caught by every reader, and two writers never interleave."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from exelmap.cli import app
from exelmap.data.dataset import PairsDataset, PreparedDataset, load_pairs
from exelmap.data.predictions import MAX_ELEMENTS_PER_FRAME, read_predictions
from exelmap.data.prepare import prepare
from exelmap.errors import DataError, UsageError
from exelmap.eval.baselines import write_passthrough
from exelmap.synth.pairs import SynthConfig, synthesize
from exelmap.world.town import WorldConfig, generate_log
from tests.helpers import AV2_LOG_IDS, REPO

runner = CliRunner()


def cli(*args: str) -> tuple[int, str]:
    """Exit code and stderr of an in-process CLI call; asserts that nothing looks like a traceback."""
    result = runner.invoke(app, list(args))
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    return result.exit_code, result.output


def one_line_error(code: int, text: str, *needles: str, exit_code: int | None = None) -> None:
    assert code != 0, text
    if exit_code is not None:
        assert code == exit_code, (code, text)
    lines = [ln for ln in text.strip().splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1, text
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Six generated logs, prepared and synthesised, with pass-through predictions."""
    base = tmp_path_factory.mktemp("adversarial")
    for seed in range(6):
        generate_log(base / "logs", seed, WorldConfig(render=False))
    prepare(base / "logs", base / "ds", progress=False)
    synthesize(base / "ds", base / "pairs", progress=False)
    write_passthrough(base / "pairs", base / "pred.parquet")
    return {
        "base": base,
        "logs": base / "logs",
        "ds": base / "ds",
        "pairs": base / "pairs",
        "pred": base / "pred.parquet",
    }


# --- Never touch what is not ours ------------------------------------------------------------------------------


def test_outputs_that_are_inputs_or_other_folders_are_refused(world: dict[str, Path], tmp_path: Path) -> None:
    ds, pairs, pred = world["ds"], world["pairs"], world["pred"]
    before = {name: tree(world[name]) for name in ("ds", "pairs")}
    cases = [
        (["synth", "--data", str(ds), "--out", str(ds)], "is the input"),
        (["synth", "--data", str(ds), "--out", str(ds / "maps")], "lies inside the input"),
        (["prepare", "--root", str(world["logs"]), "--out", str(pairs)], "exelmap.pairs"),
        (["prepare", "--root", str(world["logs"]), "--out", str(world["logs"] / "x")], "lies inside the input"),
        (
            ["predict", "--baseline", "passthrough", "--data", str(pairs), "--out", str(pairs / "manifest.json")],
            "input",
        ),
        (
            ["predict", "--baseline", "passthrough", "--data", str(pairs), "--out", str(ds / "manifest.json")],
            "not written",
        ),
        (["predict", "--baseline", "passthrough", "--data", str(pairs), "--out", str(tmp_path)], "is a folder"),
        (["evaluate", "--pairs", str(pairs), "--pred", str(pred), "--out", str(pairs)], "is the input"),
        (["synth", "propose", "--data", str(ds), "--out", str(ds / "manifest.json")], "input"),
    ]
    for args, needle in cases:
        one_line_error(
            *cli(*args, *(["--quiet"] if args[0] in ("synth", "prepare", "evaluate") and args[1] != "propose" else [])),
            needle,
        )
    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine")
    code, text = cli("synth", "--data", str(ds), "--out", str(a_file), "--quiet")
    one_line_error(code, text, "is not a folder")
    foreign = tmp_path / "home"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("mine")
    one_line_error(*cli("synth", "--data", str(ds), "--out", str(foreign), "--quiet"), "thesis.tex")
    assert a_file.read_text() == "mine" and (foreign / "thesis.tex").read_text() == "mine"
    assert {name: tree(world[name]) for name in ("ds", "pairs")} == before


def test_only_own_temporaries_are_removed(world: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "pairs"
    synthesize(world["ds"], out, progress=False)
    theirs = [out / ".editor.swp.tmp", out / "maps" / ".x.tmp", out / "frames" / "notes" / ".y.parquet.1.exelmap-tmp"]
    (out / "frames" / "notes").mkdir()
    ours = [out / ".manifest.json.99999.exelmap-tmp", out / "frames" / ".a.parquet.123.exelmap-tmp"]
    for p in theirs + ours:
        p.write_text("x")
    with pytest.raises(UsageError, match="does not write there"):  # a foreign file in the output's top level
        synthesize(world["ds"], out, progress=False)
    theirs[0].unlink()
    synthesize(world["ds"], out, progress=False)
    assert all(p.exists() for p in theirs[1:]) and not any(p.exists() for p in ours)


def test_log_ids_from_files_never_become_paths_outside(world: dict[str, Path], tmp_path: Path) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    crafted = tmp_path / "ds"
    shutil.copytree(world["ds"], crafted)
    manifest = json.loads((crafted / "manifest.json").read_text())
    manifest["logs"]["../../victim"] = next(iter(manifest["logs"].values()))
    (crafted / "manifest.json").write_text(json.dumps(manifest))
    one_line_error(
        *cli("synth", "--data", str(crafted), "--out", str(tmp_path / "p"), "--quiet"), "not a safe file name"
    )
    one_line_error(*cli("show", "--data", str(crafted), "--log", "../../victim", "--out", str(tmp_path / "s")), "safe")
    assert victim.read_text() == "keep me" and not (tmp_path / "p").exists()


def test_a_log_folder_with_an_overlong_or_unsafe_name_fails_alone(tmp_path: Path) -> None:
    root = tmp_path / "logs"
    generate_log(root, 0, WorldConfig(render=False))
    good = next(root.iterdir()).name
    shutil.copytree(root / good, root / ("a" * 245))
    shutil.copytree(root / good, root / "bad name!")
    summary = prepare(root, tmp_path / "ds", progress=False)
    reasons = {r.log_id: r.reason for r in summary.results if r.status == "failed"}
    assert "at most 200" in reasons["a" * 245] and "not a safe file name" in reasons["bad name!"]
    assert PreparedDataset(tmp_path / "ds").log_ids() == [good]  # the unsafe ids are not written to the manifest


# --- Validate, never coerce ------------------------------------------------------------------------------------


def _edit_file(tmp_path: Path, feature: dict, frame: str | None = None) -> Path:
    doc = {"type": "FeatureCollection", "features": [feature]} | ({"frame": frame} if frame else {})
    path = tmp_path / f"edit{len(list(tmp_path.glob('edit*')))}.geojson"
    path.write_text(json.dumps(doc))
    return path


def test_edits_are_validated_on_their_raw_values(prepared: Path, tmp_path: Path) -> None:
    from exelmap.synth.edits import city_to_wgs84

    log = AV2_LOG_IDS[0]
    dataset = PreparedDataset(prepared)
    pose = dataset.frames(log, ["city_SE3_ego"])["city_SE3_ego"][0].as_py()
    x, y = pose[3] + 8.0, pose[7]
    square = np.array([[x, y - 5], [x + 3, y - 5], [x + 3, y + 5], [x, y + 5]])
    lonlat = city_to_wgs84(square, dataset.city(log)).tolist()
    five_open = [*lonlat, [lonlat[0][0] + 2e-5, lonlat[0][1] + 1e-5]]  # 5 distinct corners, ring not closed

    def feature(coords: object, log_id: object = log) -> dict:
        props = {"log_id": log_id, "change": "insert_crossing"}
        return {"type": "Feature", "properties": props, "geometry": {"type": "Polygon", "coordinates": coords}}

    cases = {
        "open ring of 5 corners": (feature([five_open]), None, "open ring"),
        "log_id a list": (feature([lonlat], [log]), None, "log_id"),
        "coordinates a dict": (feature({"a": 1}), None, "one ring"),
        "string coordinates": (feature([[[str(a), str(b)] for a, b in lonlat]]), None, "expected 2 or 3 numbers"),
        "boolean coordinate": (feature([[[True, False], *lonlat[1:]]]), None, "expected 2 or 3 numbers"),
        "city metres as WGS84": (feature([square.tolist()]), None, "not WGS84"),
        "null position": (feature([[None, *lonlat[1:]]]), None, "position 0"),
        "a hole": (feature([lonlat, lonlat]), None, "one ring"),
    }
    for name, (feat, frame, needle) in cases.items():
        path = _edit_file(tmp_path, feat, frame)
        code, text = cli(
            "synth", "--data", str(prepared), "--out", str(tmp_path / "p"), "--edits", str(path), "--quiet"
        )
        assert code == 1, (name, text)
        one_line_error(code, text, needle, str(path))
    assert not (tmp_path / "p").exists()
    # The same square closed exactly, and in city metres, is accepted.
    closed = _edit_file(tmp_path, feature([[*lonlat, lonlat[0]]]))
    city = _edit_file(tmp_path, feature([square.tolist()]), "city")
    summary = synthesize(prepared, tmp_path / "ok", edits=[closed], progress=False)
    assert summary.total("deletions") == 1
    summary = synthesize(prepared, tmp_path / "ok2", edits=[city], progress=False)
    assert summary.total("deletions") == 1


def _rewrite_elements(src: Path, dst: Path, field: str, array_of: object) -> Path:
    """`src` predictions with one element field replaced by `array_of(original child array)`."""
    table = pq.read_table(src)
    elements = table["elements"].combine_chunks()
    struct = elements.values
    children = {name: struct.field(name) for name in struct.type.names}
    children[field] = array_of(children[field])
    new_struct = pa.StructArray.from_arrays(list(children.values()), names=list(children))
    lists = pa.ListArray.from_arrays(elements.offsets, new_struct)
    pq.write_table(table.set_column(2, "elements", lists), dst)
    return dst


def test_predictions_are_validated_before_any_cast(world: dict[str, Path], tmp_path: Path) -> None:
    pred, pairs = world["pred"], world["pairs"]
    n = len(pq.read_table(pred)["elements"].combine_chunks().values)

    def with_value(dtype: pa.DataType, value: object, others: object = 0):
        return lambda a: pa.array([value] + [others] * (n - 1), dtype)

    cases = {
        "kind int16 256": ("kind", with_value(pa.int16(), 256), "value 256 not one of 0, 1"),
        "kind null": ("kind", with_value(pa.int8(), None), "null value"),
        "kind float 1.7": ("kind", with_value(pa.float64(), 1.7, 0.0), "expected an integer"),
        "kind string": ("kind", with_value(pa.string(), "1", "0"), "expected an integer"),
        "boundary type 257": ("left_type", with_value(pa.int16(), 257), "value 257 not one of 0, 1, 2"),
        "score string": ("score", with_value(pa.string(), "high", "0.5"), "expected a number"),
        "score above 1": ("score", with_value(pa.float32(), 1.5, 0.5), "not a probability"),
        "p_marking NaN": ("p_marking", with_value(pa.float32(), float("nan"), 0.0), "not a probability"),
        "null polyline": ("centerline", lambda a: pa.array([None] + a.to_pylist()[1:], a.type), "null polyline"),
        "city coordinates": (
            "left",
            lambda a: pa.array([[v + 5000.0 for v in row] for row in a.to_pylist()], a.type),
            "from the ego",
        ),
    }
    for name, (field, mutate, needle) in cases.items():
        path = _rewrite_elements(pred, tmp_path / f"{name.replace(' ', '_')}.parquet", field, mutate)
        code, text = cli(
            "evaluate", "--pairs", str(pairs), "--pred", str(path), "--out", str(tmp_path / "r"), "--quiet"
        )
        assert code == 1, (name, text)
        one_line_error(code, text, needle, str(path))
    # `elements` not a list, and too many elements in one frame.
    table = pq.read_table(pred)
    not_list = tmp_path / "not_list.parquet"
    pq.write_table(table.set_column(2, "elements", pa.array(["x"] * table.num_rows)), not_list)
    one_line_error(
        *cli("evaluate", "--pairs", str(pairs), "--pred", str(not_list), "--out", str(tmp_path / "r")), "elements"
    )
    first = table["elements"][0].as_py()
    many = table.slice(0, 1).set_column(
        2, "elements", pa.array([[first[0]] * (MAX_ELEMENTS_PER_FRAME + 1)], table.schema.field("elements").type)
    )
    frames = load_pairs(pairs).frames
    pq.write_table(many, tmp_path / "many.parquet")
    with pytest.raises(DataError, match=f"at most {MAX_ELEMENTS_PER_FRAME}"):
        read_predictions(tmp_path / "many.parquet", frames)
    assert not (tmp_path / "r").exists()


def test_checkpoints_and_weights_that_are_not_ours(world: dict[str, Path], tmp_path: Path) -> None:
    from exelmap.model.config import PRESETS
    from exelmap.model.network import build_model, save_model

    pairs = world["pairs"]
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    model = build_model(PRESETS["tiny"])
    wrong_weights = tmp_path / "wrong.pt"
    save_model(wrong_weights, model)
    ckpt = torch.load(wrong_weights, weights_only=True)
    ckpt["model"] = {k: v[..., :1] if v.ndim else v for k, v in ckpt["model"].items()}
    torch.save(ckpt, wrong_weights)
    bad_config = tmp_path / "config.pt"
    torch.save({**ckpt, "config": {**ckpt["config"], "dim": -3}}, bad_config)
    pickled = tmp_path / "pickled.pt"
    torch.save({"config": ckpt["config"], "model": {}, "payload": Path("x")}, pickled)  # not weights-only
    for path, needle in (
        (empty, "not a readable"),
        (wrong_weights, "weights do not match"),
        (bad_config, "invalid model config"),
        (pickled, "weights-only"),
    ):
        one_line_error(
            *cli("predict", "--checkpoint", str(path), "--data", str(pairs), "--out", str(tmp_path / "p.parquet")),
            needle,
        )
    one_line_error(
        *cli(
            "train",
            "--data",
            str(pairs),
            "--out",
            str(tmp_path / "run"),
            "--steps",
            "1",
            "--backbone-weights",
            str(empty),
        ),
        "tiny backbone has no torchvision weights",
    )


def test_numeric_options_are_validated(world: dict[str, Path], tmp_path: Path) -> None:
    pairs, ds, pred = world["pairs"], world["ds"], world["pred"]
    cases = [
        (["train", "--data", str(pairs), "--out", str(tmp_path / "r"), "--steps", "0"], "steps must be at least 1"),
        (["train", "--data", str(pairs), "--out", str(tmp_path / "r"), "--steps", "5", "--epochs", "1"], "not both"),
        (["synth", "propose", "--data", str(ds), "--out", str(tmp_path / "e.geojson"), "--per-log", "-3"], "per-log"),
        (
            ["evaluate", "--pairs", str(pairs), "--pred", str(pred), "--out", str(tmp_path / "e"), "--epsilon", "2"],
            "epsilon",
        ),
        (
            ["evaluate", "--pairs", str(pairs), "--pred", str(pred), "--out", str(tmp_path / "e"), "--theta", "-1"],
            "theta",
        ),
        (["prepare", "--root", str(world["logs"]), "--out", str(tmp_path / "d"), "--rate", "-1"], "rate"),
        (
            ["predict", "--checkpoint", str(tmp_path / "m.pt"), "--data", str(pairs), "--out", str(tmp_path / "p")]
            + ["--batch-size", "0"],
            "--batch-size must be at least 1",
        ),
        (["prepare", "--root", str(world["logs"]), "--out", str(tmp_path / "d"), "--workers", "0"], "workers"),
    ]
    for args, needle in cases:
        one_line_error(*cli(*args), needle, exit_code=2)
    assert not any((tmp_path / n).exists() for n in ("r", "e", "d", "e.geojson", "p"))


def test_a_dataset_whose_every_log_failed_gives_no_empty_pairs(tmp_path: Path) -> None:
    root = tmp_path / "logs" / "broken"
    (root / "map").mkdir(parents=True)
    (root / "map" / "log_map_archive_broken____PIT_city_1.json").write_text("{")
    summary = prepare(tmp_path / "logs", tmp_path / "ds", progress=False)
    assert [r.status for r in summary.results] == ["failed"]
    one_line_error(
        *cli("synth", "--data", str(tmp_path / "ds"), "--out", str(tmp_path / "p"), "--quiet"), "no converted log"
    )
    assert not (tmp_path / "p").exists()


def test_non_utf8_manifest(world: dict[str, Path], tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(world["ds"], ds)
    (ds / "manifest.json").write_bytes(b"\xff\xfe{")
    one_line_error(*cli("synth", "--data", str(ds), "--out", str(tmp_path / "p"), "--quiet"), "unreadable manifest")


# --- Integrity ---------------------------------------------------------------------------------------------------


def _flip(path: Path, offset: int, count: int = 64) -> None:
    data = bytearray(path.read_bytes())
    for i in range(offset, min(offset + count, len(data))):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def test_corrupted_shards_are_detected_by_every_reader(world: dict[str, Path], tmp_path: Path) -> None:
    log = PairsDataset(world["pairs"]).log_ids()[0]

    def synth_cli(copy: Path) -> None:  # synth reads both prepare shards
        code, text = cli("synth", "--data", str(copy), "--out", str(copy.with_name(copy.name + "-p")), "--quiet")
        assert code == 1 and "differs from the SHA-256" in text, text

    def evaluate_cli(copy: Path) -> None:  # evaluate reads the pairs' frames
        out = copy.with_name(copy.name + "-r")
        one_line_error(
            *cli("evaluate", "--pairs", str(copy), "--pred", str(world["pred"]), "--out", str(out), "--quiet"),
            "differs from the SHA-256",
        )

    def raises(read):  # training and show read the stale map and the change list
        def check(copy: Path) -> None:
            with pytest.raises(DataError, match="differs from the SHA-256"):
                read(PairsDataset(copy))

        return check

    shards = {
        "prepare maps": ("ds", f"maps/{log}.parquet", synth_cli),
        "prepare frames": ("ds", f"frames/{log}.parquet", synth_cli),
        "pairs maps": ("pairs", f"maps/{log}.parquet", raises(lambda p: p.map_table(log))),
        "pairs frames": ("pairs", f"frames/{log}.parquet", evaluate_cli),
        "pairs changes": ("pairs", "changes.parquet", raises(lambda p: p.changes())),
    }
    for name, (folder, rel, reader) in shards.items():
        size = (world[folder] / rel).stat().st_size
        for fraction in (0.0, 0.3, 0.6, 0.9):
            copy = tmp_path / f"{folder}-{name.replace(' ', '_')}-{fraction}"
            shutil.copytree(world[folder], copy)
            _flip(copy / rel, int(size * fraction))
            reader(copy)
    # Predictions are an interchange format without a manifest: page checksums and value checks catch flips, and a
    # flip that changes nothing (e.g. in unused statistics) must read back identical.
    reference = read_predictions(world["pred"], load_pairs(world["pairs"]).frames).elements
    size = world["pred"].stat().st_size
    for fraction in np.linspace(0.0, 0.97, 12):
        copy = tmp_path / f"pred-{fraction:.2f}.parquet"
        shutil.copy(world["pred"], copy)
        _flip(copy, int(size * fraction), 16)
        try:
            got = read_predictions(copy, load_pairs(world["pairs"]).frames).elements
        except DataError:
            continue
        assert np.array_equal(got.points, reference.points) and np.array_equal(got.score, reference.score), fraction


def test_rows_dropped_or_labels_zeroed_are_detected(world: dict[str, Path], tmp_path: Path) -> None:
    pairs = tmp_path / "pairs"
    shutil.copytree(world["pairs"], pairs)
    log = PairsDataset(pairs).log_ids()[0]
    shard = pairs / "frames" / f"{log}.parquet"
    table = pq.read_table(shard)
    pq.write_table(table.slice(1), shard)  # metadata kept, one row fewer
    with pytest.raises(DataError, match="differs from the SHA-256"):
        PairsDataset(pairs).frames(log)
    # Labels zeroed, rows and metadata kept: the same hash check refuses it.
    target = table["target"].combine_chunks()
    values = target.values
    zeros = pa.array(np.zeros(len(values), np.int8))
    children = [zeros if n == "change" else values.field(n) for n in values.type.names]
    zeroed = pa.StructArray.from_arrays(children, fields=list(values.type))
    rewritten = table.set_column(
        table.schema.get_field_index("target"), "target", pa.ListArray.from_arrays(target.offsets, zeroed)
    )
    pq.write_table(rewritten.replace_schema_metadata(table.schema.metadata), shard)
    assert pq.read_table(shard).num_rows == table.num_rows
    with pytest.raises(DataError, match="differs from the SHA-256"):
        PairsDataset(pairs).frames(log)


def test_predictions_of_other_pairs_are_refused(world: dict[str, Path], tmp_path: Path) -> None:
    """The same frames with other changes (another synth seed): predictions of one are never scored on the other."""
    other = tmp_path / "other"
    synthesize(world["ds"], other, SynthConfig(seed=1), progress=False)
    mine, theirs = PairsDataset(world["pairs"]).log_digests(), PairsDataset(other).log_digests()
    changed = sorted(log for log in mine if mine[log] != theirs[log])
    assert changed and load_pairs(other).frames == load_pairs(world["pairs"]).frames
    with pytest.raises(DataError, match=f"log {changed[0]} was predicted from other pairs"):
        read_predictions(world["pred"], load_pairs(other).frames, log_digests=theirs)
    read_predictions(world["pred"], load_pairs(world["pairs"]).frames, log_digests=mine)
    for command in ("evaluate", "update"):
        out = tmp_path / command
        code, text = cli(command, "--pairs", str(other), "--pred", str(world["pred"]), "--out", str(out))
        one_line_error(code, text, str(world["pred"]), "exelmap.pairs", "predict again", exit_code=1)
        assert not out.exists() or not any(p.is_file() for p in out.rglob("*")), command
    # A file from another tool has no stamp and is read as it is; a broken stamp is refused.
    table = pq.read_table(world["pred"])
    meta = {k: v for k, v in table.schema.metadata.items() if k != b"exelmap.pairs"}
    pq.write_table(table.replace_schema_metadata(meta), tmp_path / "external.parquet")
    read_predictions(tmp_path / "external.parquet", load_pairs(other).frames, log_digests=theirs)
    pq.write_table(table.replace_schema_metadata({**meta, b"exelmap.pairs": b"[1, 2"}), tmp_path / "broken.parquet")
    with pytest.raises(DataError, match="not a JSON object"):
        read_predictions(tmp_path / "broken.parquet", load_pairs(other).frames, log_digests=theirs)


def test_a_model_is_refused_on_frames_of_another_field_of_view(world: dict[str, Path], tmp_path: Path) -> None:
    base = ["train", "--data", str(world["pairs"]), "--out", str(tmp_path / "r"), "--steps", "1"]
    one_line_error(*cli(*base, "--set", "fov_x=51.2"), "±25 × ±25 m", "--set fov_x=25 --set fov_y=25", exit_code=2)
    one_line_error(*cli(*base, "--set", "fov_y=0"), "fov_x and fov_y must be finite and positive", exit_code=2)
    assert not (tmp_path / "r").exists()


def test_prepare_rerun_on_changed_input_converts_again(av2_val: Path, tmp_path: Path) -> None:
    log = AV2_LOG_IDS[0]
    root = tmp_path / "val"
    shutil.copytree(av2_val / log, root / log)
    first = prepare(root, tmp_path / "ds", progress=False)
    assert first.total("ped_crossings") > 0
    (map_file,) = (root / log / "map").glob("log_map_archive_*.json")
    content = json.loads(map_file.read_text())
    content["pedestrian_crossings"] = {}
    map_file.write_text(json.dumps(content))
    again = prepare(root, tmp_path / "ds", progress=False)
    (r,) = again.results
    assert r.status == "ok" and any("changed" in w for w in r.warnings)
    assert again.total("ped_crossings") == 0
    assert PreparedDataset(tmp_path / "ds").manifest["counts"]["ped_crossings"] == 0
    assert [r.status for r in prepare(root, tmp_path / "ds", progress=False).results] == ["skipped"]


def test_incremental_prepare_keeps_earlier_logs(av2_val: Path, tmp_path: Path) -> None:
    for log in AV2_LOG_IDS[:2]:
        prepare(av2_val / log, tmp_path / "inc", progress=False)
    dataset = PreparedDataset(tmp_path / "inc")
    assert dataset.log_ids() == sorted(AV2_LOG_IDS[:2])
    assert {dataset.log_dir(log) for log in AV2_LOG_IDS[:2]} == {(av2_val / log).resolve() for log in AV2_LOG_IDS[:2]}
    assert all(dataset.frames(log).num_rows > 0 for log in AV2_LOG_IDS[:2])


# --- One writer per output, and no orphans --------------------------------------------------------------------


def test_two_writers_never_interleave(world: dict[str, Path], tmp_path: Path) -> None:
    exelmap = [sys.executable, "-m", "exelmap"]
    for trial in range(4):
        out = tmp_path / f"pairs{trial}"
        procs = [
            subprocess.Popen(
                [*exelmap, "synth", "--data", str(world["ds"]), "--out", str(out), "--seed", str(seed), "--quiet"],
                cwd=REPO,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
            for seed in (1, 2)
        ]
        results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
        winners = [seed for seed, (code, _) in zip((1, 2), results, strict=True) if code == 0]
        for code, err in results:
            assert code == 0 or (code == 2 and "another exelmap process" in err), err
        assert winners
        pairs = PairsDataset(out)  # consistent: every shard verifies against the manifest of one config
        assert pairs.manifest["config"]["seed"] in winners
        for log in pairs.log_ids():
            pairs.frames(log)
            pairs.map_table(log)
        pairs.changes()


def test_pool_workers_die_with_a_killed_parent(tmp_path: Path) -> None:
    root = tmp_path / "logs"
    for seed in range(12):
        generate_log(root, seed, WorldConfig(render=False))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "exelmap",
            "prepare",
            "--root",
            str(root),
            "--out",
            str(tmp_path / "ds"),
            "--workers",
            "2",
            "--quiet",
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    children: list[int] = []
    deadline = time.time() + 60
    while time.time() < deadline and len(children) < 2 and proc.poll() is None:
        children = [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit() and _ppid(p) == proc.pid]
        time.sleep(0.01)
    if proc.poll() is not None:
        pytest.skip("the run ended before its workers could be seen")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(c) for c in children):
        time.sleep(0.05)
    assert children and not any(_alive(c) for c in children)


def _ppid(proc_dir: Path) -> int | None:
    try:
        stat = (proc_dir / "stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[1])


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"
