"""What exelmap writes and how: owned output folders, one writer at a time, its own temporaries, content hashes.

The rules every command follows (documented in `docs/format.md`, "Bad input"):

- An output is never one of the command's inputs, nor inside one, nor holding one.
- A folder output is new, empty, or an exelmap folder of the same kind (its manifest's `kind`) that holds only
  names the command writes; anything else is refused before a byte is written.
- One writer per output: an advisory lock (`fcntl.flock` on `OUT/.exelmap.lock`) is held for the whole run; a
  second writer is refused with the first one's pid.
- Temporaries are named `.<name>.<pid>.exelmap-tmp` beside their final file. A run removes only files of that
  pattern, only in the folders it writes, and only while it holds the lock.
- A log id becomes part of a path only after `check_log_id`.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import re
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from exelmap.errors import DataError, UsageError

TMP_SUFFIX = ".exelmap-tmp"
LOCK_NAME = ".exelmap.lock"
MANIFEST = "manifest.json"
MAX_LOG_ID_LENGTH = 200  # leaves room for `.<log_id>.parquet.<pid>.exelmap-tmp` within 255 bytes
_LOG_ID = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*")


def check_log_id(log_id: object, where: str | Path | None = None) -> str:
    """Return `log_id` if it is safe as a file name, else raise `DataError` naming `where`.

    A log id is 1-200 characters of letters, digits, `_`, `-` and `.`, not starting with `.` (AV2 and TbV ids
    are UUIDs or `<hash>__<season>`), so it can never name a folder outside the output or a hidden file.
    """
    if not isinstance(log_id, str):
        raise DataError(f"log id {log_id!r} is not a string", path=where, field="log_id")
    if len(log_id) > MAX_LOG_ID_LENGTH:
        raise DataError(
            f"log id of {len(log_id)} characters, at most {MAX_LOG_ID_LENGTH} are supported", path=where, field="log_id"
        )
    if not _LOG_ID.fullmatch(log_id):
        raise DataError(
            f"log id {log_id!r} is not a safe file name (letters, digits, '_', '-', '.'; not starting with '.')",
            path=where,
            field="log_id",
        )
    return log_id


def temporary_path(path: Path) -> Path:
    """The temporary file `path` is written through (same folder, so the final rename is atomic)."""
    return path.with_name(f".{path.name}.{os.getpid()}{TMP_SUFFIX}")


def remove_own_temporaries(folder: Path, subfolders: Iterable[str] = ("",)) -> int:
    """Delete temporaries of exelmap's pattern that a killed run left in `folder` and its `subfolders`.

    Call it only with the folder's lock held. Not recursive: other programs' files are never touched.
    """
    removed = 0
    for sub in subfolders:
        d = Path(folder) / sub
        if not d.is_dir():
            continue
        for p in d.glob(f".*{TMP_SUFFIX}"):
            if p.is_file() and not p.is_symlink():
                p.unlink(missing_ok=True)
                removed += 1
    return removed


def file_sha256(path: Path) -> str:
    """SHA-256 of a file's bytes, hex."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def _related(a: Path, b: Path) -> bool:
    return a == b or a.is_relative_to(b) or b.is_relative_to(a)


def check_not_an_input(out: Path, inputs: Iterable[Path | None], what: str = "--out") -> None:
    """Refuse an output that is one of `inputs`, lies inside one, or holds one."""
    target = Path(out).resolve()
    for source in inputs:
        if source is None:
            continue
        source = Path(source).resolve()
        if _related(target, source):
            relation = "is" if target == source else ("lies inside" if target.is_relative_to(source) else "holds")
            raise UsageError(f"{what} {out} {relation} the input {source}: choose an output outside the inputs")


def check_output_folder(out: Path, kind: str, names: Iterable[str], inputs: Iterable[Path | None] = ()) -> None:
    """Refuse `out` unless it is new, empty, or an exelmap `kind` folder holding only `names`.

    Args:
        out: the folder the command is about to write.
        kind: the manifest kind it writes (e.g. "exelmap.prepare"); None for folders without a manifest.
        names: the entries the command writes in `out` (its lock and temporaries are always allowed).
        inputs: the command's input files and folders.
    """
    out = Path(out)
    check_not_an_input(out, inputs)
    if not out.exists():
        return
    if not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a folder")
    manifest = out / MANIFEST
    if manifest.is_file():
        try:
            found = json.loads(manifest.read_text(encoding="utf-8")).get("kind")
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
            found = None
        if found != kind:
            raise UsageError(
                f"--out {out} holds {'an exelmap ' + found if isinstance(found, str) else 'another'} folder, "
                f"not {kind}: choose another --out"
            )
    allowed = {*names, LOCK_NAME}
    foreign = sorted(p.name for p in out.iterdir() if p.name not in allowed and not p.name.endswith(TMP_SUFFIX))
    if foreign:
        raise UsageError(
            f"--out {out} holds files exelmap does not write there ({', '.join(foreign[:3])}"
            f"{', ...' if len(foreign) > 3 else ''}): choose a new or empty folder"
        )


def check_output_file(out: Path, inputs: Iterable[Path | None], is_ours: bool | None) -> None:
    """Refuse a file output that is a folder, an input or inside one, or an existing file exelmap did not write.

    Args:
        is_ours: for an existing `out`, whether it is a file of the kind this command writes.
    """
    out = Path(out)
    check_not_an_input(out, inputs)
    if out.is_dir():
        raise UsageError(f"--out {out} is a folder; give a file name")
    if out.exists() and not is_ours:
        raise UsageError(f"--out {out} exists and was not written by this command: remove it or choose another name")


@contextmanager
def writer_lock(folder: Path) -> Iterator[None]:
    """Hold the folder's advisory write lock; a second writer gets a `UsageError` naming the first one's pid. A
    folder that the lock made and that is left empty (the writer refused its input) is removed again."""
    folder = Path(folder)
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            try:
                holder = path.read_text().strip() or "unknown"
            except OSError:
                holder = "unknown"
            raise UsageError(
                f"{folder}: another exelmap process (pid {holder}) is writing here; wait for it or choose another --out"
            ) from None
        # The holder before us may have removed the file after we opened it: lock the file that is there now.
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        yield
    finally:
        path.unlink(missing_ok=True)
        os.close(fd)
        if created:
            with contextlib.suppress(OSError):  # not empty: the writer wrote something
                folder.rmdir()
