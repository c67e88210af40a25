"""Writing AV2 map files: the stale map of a pairs log, and that map with fused crossing changes applied.

Only the `pedestrian_crossings` object of the JSON is rewritten; every other byte is copied from the input, so a
diff of the two files shows exactly the changes. Inserted crossings get new ids above every id of the map and the
AV2 layout (`id`, `edge1`, `edge2`, two `{x, y, z}` points each; edge1 is the element's left boundary, edge2 its
right one, both in the same direction). Lane changes are reported (`changes.geojson`, `update.json`) but not
written: an exelmap lane is a resegmented piece of several AV2 lane segments, with no single segment to remove.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from exelmap.data.av2_map import find_map_file
from exelmap.errors import DataError

CROSSINGS = "pedestrian_crossings"


def top_level_spans(text: str, where: str | Path) -> dict[str, tuple[int, int]]:
    """`{key: (start, end)}` character spans of the values of a JSON object's top-level keys."""
    decoder = json.JSONDecoder()
    spans: dict[str, tuple[int, int]] = {}
    i = _skip(text, 0)
    if i >= len(text) or text[i] != "{":
        raise DataError("not a JSON object", path=where)
    i = _skip(text, i + 1)
    try:
        while text[i] != "}":
            key, i = decoder.raw_decode(text, i)
            i = _skip(text, i)
            if text[i] != ":":
                raise DataError(f"expected ':' after key {key!r}", path=where)
            start = _skip(text, i + 1)
            _, end = decoder.raw_decode(text, start)
            spans[key] = (start, end)
            i = _skip(text, end)
            if text[i] == ",":
                i = _skip(text, i + 1)
    except (json.JSONDecodeError, IndexError) as e:
        raise DataError(f"invalid JSON: {e}", path=where) from None
    return spans


def _skip(text: str, i: int) -> int:
    while i < len(text) and text[i] in " \t\r\n":
        i += 1
    return i


def replace_crossings(text: str, crossings: dict[str, Any], where: str | Path) -> str:
    """`text` with its `pedestrian_crossings` value replaced by `crossings`, every other byte kept."""
    spans = top_level_spans(text, where)
    if CROSSINGS not in spans:
        raise DataError("no pedestrian_crossings layer", path=where, field=CROSSINGS)
    start, end = spans[CROSSINGS]
    return text[:start] + json.dumps(crossings) + text[end:]


def crossing_record(crossing_id: int, points: NDArray[np.float64]) -> dict[str, Any]:
    """An AV2 crossing from `(3, P, 3)` element polylines (centerline, left, right): edge1 = left, edge2 = right."""

    def edge(line: NDArray[np.float64]) -> list[dict[str, float]]:
        return [{"x": round(float(p[0]), 4), "y": round(float(p[1]), 4), "z": round(float(p[2]), 4)} for p in line]

    return {"edge1": edge(points[1][[0, -1]]), "edge2": edge(points[2][[0, -1]]), "id": int(crossing_id)}


def max_id(doc: dict[str, Any]) -> int:
    """The largest id of any lane segment, crossing or drivable area of a map."""
    ids = [int(k) for layer in ("lane_segments", CROSSINGS, "drivable_areas") for k in (doc.get(layer) or {})]
    return max(ids, default=0)


def read_map_text(log_dir: Path) -> tuple[Path, str, dict[str, Any]]:
    """The log's map file, its text, and the parsed JSON."""
    path = find_map_file(log_dir)
    try:
        text = path.read_text(encoding="utf-8")
        return path, text, json.loads(text)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"cannot read the map: {e}", path=path) from None


def apply_crossing_changes(
    text: str,
    doc: dict[str, Any],
    remove: list[int],
    add: list[tuple[int, NDArray[np.float64]]],
    where: str | Path,
) -> str:
    """The map text with crossings `remove`d (ids) and `add`ed (`(id, (3, P, 3) points)`), the rest unchanged."""
    crossings = dict(doc.get(CROSSINGS) or {})
    for crossing_id in remove:
        if crossings.pop(str(crossing_id), None) is None:
            raise DataError(f"no crossing {crossing_id} to remove", path=where, field=CROSSINGS)
    for crossing_id, points in add:
        crossings[str(crossing_id)] = crossing_record(crossing_id, points)
    return replace_crossings(text, crossings, where)
