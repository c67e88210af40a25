"""Reading and validating an AV2 / TbV vector map into av2's `ArgoverseStaticMap`.

av2's own `ArgoverseStaticMap.from_json` trusts its input: a NaN, a missing key or a one-point boundary surfaces
later as a wrong map or a bare `KeyError`. This reader checks every field it uses and reports the first problem as
a `DataError` naming the file and the field (for example `lane_segments["38109167"].left_lane_boundary[3].x`),
then builds the same av2 objects. Key order and extra keys (some AV2 maps carry a lane `centerline`) do not matter.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from av2.geometry.utm import CityName
from av2.map.drivable_area import DrivableArea
from av2.map.lane_segment import LaneMarkType, LaneSegment, LaneType
from av2.map.map_api import ArgoverseStaticMap
from av2.map.map_primitives import Point, Polyline
from av2.map.pedestrian_crossing import PedestrianCrossing

from exelmap.errors import DataError

# |coordinate| above this is not a city-frame position in metres (AV2 cities span a few km).
MAX_ABS_COORDINATE_M = 1.0e6
_CITY_RE = re.compile(r"____([A-Z]{3})_city_\d+\.json$")

BadElementPolicy = Literal["fail", "drop"]


@dataclass
class LogMap:
    """A validated vector map of one log.

    Args:
        static_map: the av2 map (vector layers only).
        city: AV2 city code (e.g. "PIT"), from the map file name; None if the name carries none.
        path: the map JSON file.
        warnings: one line per element dropped under the "drop" policy.
    """

    static_map: ArgoverseStaticMap
    city: str | None
    path: Path
    warnings: list[str] = field(default_factory=list)


def find_map_file(log_dir: Path) -> Path:
    """Return the `log_map_archive_*.json` of a log directory (in `map/`, or the directory itself for static maps)."""
    for folder in (log_dir / "map", log_dir):
        candidates = sorted(folder.glob("log_map_archive_*.json"))
        if len(candidates) > 1:
            raise DataError(f"{len(candidates)} map files, expected one", path=folder, field="log_map_archive_*.json")
        if candidates:
            return candidates[0]
    raise DataError("no vector map (log_map_archive_*.json)", path=log_dir / "map")


def city_from_map_path(path: Path) -> str | None:
    """Return the city code in an AV2 map file name (`...____PIT_city_47896.json` → "PIT"), or None."""
    match = _CITY_RE.search(path.name)
    if match is None or match.group(1) not in CityName.__members__:
        return None
    return match.group(1)


def read_log_map(log_dir: Path, on_bad_element: BadElementPolicy = "fail", drivable_areas: bool = False) -> LogMap:
    """Read and validate the vector map of the log in `log_dir`.

    Args:
        log_dir: a log directory holding `map/log_map_archive_*.json` (or a static-map folder holding the JSON).
        on_bad_element: "fail" raises on the first bad lane segment or crossing; "drop" leaves it out and records
            a warning. Structural problems (invalid JSON, a missing top-level layer) always raise.
        drivable_areas: also read the drivable-area layer (lane segments and crossings are always read).

    Returns:
        The validated map.

    Raises:
        DataError: naming the file and the field.
    """
    path = find_map_file(log_dir)
    try:
        with path.open("rb") as f:
            raw = json.load(f, object_pairs_hook=_unique_keys)
    except DuplicateKeyError as e:
        raise DataError(
            f"duplicate JSON key {e.args[0]!r} (one entry would silently replace another)", path=path
        ) from None
    except json.JSONDecodeError as e:
        raise DataError(f"invalid JSON: {e.msg} at line {e.lineno} column {e.colno}", path=path) from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"cannot read: {e}", path=path) from None
    return parse_map_dict(raw, path, on_bad_element, drivable_areas)


class DuplicateKeyError(ValueError):
    """A JSON object with the same key twice."""


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set[str] = set()
        raise DuplicateKeyError(next(k for k, _ in pairs if k in seen or seen.add(k)))
    return out


def parse_map_dict(
    raw: Any, path: Path, on_bad_element: BadElementPolicy = "fail", drivable_areas: bool = False
) -> LogMap:
    """Validate a decoded map JSON document and build the av2 map (see `read_log_map`)."""
    if not isinstance(raw, dict):
        raise DataError(f"top level is {type(raw).__name__}, expected an object", path=path)
    warnings: list[str] = []

    def layer(name: str, parse: Any, required: bool) -> dict[int, Any]:
        if name not in raw:
            if required:
                raise DataError("missing layer", path=path, field=name)
            return {}
        entries = raw[name]
        if not isinstance(entries, dict):
            raise DataError(f"is {type(entries).__name__}, expected an object keyed by id", path=path, field=name)
        out: dict[int, Any] = {}
        for key, entry in entries.items():
            where = f'{name}["{key}"]'
            try:
                obj = parse(entry, where)
                if str(obj.id) != str(key):
                    raise DataError(f"id {obj.id} is stored under key {key!r}", field=f"{where}.id")
                if obj.id in out:
                    raise DataError(f"duplicate id {obj.id}", field=f"{where}.id")
            except DataError as e:
                if on_bad_element == "drop":
                    warnings.append(f"dropped: {e.with_context(path=path)}")
                    continue
                raise e.with_context(path=path) from None
            out[obj.id] = obj
        return out

    lanes = layer("lane_segments", _parse_lane_segment, required=True)
    crossings = layer("pedestrian_crossings", _parse_crossing, required=False)
    areas = layer("drivable_areas", _parse_drivable_area, required=False) if drivable_areas else {}
    log_id = path.stem.split("log_map_archive_")[-1]
    static_map = ArgoverseStaticMap(
        log_id=log_id,
        vector_drivable_areas=areas,
        vector_lane_segments=lanes,
        vector_pedestrian_crossings=crossings,
        raster_drivable_area_layer=None,
        raster_roi_layer=None,
        raster_ground_height_layer=None,
    )
    return LogMap(static_map=static_map, city=city_from_map_path(path), path=path, warnings=warnings)


def _get(entry: Any, key: str, where: str) -> Any:
    if not isinstance(entry, dict):
        raise DataError(f"is {type(entry).__name__}, expected an object", field=where)
    if key not in entry:
        raise DataError("missing key", field=f"{where}.{key}")
    return entry[key]


def _int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise DataError(f"{value!r} is not an integer id", field=where)
    return value


def _optional_int(entry: dict, key: str, where: str) -> int | None:
    value = entry.get(key)
    return None if value is None else _int(value, f"{where}.{key}")


def _id_list(entry: dict, key: str, where: str, required: bool) -> list[int]:
    if key not in entry and not required:
        return []
    values = _get(entry, key, where)
    if not isinstance(values, list):
        raise DataError(f"is {type(values).__name__}, expected a list of ids", field=f"{where}.{key}")
    return [_int(v, f"{where}.{key}[{i}]") for i, v in enumerate(values)]


MARK_FIELDS: dict[str, str] = {"left": "left_lane_mark_type", "right": "right_lane_mark_type"}  # a lane's marks


def enum_field(enum_type: type, entry: dict, key: str, where: str) -> Any:
    """`entry[key]` as a member of `enum_type`; `DataError` naming `where.key` for a missing or unknown value."""
    value = _get(entry, key, where)
    try:
        return enum_type(value)
    except ValueError:
        raise DataError(f"unknown value {value!r}", field=f"{where}.{key}") from None


def _polyline(entry: dict, key: str, where: str, min_points: int = 2) -> Polyline:
    points = _get(entry, key, where)
    where = f"{where}.{key}"
    if not isinstance(points, list):
        raise DataError(f"is {type(points).__name__}, expected a list of points", field=where)
    if len(points) < min_points:
        raise DataError(f"{len(points)} point(s), at least {min_points} needed", field=where)
    # Fast path for well-formed data; anything unusual is re-checked point by point to name the bad field.
    try:
        coords = [(p["x"], p["y"], p["z"]) for p in points]
    except (KeyError, TypeError):
        coords = None
    if coords is None or not {type(c) for xyz in coords for c in xyz} <= {int, float}:
        _locate_bad_point(points, where)
    values = np.asarray(coords, dtype=np.float64)
    if not (np.isfinite(values).all() and np.abs(values).max() <= MAX_ABS_COORDINATE_M):
        _locate_bad_point(points, where)
    return Polyline(waypoints=[Point(float(x), float(y), float(z)) for x, y, z in coords])


def _locate_bad_point(points: list, where: str) -> None:
    """Raise a `DataError` naming the first bad coordinate of a polyline."""
    for i, p in enumerate(points):
        for axis in ("x", "y", "z"):
            value = _get(p, axis, f"{where}[{i}]")
            field = f"{where}[{i}].{axis}"
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise DataError(f"{value!r} is not a number", field=field)
            if not math.isfinite(value):
                raise DataError(f"non-finite coordinate {value}", field=field)
            if abs(value) > MAX_ABS_COORDINATE_M:
                raise DataError(f"implausible coordinate {value} (|c| > {MAX_ABS_COORDINATE_M:g} m)", field=field)
    raise AssertionError(f"{where}: no bad point found")  # pragma: no cover - the fast path rejected it


def _parse_lane_segment(entry: Any, where: str) -> LaneSegment:
    is_intersection = _get(entry, "is_intersection", where)
    if not isinstance(is_intersection, bool):
        raise DataError(f"{is_intersection!r} is not a boolean", field=f"{where}.is_intersection")
    return LaneSegment(
        id=_int(_get(entry, "id", where), f"{where}.id"),
        is_intersection=is_intersection,
        lane_type=enum_field(LaneType, entry, "lane_type", where),
        right_lane_boundary=_polyline(entry, "right_lane_boundary", where),
        left_lane_boundary=_polyline(entry, "left_lane_boundary", where),
        right_mark_type=enum_field(LaneMarkType, entry, MARK_FIELDS["right"], where),
        left_mark_type=enum_field(LaneMarkType, entry, MARK_FIELDS["left"], where),
        predecessors=_id_list(entry, "predecessors", where, required=False),
        successors=_id_list(entry, "successors", where, required=True),
        right_neighbor_id=_optional_int(entry, "right_neighbor_id", where),
        left_neighbor_id=_optional_int(entry, "left_neighbor_id", where),
    )


def _parse_crossing(entry: Any, where: str) -> PedestrianCrossing:
    crossing = PedestrianCrossing(
        id=_int(_get(entry, "id", where), f"{where}.id"),
        edge1=_polyline(entry, "edge1", where),
        edge2=_polyline(entry, "edge2", where),
    )
    # Edges are re-oriented later (either order is accepted); a crossing without area is not one.
    e1 = [(w.x, w.y) for w in crossing.edge1.waypoints]
    e2 = [(w.x, w.y) for w in crossing.edge2.waypoints]
    gap = max(min(math.dist(p, q) for q in e2) for p in e1)
    if gap < 0.05:
        raise DataError("its two edges coincide (no area)", field=where)
    return crossing


def _parse_drivable_area(entry: Any, where: str) -> DrivableArea:
    boundary = _polyline(entry, "area_boundary", where, min_points=3)
    return DrivableArea(id=_int(_get(entry, "id", where), f"{where}.id"), area_boundary=boundary.waypoints)
