"""Reading a prepared dataset (`prepare` output) with its schema-version and config-hash checks."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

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
