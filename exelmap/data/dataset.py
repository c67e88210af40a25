"""Reading a prepared dataset (`prepare` output) with its schema-version and config-hash checks."""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from av2.map.map_api import GroundHeightLayer

from exelmap.data import schema
from exelmap.data.elements import MapElements
from exelmap.data.prepare import MANIFEST, PrepareConfig
from exelmap.errors import DataError, UsageError


def read_manifest(folder: Path, kind: str) -> dict[str, Any]:
    """The manifest of an exelmap output folder of the given kind (e.g. "exelmap.prepare").

    Raises:
        UsageError: missing or unreadable manifest, another kind, or another schema version.
    """
    path = Path(folder) / MANIFEST
    if not path.is_file():
        raise UsageError(f"{folder}: not an exelmap dataset (no {MANIFEST})")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UsageError(f"{path}: unreadable manifest: {e}") from None
    if manifest.get("kind") != kind:
        raise UsageError(f"{path}: kind {manifest.get('kind')!r}, expected {kind!r}")
    if manifest.get("schema_version") != schema.SCHEMA_VERSION:
        raise UsageError(
            f"{path}: schema version {manifest.get('schema_version')!r}, this exelmap reads "
            f"{schema.SCHEMA_VERSION!r}; rerun the command that wrote it"
        )
    return manifest


def read_checked_shard(path: Path, config_hash: str, log_id: str, columns: list[str] | None = None) -> pa.Table:
    """Read a shard after checking that it carries the expected schema version and config hash.

    Raises:
        DataError: missing shard, or one written by another schema version or config (mixing is refused).
    """
    meta = schema.read_shard_metadata(path)
    if meta is None:
        raise DataError("missing or unreadable shard", log_id=log_id, path=path)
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
    return pq.read_table(path, columns=columns)


class PreparedDataset:
    """A `prepare` output folder.

    Args:
        path: the dataset folder holding `manifest.json`, `maps/` and `frames/`.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.manifest = read_manifest(self.path, "exelmap.prepare")
        config = dict(self.manifest["config"])
        config["cameras"] = tuple(config["cameras"])
        self.config = PrepareConfig(**config)
        self.config_hash: str = self.manifest["config_hash"]
        self.root = Path(self.manifest["root"])

    def log_ids(self) -> list[str]:
        """Ids of the logs converted successfully, sorted."""
        return sorted(k for k, v in self.manifest["logs"].items() if v["status"] == "ok")

    def split(self, log_id: str) -> str | None:
        return self.manifest["logs"][log_id].get("split")

    def city(self, log_id: str) -> str | None:
        """The log's AV2 city code (from its frames shard)."""
        city = self.frames(log_id, ["city"])["city"]
        return city[0].as_py() if len(city) else None

    def log_dir(self, log_id: str) -> Path:
        """The raw log folder the log was converted from."""
        return self.root / self.manifest["logs"][log_id].get("path", log_id)

    def map_table(self, log_id: str) -> pa.Table:
        return read_checked_shard(self.path / "maps" / f"{log_id}.parquet", self.config_hash, log_id)

    def map_elements(self, log_id: str) -> MapElements:
        """The log's map elements (city frame, full resolution)."""
        return schema.map_elements_from_table(self.map_table(log_id))

    def frames(self, log_id: str, columns: list[str] | None = None) -> pa.Table:
        """The log's frames table (optionally only some columns)."""
        return read_checked_shard(self.path / "frames" / f"{log_id}.parquet", self.config_hash, log_id, columns)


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


class PairsDataset:
    """A `synth` output folder (`PAIRS/`).

    Args:
        path: the folder holding `manifest.json`, `maps/`, `frames/` and `changes.parquet`.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.manifest = read_manifest(self.path, "exelmap.pairs")
        self.config_hash: str = self.manifest["config_hash"]
        self.num_points: int = int(self.manifest["prepare_config"]["num_points"])

    def log_ids(self) -> list[str]:
        """Ids of the logs written successfully, sorted."""
        return sorted(k for k, v in self.manifest["logs"].items() if v["status"] == "ok")

    def split(self, log_id: str) -> str | None:
        return self.manifest["logs"][log_id].get("split")

    def frames(self, log_id: str, columns: list[str] | None = None) -> pa.Table:
        """The log's frames table (optionally only some columns)."""
        return read_checked_shard(self.path / "frames" / f"{log_id}.parquet", self.config_hash, log_id, columns)

    def stale_map_table(self, log_id: str) -> pa.Table:
        """The log's stale map table (city frame; prepare's maps schema)."""
        return read_checked_shard(self.path / "maps" / f"{log_id}.parquet", self.config_hash, log_id)
