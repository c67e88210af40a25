"""Manual map edits as GeoJSON: reading, validation, and writing proposals for human review.

An edits file is a GeoJSON FeatureCollection of two kinds of Feature, each with a `log_id` property:

- `change: "insert_crossing"`: a Polygon with 4 corners (a crossing; the ring may repeat its first corner as GeoJSON
  requires), added to the stale map;
- `change: "retype_boundary"`: the stale map gives a lane boundary another type (a marking change). Properties
  `lane_segment_id` (an AV2 lane segment of the log's map; the element holding it is retyped), `side` ("left" or
  "right", in the lane's direction of travel) and `boundary_type` ("none", "solid" or "dashed", the type the stale
  map has; it must differ from the map's). The geometry is null, or a LineString that lies within
  `BOUNDARY_MATCH_M` of the named boundary (a check that the right line was named). The copies of the line in the
  neighbouring lanes are retyped with it (`exelmap.synth.marking`).
 Coordinates
are WGS84 longitude/latitude, as GeoJSON requires, so edits can be drawn over map tiles in QGIS or geojson.io; a
file with a top-level `"frame": "city"` holds AV2 city-frame metres (x, y) instead. Conversion uses av2's
city ↔ UTM ↔ WGS84 helpers for the log's city. Heights come from the log's ground-height raster.

Validation of a crossing (each failure is one line naming the file and the feature index):

- a Polygon of one ring with exactly 4 distinct corners that does not intersect itself: 4 positions, or 5 with the
  last repeating the first exactly (RFC 7946); each position 2 or 3 JSON numbers (strings and booleans are refused,
  not converted), WGS84 within ±180° / ±90°;
- a `log_id` of the dataset and `change == "insert_crossing"` (or `"inserted"` with `kind: "ped_crossing"`: a
  feature of `exelmap update`'s `changes.geojson` that a reviewer kept);
- a plausible size: width (mean of the two shorter opposite sides) 1–10 m, length (mean of the two longer) 2–60 m;
- visible: inside the field of view of at least one frame of the log;
- no overlap with an existing crossing or another edit of the log (polygon IoU ≤ 0.05).

A boundary edit is refused for an unknown lane segment, a crossing, another side or type name, a type equal to the
map's, a lane not visible from any frame, a second edit of the same boundary, or a LineString off the boundary.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import shapely
from av2.geometry.utm import CITY_ORIGIN_LATLONG_DICT, CityName, convert_city_coords_to_wgs84, convert_gps_to_utm
from numpy.typing import NDArray

from exelmap.data.change import SIDES
from exelmap.data.checks import positions, read_json
from exelmap.data.dataset import LogView, PreparedDataset
from exelmap.data.elements import LANE, PED_CROSSING, MapElements
from exelmap.data.fov import crop_to_fov
from exelmap.data.marks import BOUNDARY_TYPE_NAMES
from exelmap.data.prepare import PrepareConfig
from exelmap.data.schema import write_json_atomic
from exelmap.errors import DataError
from exelmap.synth.changes import polygon_crossing, polygon_iou

INSERT_CROSSING = "insert_crossing"
RETYPE_BOUNDARY = "retype_boundary"
TYPE_OF_NAME = {name: t for t, name in enumerate(BOUNDARY_TYPE_NAMES)}
BOUNDARY_MATCH_M = 1.0
DETECTED_INSERTION = "inserted"  # a crossing `exelmap update` detected (changes.geojson), kept by a reviewer
WIDTH_RANGE_M = (1.0, 10.0)
LENGTH_RANGE_M = (2.0, 60.0)
MAX_OVERLAP_IOU = 0.05


@dataclass(frozen=True)
class CrossingEdit:
    """One validated crossing edit.

    Args:
        log_id: the log it applies to.
        corners: `(4, 3)` city-frame corners, z from the ground raster.
        where: "FILE: feature I", for messages.
    """

    log_id: str
    corners: NDArray[np.float64]
    where: str


@dataclass(frozen=True)
class BoundaryEdit:
    """One validated boundary retype.

    Args:
        log_id: the log it applies to.
        element_id: the lane element whose boundary is retyped (the one holding the named AV2 lane segment).
        side: "left" or "right".
        stale_type: the boundary type of the stale map.
        where: "FILE: feature I", for messages.
    """

    log_id: str
    element_id: int
    side: Literal["left", "right"]
    stale_type: int
    where: str


def wgs84_to_city(lon_lat: NDArray[np.float64], city: str) -> NDArray[np.float64]:
    """`(N, 2)` WGS84 (longitude, latitude) → `(N, 2)` city-frame metres, through av2's UTM helpers."""
    name = CityName(city)
    origin = np.asarray(convert_gps_to_utm(*CITY_ORIGIN_LATLONG_DICT[name], name))
    utm = np.asarray([convert_gps_to_utm(lat, lon, name) for lon, lat in np.asarray(lon_lat, dtype=float)])
    return utm.reshape(-1, 2) - origin


def city_to_wgs84(xy: NDArray[np.float64], city: str) -> NDArray[np.float64]:
    """`(N, 2)` city-frame metres → `(N, 2)` WGS84 (longitude, latitude)."""
    lat_lon = convert_city_coords_to_wgs84(np.asarray(xy, dtype=float).reshape(-1, 2), CityName(city))
    return lat_lon[:, ::-1]


def crossing_size(corners: NDArray[np.float64]) -> tuple[float, float]:
    """`(width, length)` of a 4-corner crossing: means of its shorter and its longer pair of opposite sides."""
    sides = np.linalg.norm(np.roll(corners[:, :2], -1, axis=0) - corners[:, :2], axis=1)
    pairs = sorted([(sides[0] + sides[2]) / 2, (sides[1] + sides[3]) / 2])
    return float(pairs[0]), float(pairs[1])


def visible_in_frames(element: MapElements, city_SE3_ego: NDArray[np.float64], config: PrepareConfig) -> int:
    """Number of frames in whose field of view the element appears (with the dataset's crop settings)."""
    crops = crop_to_fov(element, city_SE3_ego, config.fov_x, config.fov_y, config.num_points, config.min_piece_length)
    return int(np.count_nonzero(np.diff(crops.frame_offsets)))


def _corners(feature: dict[str, Any], where: str, city_frame: bool, city: str | None) -> NDArray[np.float64]:
    """`(4, 2)` city-frame corners of a feature's Polygon, validated on the raw JSON values."""
    geometry = feature.get("geometry")
    if not isinstance(geometry, dict) or geometry.get("type") != "Polygon":
        found = geometry.get("type") if isinstance(geometry, dict) else type(geometry).__name__
        raise DataError(f"geometry is {found!r}, expected a Polygon", path=where, field="geometry")
    rings = geometry.get("coordinates")
    if not isinstance(rings, list) or len(rings) != 1:
        raise DataError(
            "Polygon coordinates must be a list holding one ring (a crossing has no holes)",
            path=where,
            field="geometry.coordinates",
        )
    ring = positions(rings[0], (2, 3), where, "geometry.coordinates[0]")[:, :2]
    # RFC 7946: a closed ring repeats its first position exactly. An open 4-corner ring is accepted too.
    if len(ring) == 5 and np.array_equal(ring[0], ring[-1]):
        ring = ring[:4]
    if len(ring) != 4 or len(np.unique(ring, axis=0)) != 4:
        closed = len(ring) > 1 and np.array_equal(ring[0], ring[-1])
        raise DataError(
            f"a crossing needs exactly 4 distinct corners, got {len(ring) - closed} positions"
            + ("" if closed or len(ring) < 5 else " (an open ring: the last position does not repeat the first)"),
            path=where,
            field="geometry.coordinates[0]",
        )
    if not city_frame and not (np.all(np.abs(ring[:, 0]) <= 180) and np.all(np.abs(ring[:, 1]) <= 90)):
        raise DataError(
            'not WGS84 longitude/latitude (|lon| <= 180, |lat| <= 90); city-frame files need "frame": "city"',
            path=where,
            field="geometry.coordinates[0]",
        )
    # Snapped to the millimetre: 9 decimals of a degree (the precision GeoJSON files are written with) are 0.1 mm,
    # and a crossing that went through WGS84 must not differ from one read from a map by that noise.
    xy = np.round(ring if city_frame else wgs84_to_city(ring, city), 3)
    polygon = shapely.Polygon(xy)
    if not polygon.is_valid or polygon.area <= 0:
        raise DataError("not a valid polygon (self-intersecting or degenerate)", path=where)
    return xy


@dataclass(frozen=True)
class _Parsed:
    log_id: str
    xy: NDArray[np.float64]
    where: str


def _boundary_edit(
    feature: dict[str, Any], props: dict[str, Any], log: LogView, where: str, city_frame: bool
) -> BoundaryEdit:
    """A `retype_boundary` feature checked against the log's map (see the module docstring)."""
    lane_id, side, name = props.get("lane_segment_id"), props.get("side"), props.get("boundary_type")
    if not isinstance(lane_id, int) or isinstance(lane_id, bool):
        raise DataError(f"is {json.dumps(lane_id)[:40]}, expected an integer", path=where, field="lane_segment_id")
    elements = log.elements
    holding = [k for k, ids in enumerate(elements.source_ids) if lane_id in ids]
    if not holding:
        raise DataError(f"no lane segment {lane_id} in the log's map", path=where, field="lane_segment_id")
    index = holding[0]
    if elements.kind[index] != LANE:
        raise DataError(f"{lane_id} is a crossing, not a lane", path=where, field="lane_segment_id")
    if side not in SIDES:
        raise DataError(f"is {json.dumps(side)[:40]}, expected 'left' or 'right'", path=where, field="side")
    if name not in TYPE_OF_NAME:
        raise DataError(
            f"is {json.dumps(name)[:40]}, expected one of {', '.join(BOUNDARY_TYPE_NAMES)}",
            path=where,
            field="boundary_type",
        )
    current = int((elements.left_type if side == "left" else elements.right_type)[index])
    if TYPE_OF_NAME[name] == current:
        raise DataError(f"the map's {side} boundary of {lane_id} is {name} already", path=where, field="boundary_type")
    a, b = elements.offsets[index], elements.offsets[index + 1]
    line = shapely.LineString((elements.left if side == "left" else elements.right)[a:b, :2])
    geometry = feature.get("geometry")
    if geometry is not None:
        if not isinstance(geometry, dict) or geometry.get("type") != "LineString":
            found = geometry.get("type") if isinstance(geometry, dict) else type(geometry).__name__
            raise DataError(f"geometry is {found!r}, expected null or a LineString", path=where, field="geometry")
        xy = positions(geometry.get("coordinates"), (2, 3), where, "geometry.coordinates")[:, :2]
        xy = xy if city_frame else wgs84_to_city(xy, log.city)
        off = float(np.max(shapely.distance(shapely.points(xy), line)))
        if off > BOUNDARY_MATCH_M:
            raise DataError(
                f"the LineString is {off:.1f} m from the {side} boundary of {lane_id} (at most {BOUNDARY_MATCH_M:g} m)",
                path=where,
                field="geometry",
            )
    if not visible_in_frames(elements.take([index]), log.city_SE3_ego, log.dataset.config):
        raise DataError(f"lane segment {lane_id} is not visible from any frame of the log", path=where)
    return BoundaryEdit(log.log_id, int(elements.element_id[index]), side, TYPE_OF_NAME[name], where)


def _parse_file(path: Path, dataset: PreparedDataset, views: dict[str, LogView]) -> list[_Parsed | BoundaryEdit]:
    """Every feature of one file checked on its own (shape, log, kind of change, size)."""
    doc = read_json(path, "GeoJSON")
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection" or not isinstance(doc.get("features"), list):
        raise DataError("not a GeoJSON FeatureCollection", path=path)
    frame = doc.get("frame", "wgs84")
    if frame not in ("wgs84", "city"):
        raise DataError(f"unknown frame {frame!r} (expected 'wgs84' or 'city')", path=path, field="frame")
    logs = set(dataset.log_ids())
    parsed = []
    for index, feature in enumerate(doc["features"]):
        where = f"{path}: feature {index}"
        if not isinstance(feature, dict) or feature.get("type") != "Feature":
            raise DataError("not a GeoJSON Feature", path=where)
        props = feature.get("properties")
        if not isinstance(props, dict):
            raise DataError("no properties", path=where, field="properties")
        log_id = props.get("log_id")
        if not isinstance(log_id, str):
            raise DataError(f"log_id is {json.dumps(log_id)[:60]}, expected a string", path=where, field="log_id")
        if log_id not in logs:
            raise DataError(
                f"unknown log_id {log_id[:60]!r} (not a converted log of {dataset.path})", path=where, field="log_id"
            )
        change = props.get("change")
        log = views.setdefault(log_id, LogView(dataset, log_id))
        if frame == "wgs84" and log.city is None:
            raise DataError("the log's city is unknown, so WGS84 cannot be converted", path=where)
        if change == RETYPE_BOUNDARY:
            parsed.append(_boundary_edit(feature, props, log, where, frame == "city"))
            continue
        if change not in (INSERT_CROSSING, DETECTED_INSERTION) or props.get("kind", "ped_crossing") != "ped_crossing":
            raise DataError(
                f"change is {json.dumps(change)[:60]} of kind {json.dumps(props.get('kind'))[:30]}, expected "
                f"{INSERT_CROSSING!r}, {RETYPE_BOUNDARY!r} (or an 'inserted' ped_crossing of `exelmap update`; "
                "remove other features)",
                path=where,
                field="change",
            )
        xy = _corners(feature, where, frame == "city", log.city)
        width, length = crossing_size(xy)
        if not (WIDTH_RANGE_M[0] <= width <= WIDTH_RANGE_M[1] and LENGTH_RANGE_M[0] <= length <= LENGTH_RANGE_M[1]):
            raise DataError(
                f"implausible crossing size {width:.1f} m x {length:.1f} m (width {WIDTH_RANGE_M[0]:g}-"
                f"{WIDTH_RANGE_M[1]:g} m, length {LENGTH_RANGE_M[0]:g}-{LENGTH_RANGE_M[1]:g} m)",
                path=where,
            )
        parsed.append(_Parsed(log_id, xy, where))
    return parsed


def _check_log(log: LogView, edits: list[_Parsed], config: PrepareConfig) -> list[CrossingEdit]:
    """Visibility and overlap of one log's edits, all at once (one crop for all of them, a spatial index)."""
    poses = log.city_SE3_ego
    # Visibility first (with the nearest ego height), so a far-off edit is reported as such.
    centres = np.stack([e.xy.mean(axis=0) for e in edits])
    nearest = np.argmin(np.linalg.norm(poses[None, :, :2, 3] - centres[:, None], axis=2), axis=1)
    provisional = MapElements.concatenate(
        [
            polygon_crossing(np.concatenate([e.xy, np.full((4, 1), poses[n, 2, 3])], axis=1), k)
            for k, (e, n) in enumerate(zip(edits, nearest, strict=True))
        ]
    )
    crops = crop_to_fov(provisional, poses, config.fov_x, config.fov_y, config.num_points, config.min_piece_length)
    for k in np.setdiff1d(np.arange(len(edits)), crops.element_index):
        raise DataError("not visible from any frame of the log", path=edits[k].where)
    existing = log.elements.take(np.nonzero(log.elements.kind == PED_CROSSING)[0]).polygons()
    new = [shapely.Polygon(e.xy) for e in edits]
    tree = shapely.STRtree(existing + new)
    for k, polygon in enumerate(new):
        # Existing crossings and the edits before this one (an edit never overlaps itself).
        others = [int(j) for j in tree.query(polygon) if j < len(existing) or j - len(existing) < k]
        worst = max((polygon_iou(polygon, tree.geometries[j]) for j in others), default=0.0)
        if worst > MAX_OVERLAP_IOU:
            raise DataError(
                f"overlaps an existing crossing or edit (IoU {worst:.2f} > {MAX_OVERLAP_IOU})", path=edits[k].where
            )
    return [
        CrossingEdit(
            log_id=e.log_id, corners=np.concatenate([e.xy, log.heights(e.xy, e.where)[:, None]], axis=1), where=e.where
        )
        for e in edits
    ]


def read_edits(paths: list[Path], dataset: PreparedDataset) -> list[CrossingEdit | BoundaryEdit]:
    """Read and validate edit files against the dataset they apply to, in near-linear time.

    Every feature is first checked on its own, in file order; then each log's crossings are checked together for
    visibility and overlap (one crop, a spatial index).

    Raises:
        DataError: the first invalid feature found, naming the file, the feature index and the field.
    """
    views: dict[str, LogView] = {}
    parsed = [p for path in paths for p in _parse_file(Path(path), dataset, views)]
    by_log: dict[str, list[_Parsed]] = {}
    seen: dict[tuple[str, int, str], str] = {}
    for p in parsed:
        if isinstance(p, BoundaryEdit):
            first = seen.setdefault((p.log_id, p.element_id, p.side), p.where)
            if first != p.where:
                raise DataError(f"retypes the same boundary as {first}", path=p.where)
        else:
            by_log.setdefault(p.log_id, []).append(p)
    checked = {log_id: iter(_check_log(views[log_id], edits, dataset.config)) for log_id, edits in by_log.items()}
    return [p if isinstance(p, BoundaryEdit) else next(checked[p.log_id]) for p in parsed]


def write_crossing_geojson(path: Path, features: list[dict[str, Any]], cities: dict[str, str | None]) -> None:
    """Write crossing polygons as a WGS84 GeoJSON FeatureCollection that `read_edits` accepts.

    Args:
        path: output file.
        features: dicts with `log_id`, `corners` (`(4, 2+)` city frame) and any extra properties.
        cities: log id → AV2 city.
    """
    out = []
    for f in features:
        city = cities[f["log_id"]]
        if city is None:
            raise DataError("the log's city is unknown, so WGS84 cannot be written", log_id=f["log_id"])
        ring = city_to_wgs84(np.asarray(f["corners"])[:, :2], city)
        ring = np.concatenate([ring, ring[:1]])
        props = {k: v for k, v in f.items() if k != "corners"}
        props.setdefault("change", INSERT_CROSSING)
        out.append(
            {
                "type": "Feature",
                "properties": props,
                "geometry": {
                    "type": "Polygon",
                    "coordinates": [[[round(x, 9), round(y, 9)] for x, y in ring.tolist()]],
                },
            }
        )
    write_json_atomic({"type": "FeatureCollection", "features": out}, Path(path))
