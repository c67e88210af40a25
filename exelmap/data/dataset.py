"""Reading a prepared dataset (`prepare` output) with its schema-version and config-hash checks."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from av2.map.map_api import GroundHeightLayer
from numpy.typing import NDArray
from tqdm import tqdm

from exelmap.data import schema
from exelmap.data.elements import MapElements
from exelmap.data.outputs import MANIFEST, check_log_id, file_sha256
from exelmap.data.predictions import FrameElements, frame_elements_from_lists
from exelmap.data.prepare import PrepareConfig
from exelmap.errors import DataError, UsageError


def read_manifest(folder: Path, kind: str) -> dict[str, Any]:
    """The manifest of an exelmap output folder of the given kind (e.g. "exelmap.prepare"), its log ids checked.

    Raises:
        UsageError: missing or unreadable manifest, another kind, or another schema version.
        DataError: a log entry that is not well-formed, or a log id that is not a safe file name.
    """
    path = Path(folder) / MANIFEST
    if not path.is_file():
        raise UsageError(f"{folder}: not an exelmap dataset (no {MANIFEST})")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UsageError(f"{path}: unreadable manifest: {e}") from None
    if not isinstance(manifest, dict) or manifest.get("kind") != kind:
        found = manifest.get("kind") if isinstance(manifest, dict) else None
        raise UsageError(f"{path}: kind {found!r}, expected {kind!r}")
    if manifest.get("schema_version") != schema.SCHEMA_VERSION:
        raise UsageError(
            f"{path}: schema version {manifest.get('schema_version')!r}, this exelmap reads "
            f"{schema.SCHEMA_VERSION!r}; rerun the command that wrote it"
        )
    logs = manifest.get("logs")
    if not isinstance(logs, dict):
        raise DataError("not an object of log entries", path=path, field="logs")
    for log_id, entry in logs.items():
        check_log_id(log_id, path)
        if not isinstance(entry, dict) or entry.get("status") not in ("ok", "failed"):
            raise DataError("entry without status 'ok' or 'failed'", path=path, field=f"logs[{log_id!r}]")
        if entry["status"] == "ok" and not isinstance(entry.get("shards"), dict):
            raise DataError("converted log without shard hashes", path=path, field=f"logs[{log_id!r}].shards")
    return manifest


def read_checked_shard(
    path: Path, config_hash: str, log_id: str, columns: list[str] | None = None, sha256: str | None = None
) -> pa.Table:
    """Read a shard after checking its content hash, schema version, config hash, page checksums and row count.

    Args:
        sha256: the hash the manifest recorded for the file (None: not checked).

    Raises:
        DataError: missing shard, one changed or corrupted since it was written, or one written by another schema
            version or config (mixing is refused).
    """
    if not path.is_file():
        raise DataError("missing shard", log_id=log_id, path=path)
    if sha256 is not None and file_sha256(path) != sha256:
        raise DataError(
            "content differs from the SHA-256 in the manifest: the shard was changed, replaced or corrupted after "
            "it was written; rerun the command that wrote it",
            log_id=log_id,
            path=path,
        )
    meta = schema.read_shard_metadata(path)
    if meta is None:
        raise DataError("unreadable shard", log_id=log_id, path=path)
    if meta.get("schema_version") != schema.SCHEMA_VERSION:
        raise DataError(
            f"schema version {meta.get('schema_version')!r}, expected {schema.SCHEMA_VERSION!r}",
            log_id=log_id,
            path=path,
            field="exelmap.schema_version",
        )
    if meta.get("config_hash") != config_hash:
        raise DataError(
            f"written with config {meta.get('config_hash')}, the manifest says {config_hash}: "
            "shards of different configs cannot be mixed",
            log_id=log_id,
            path=path,
            field="exelmap.config_hash",
        )
    return schema.read_parquet(path, columns, log_id, check_rows=True)


class _ShardFolder:
    """An exelmap output folder of per-log shards (`maps/`, `frames/`) described by its manifest."""

    kind = ""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.manifest = read_manifest(self.path, self.kind)
        self.config_hash: str = self.manifest["config_hash"]
        self._verified: dict[Path, tuple[int, int]] = {}

    def log_ids(self) -> list[str]:
        """Ids of the logs written successfully, sorted."""
        return sorted(k for k, v in self.manifest["logs"].items() if v["status"] == "ok")

    def split(self, log_id: str) -> str | None:
        return self.manifest["logs"][log_id].get("split")

    def _read(self, folder: str, log_id: str, columns: list[str] | None = None) -> pa.Table:
        path = self.path / folder / f"{log_id}.parquet"
        entry = self.manifest["logs"].get(log_id)
        if entry is None or entry["status"] != "ok":
            raise DataError("not a converted log of the folder", log_id=log_id, path=self.path / MANIFEST)
        return self._read_file(path, entry["shards"].get(folder), log_id, columns)

    def _read_file(self, path: Path, sha256: str | None, log_id: str | None, columns: list[str] | None) -> pa.Table:
        if sha256 is None:
            raise DataError("no SHA-256 recorded in the manifest", log_id=log_id, path=path)
        try:
            stat = path.stat()
            key = (stat.st_size, stat.st_mtime_ns)
        except OSError:
            key = None
        checked = None if self._verified.get(path) == key else sha256  # hash each file once per reader
        table = read_checked_shard(path, self.config_hash, log_id or "", columns, checked)
        if key is not None:
            self._verified[path] = key
        return table

    def map_table(self, log_id: str) -> pa.Table:
        """The log's map table (city frame; for pairs, the stale map)."""
        return self._read("maps", log_id)

    def frames(self, log_id: str, columns: list[str] | None = None) -> pa.Table:
        """The log's frames table (optionally only some columns)."""
        return self._read("frames", log_id, columns)

    def map_elements(self, log_id: str) -> MapElements:
        """The log's map elements (city frame, full resolution; for pairs, the stale map)."""
        return schema.map_elements_from_table(self.map_table(log_id))


class PreparedDataset(_ShardFolder):
    """A `prepare` output folder.

    Args:
        path: the dataset folder holding `manifest.json`, `maps/` and `frames/`.
    """

    kind = "exelmap.prepare"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        config = dict(self.manifest["config"])
        config["cameras"] = tuple(config["cameras"])
        self.config = PrepareConfig(**config)

    def city(self, log_id: str) -> str | None:
        """The log's AV2 city code (from its frames shard)."""
        city = self.frames(log_id, ["city"])["city"]
        return city[0].as_py() if len(city) else None

    def log_root(self, log_id: str) -> Path:
        """The `prepare --root` the log was converted from; the frames' image paths are relative to it."""
        return Path(self.manifest["logs"][log_id]["root"])

    def log_dir(self, log_id: str) -> Path:
        """The raw log folder the log was converted from."""
        return self.log_root(log_id) / self.manifest["logs"][log_id].get("path", log_id)


class LogView:
    """One log of a prepared dataset, each part read once on first use.

    Args:
        dataset: the dataset.
        log_id: one of its converted logs.
    """

    def __init__(self, dataset: PreparedDataset, log_id: str) -> None:
        self.dataset = dataset
        self.log_id = log_id

    @cached_property
    def elements(self) -> MapElements:
        """The log's map (city frame, full resolution)."""
        return self.dataset.map_elements(self.log_id)

    @cached_property
    def city_SE3_ego(self) -> np.ndarray:
        """`(F, 4, 4)` frame poses."""
        column = self.dataset.frames(self.log_id, ["city_SE3_ego"])["city_SE3_ego"].combine_chunks()
        return column.flatten().to_numpy().reshape(-1, 4, 4)

    @cached_property
    def city(self) -> str | None:
        return self.dataset.city(self.log_id)

    @cached_property
    def ground(self) -> GroundHeightLayer:
        """The log's ground-height raster (from the raw log folder)."""
        map_dir = self.dataset.log_dir(self.log_id) / "map"
        try:
            return GroundHeightLayer.from_file(map_dir)
        except (RuntimeError, OSError, ValueError) as e:
            raise DataError(f"cannot read the ground-height raster: {e}", log_id=self.log_id, path=map_dir) from None

    def heights(self, xy: np.ndarray, where: str) -> np.ndarray:
        """`(N,)` ground heights at `(N, 2)` city-frame points; `where` names the input in the error."""
        z = self.ground.get_ground_height_at_xy(np.asarray(xy, dtype=float))
        if not np.all(np.isfinite(z)):
            raise DataError("outside the log's ground-height raster", path=where)
        return z


class PairsDataset(_ShardFolder):
    """A `synth` output folder (`PAIRS/`).

    Args:
        path: the folder holding `manifest.json`, `maps/` (stale maps), `frames/` and `changes.parquet`.
    """

    kind = "exelmap.pairs"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        prepared = self.manifest["prepare_config"]
        self.num_points: int = int(prepared["num_points"])
        self.fov: tuple[float, float] = (float(prepared["fov_x"]), float(prepared["fov_y"]))

    def log_digests(self) -> dict[str, str]:
        """Per log written, a digest of its shards' SHA-256 (its frames, prior and target, and its stale map): the
        stamp of the predictions made from it (`exelmap.data.predictions.PAIRS_KEY`)."""
        return {
            log_id: hashlib.sha256(json.dumps(entry["shards"], sort_keys=True).encode()).hexdigest()[:16]
            for log_id, entry in self.manifest["logs"].items()
            if entry["status"] == "ok"
        }

    def data(self) -> PreparedDataset:
        """The prepared dataset the pairs were made from."""
        return PreparedDataset(Path(self.manifest["data"]))

    def changes(self) -> pa.Table:
        """`changes.parquet`: one row per changed element."""
        shards = self.manifest.get("shards") or {}
        return self._read_file(self.path / "changes.parquet", shards.get("changes"), None, None)


@dataclass(frozen=True)
class PairsFrames:
    """Every frame of a `PAIRS` folder as flat arrays.

    Args:
        frames: `(log_id, timestamp_ns)` of each frame, logs sorted, frames in time order.
        log_of_frame: `(F,)` index of each frame's log.
        log_ids: the logs.
        target: the change map (ground truth): current elements plus deleted stale elements, labels as flags.
        prior: the stale map's elements.
        num_points: points per polyline.
        cameras: with `load_pairs(cameras=True)`, each frame's camera records.
        log_digests: per log, the digest of its shards (`PairsDataset.log_digests`).
    """

    frames: list[tuple[str, int]]
    log_of_frame: NDArray[np.int64]
    log_ids: list[str]
    target: FrameElements
    prior: FrameElements
    num_points: int
    cameras: list[list[dict[str, Any]]] | None = None
    log_digests: dict[str, str] = field(default_factory=dict)


def load_pairs(path: Path, progress: bool = False, cameras: bool = False) -> PairsFrames:
    """Read all frames of a `PAIRS` folder (with `cameras`, also each frame's camera records)."""
    pairs = PairsDataset(path)
    frames, logs, targets, priors, rigs = [], [], [], [], []
    log_ids = pairs.log_ids()
    columns = ["log_id", "timestamp_ns", "prior", "target", *(["cameras"] if cameras else [])]
    for i, log_id in enumerate(tqdm(log_ids, desc="read pairs", unit="log", disable=not progress)):
        table = pairs.frames(log_id, columns)
        if cameras:
            rigs += table["cameras"].to_pylist()
        frames += list(zip(table["log_id"].to_pylist(), table["timestamp_ns"].to_pylist(), strict=True))
        logs.append(np.full(table.num_rows, i, dtype=np.int64))
        where = str(pairs.path / "frames" / f"{log_id}.parquet")
        targets.append(frame_elements_from_lists(table["target"], pairs.num_points, where, truth=True))
        priors.append(frame_elements_from_lists(table["prior"], pairs.num_points, where, truth=True))
    return PairsFrames(
        frames=frames,
        log_of_frame=np.concatenate(logs) if logs else np.zeros(0, np.int64),
        log_ids=log_ids,
        target=FrameElements.concatenate_frames(targets),
        prior=FrameElements.concatenate_frames(priors),
        num_points=pairs.num_points,
        cameras=rigs if cameras else None,
        log_digests=pairs.log_digests(),
    )
