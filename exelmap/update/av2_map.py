"""Writing AV2 map files: the stale map of a pairs log, and that map with fused changes applied.

Only the layers a change touches (`pedestrian_crossings`, `lane_segments`) are rewritten, each as `json.dumps`
writes it, which is how AV2's own files are written; every other byte is copied from the input, so a diff of the
two files shows exactly the changes. Inserted crossings get new ids above every id of the map and the AV2 layout
(`id`, `edge1`, `edge2`, two `{x, y, z}` points each; edge1 is the element's left boundary, edge2 its right one,
both in the same direction). A retyped boundary sets `left_lane_mark_type` / `right_lane_mark_type` of every AV2
lane segment of the element (`exelmap.data.marks.retyped_mark`). Lane insertions and deletions are reported
(`changes.geojson`, `update.json`) but not written: an exelmap lane is a resegmented piece of several AV2 lane
segments, with no single segment to add or remove.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from av2.map.lane_segment import LaneMarkType
from numpy.typing import NDArray

from exelmap.data.av2_map import MARK_FIELDS, enum_field, find_map_file
from exelmap.data.marks import retyped_mark
from exelmap.errors import DataError

CROSSINGS = "pedestrian_crossings"
LANES = "lane_segments"
Retype = tuple[int, Literal["left", "right"], int]  # (AV2 lane segment id, side, new boundary type)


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


def replace_layers(text: str, layers: dict[str, Any], where: str | Path) -> str:
    """`text` with the values of the top-level keys in `layers` replaced, every other byte kept."""
    spans = top_level_spans(text, where)
    for layer in layers:
        if layer not in spans:
            raise DataError(f"no {layer} layer", path=where, field=layer)
    for layer in sorted(layers, key=lambda k: -spans[k][0]):  # from the end, so earlier spans stay valid
        start, end = spans[layer]
        text = text[:start] + json.dumps(layers[layer]) + text[end:]
    return text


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


def apply_map_changes(
    text: str,
    doc: dict[str, Any],
    where: str | Path,
    remove: Sequence[int] = (),
    add: Sequence[tuple[int, NDArray[np.float64]]] = (),
    retype: Sequence[Retype] = (),
) -> str:
    """The map text with crossings `remove`d (ids) and `add`ed (`(id, (3, P, 3) points)`) and lane segment
    boundaries `retype`d, the rest unchanged."""
    layers: dict[str, Any] = {}
    if remove or add:
        crossings = dict(doc.get(CROSSINGS) or {})
        for crossing_id in remove:
            if crossings.pop(str(crossing_id), None) is None:
                raise DataError(f"no crossing {crossing_id} to remove", path=where, field=CROSSINGS)
        for crossing_id, points in add:
            crossings[str(crossing_id)] = crossing_record(crossing_id, points)
        layers[CROSSINGS] = crossings
    if retype:
        lanes = dict(doc.get(LANES) or {})
        for lane_id, side, new_type in retype:
            segment = lanes.get(str(lane_id))
            if segment is None:
                raise DataError(f"no lane segment {lane_id} to retype", path=where, field=LANES)
            try:
                mark = enum_field(LaneMarkType, segment, MARK_FIELDS[side], f"{LANES}.{lane_id}")
            except DataError as e:
                raise e.with_context(path=where) from None
            lanes[str(lane_id)] = {**segment, MARK_FIELDS[side]: retyped_mark(mark, side, new_type).value}
        layers[LANES] = lanes
    return replace_layers(text, layers, where) if layers else text
