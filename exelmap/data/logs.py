"""Finding AV2 / TbV logs on disk.

A log is a folder `<log_id>/` holding `map/` and/or `city_SE3_egovehicle.feather` (the AV2 sensor layout, which
TbV shares). `find_logs` accepts a log folder, a split folder of logs, or a dataset root holding `train/ val/ test/`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from av2.datasets.tbv import splits as tbv_splits

from exelmap.errors import UsageError

SPLITS: tuple[str, ...] = ("train", "val", "test")
_TBV_SPLIT: dict[str, str] = {
    **{log_id: "train" for log_id in tbv_splits.TRAIN},
    **{log_id: "val" for log_id in tbv_splits.VAL},
    **{log_id: "test" for log_id in tbv_splits.TEST},
}


@dataclass(frozen=True)
class LogRef:
    """A log folder.

    Args:
        log_id: the folder name.
        path: the log folder.
        split: "train", "val" or "test" from the enclosing split folder, else from the TbV split lists; else None.
    """

    log_id: str
    path: Path
    split: str | None


def is_log_dir(path: Path) -> bool:
    """Whether `path` looks like an AV2 log folder."""
    return (path / "map").is_dir() or (path / "city_SE3_egovehicle.feather").is_file()


def find_logs(root: Path) -> list[LogRef]:
    """Return the logs under `root` (a log, a split folder, or a dataset root with split folders), sorted by id.

    Raises:
        UsageError: `root` is missing or holds no log.
    """
    root = Path(root)
    if not root.is_dir():
        raise UsageError(f"{root}: no such directory")

    def split_of(log_dir: Path) -> str | None:
        if log_dir.parent.name in SPLITS:
            return log_dir.parent.name
        return _TBV_SPLIT.get(log_dir.name)

    if is_log_dir(root):
        candidates = [root]
    else:
        children = sorted(p for p in root.iterdir() if p.is_dir())
        candidates = [c for c in children if is_log_dir(c)]
        for split in SPLITS:
            if (root / split).is_dir():
                candidates += sorted(c for c in (root / split).iterdir() if c.is_dir() and is_log_dir(c))
    if not candidates:
        raise UsageError(f"{root}: no AV2 log folders (expected <log_id>/map/ or split folders train/ val/ test/)")
    logs = [LogRef(log_id=c.name, path=c, split=split_of(c)) for c in candidates]
    duplicates = sorted(i for i, n in Counter(log.log_id for log in logs).items() if n > 1)
    if duplicates:
        raise UsageError(f"{root}: log id {duplicates[0]} found in more than one folder")
    return sorted(logs, key=lambda log: log.log_id)
