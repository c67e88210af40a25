"""Checked reading of raw JSON values: types and ranges are verified before any cast, never coerced."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from exelmap.errors import DataError


def read_json(path: Path, what: str) -> Any:
    """Parse a UTF-8 JSON file; `DataError` naming the file (and the line) when it cannot be read."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"unreadable {what}: {e}", path=path) from None


def is_number(value: Any) -> bool:
    """A JSON number (int or float, not a bool, not a string)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def positions(value: Any, dims: tuple[int, ...], where: str | Path, field: str) -> NDArray[np.float64]:
    """`(N, D)` float64 from a JSON list of positions, each a list of `D in dims` finite numbers.

    Raises:
        DataError: not a list of lists of numbers (strings, bools, null and nested objects are refused, not cast),
            mixed lengths, or a non-finite value, naming the position.
    """
    if not isinstance(value, list) or not value:
        raise DataError(f"expected a non-empty list of positions, got {type(value).__name__}", path=where, field=field)
    width = None
    for i, p in enumerate(value):
        if not isinstance(p, list) or len(p) not in dims or not all(is_number(c) for c in p):
            raise DataError(
                f"position {i} is {json.dumps(p)[:60]}, expected {' or '.join(map(str, dims))} numbers",
                path=where,
                field=field,
            )
        if width is not None and len(p) != width:
            raise DataError(f"position {i} has {len(p)} values, the first has {width}", path=where, field=field)
        width = len(p)
    array = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(array)):
        raise DataError("non-finite coordinate", path=where, field=field)
    return array
