"""Errors for bad input: one line that names the log, the file and the field."""

from __future__ import annotations

from pathlib import Path


class DataError(Exception):
    """Bad input data, reported as a single line and never as a traceback.

    Args:
        message: what is wrong, e.g. "NaN coordinate".
        log_id: the log the data belongs to, if known.
        path: the file that holds the bad data, if known.
        field: the offending field, e.g. `lane_segments["38109167"].left_lane_boundary[3].x`.
    """

    def __init__(
        self, message: str, *, log_id: str | None = None, path: Path | str | None = None, field: str | None = None
    ) -> None:
        self.message = message
        self.log_id = log_id
        self.path = None if path is None else Path(path)
        self.field = field
        super().__init__(str(self))

    def with_context(self, *, log_id: str | None = None, path: Path | str | None = None) -> DataError:
        """Return a copy that also names `log_id` / `path` where this error does not already."""
        return DataError(
            self.message,
            log_id=self.log_id or log_id,
            path=self.path or path,
            field=self.field,
        )

    def __str__(self) -> str:
        parts = []
        if self.log_id:
            parts.append(f"log {self.log_id}")
        if self.path is not None:
            parts.append(str(self.path))
        if self.field:
            parts.append(self.field)
        parts.append(self.message)
        return ": ".join(parts)


class UsageError(Exception):
    """A problem with the command itself (missing or empty input folder, conflicting options): exit code 2."""


def first_line(error: BaseException) -> str:
    """The first line of an exception's message, or its type name when the message is empty."""
    lines = str(error).strip().splitlines()
    return lines[0] if lines else type(error).__name__
