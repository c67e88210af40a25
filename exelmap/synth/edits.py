"""Manual crossing edits as GeoJSON: reading, validation, and writing proposals for human review.

An edits file is a GeoJSON FeatureCollection. Each Feature is a Polygon with 4 corners (a crossing; the ring may
repeat its first corner as GeoJSON requires) and properties `log_id` and `change: "insert_crossing"`. Coordinates
are WGS84 longitude/latitude, as GeoJSON requires, so edits can be drawn over map tiles in QGIS or geojson.io; a
file with a top-level `"frame": "city"` holds AV2 city-frame metres (x, y) instead. Conversion uses av2's
city ↔ UTM ↔ WGS84 helpers for the log's city. Heights come from the log's ground-height raster.

Validation (each failure is one line naming the file and the feature index):

- a Polygon of exactly 4 distinct corners that does not intersect itself;
- a `log_id` of the dataset and `change == "insert_crossing"`;
- a plausible size: width (mean of the two shorter opposite sides) 1–10 m, length (mean of the two longer) 2–60 m;
- visible: inside the field of view of at least one frame of the log;
- no overlap with an existing crossing or another edit of the log (polygon IoU ≤ 0.05).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from av2.geometry.utm import CITY_ORIGIN_LATLONG_DICT, CityName, convert_city_coords_to_wgs84, convert_gps_to_utm
from numpy.typing import NDArray

from exelmap.data.dataset import LogView, PreparedDataset
from exelmap.data.elements import PED_CROSSING, MapElements
from exelmap.data.fov import crop_to_fov
from exelmap.data.prepare import PrepareConfig
from exelmap.data.schema import write_json_atomic
from exelmap.errors import DataError
from exelmap.synth.changes import polygon_crossing, polygon_iou

INSERT_CROSSING = "insert_crossing"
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


def _corners(feature: Any, where: str, city_frame: bool, city: str | None) -> NDArray[np.float64]:
    if not isinstance(feature, dict) or feature.get("type") != "Feature":
        raise DataError("not a GeoJSON Feature", path=where)
    geometry = feature.get("geometry")
    if not isinstance(geometry, dict) or geometry.get("type") != "Polygon":
        raise DataError(
            f"geometry is {None if not isinstance(geometry, dict) else geometry.get('type')}, expected a Polygon",
            path=where,
        )
    rings = geometry.get("coordinates")
    try:
        ring = np.asarray(rings[0], dtype=float)
    except (TypeError, ValueError, IndexError):
        raise DataError("Polygon coordinates are not a list of [x, y] positions", path=where) from None
    if ring.ndim != 2 or ring.shape[1] < 2 or not np.all(np.isfinite(ring)):
        raise DataError("Polygon coordinates are not finite [x, y] positions", path=where)
    ring = ring[:, :2]
    if len(ring) == 5 and np.allclose(ring[0], ring[-1]):
        ring = ring[:4]
    if len(ring) != 4 or len(np.unique(ring, axis=0)) != 4:
        raise DataError(f"a crossing needs exactly 4 distinct corners, got {len(ring)}", path=where)
    xy = ring if city_frame else wgs84_to_city(ring, city)
    polygon = shapely.Polygon(xy)
    if not polygon.is_valid or polygon.area <= 0:
        raise DataError("not a valid polygon (self-intersecting or degenerate)", path=where)
    return xy


def read_edits(paths: list[Path], dataset: PreparedDataset) -> list[CrossingEdit]:
    """Read and validate edit files against the dataset they apply to.

    Raises:
        DataError: the first invalid feature, naming the file and the feature index.
    """
    edits: list[CrossingEdit] = []
    polygons: dict[str, list[shapely.Polygon]] = {}
    logs = set(dataset.log_ids())
    views: dict[str, LogView] = {}
    for path in paths:
        try:
            doc = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DataError(f"unreadable GeoJSON: {e}", path=path) from None
        if (
            not isinstance(doc, dict)
            or doc.get("type") != "FeatureCollection"
            or not isinstance(doc.get("features"), list)
        ):
            raise DataError("not a GeoJSON FeatureCollection", path=path)
        frame = doc.get("frame", "wgs84")
        if frame not in ("wgs84", "city"):
            raise DataError(f"unknown frame {frame!r} (expected 'wgs84' or 'city')", path=path, field="frame")
        for index, feature in enumerate(doc["features"]):
            where = f"{path}: feature {index}"
            props = feature.get("properties") if isinstance(feature, dict) else None
            if not isinstance(props, dict):
                raise DataError("no properties", path=where)
            log_id = props.get("log_id")
            if log_id not in logs:
                raise DataError(f"unknown log_id {log_id!r} (not a converted log of {dataset.path})", path=where)
            if props.get("change") != INSERT_CROSSING:
                raise DataError(f"change is {props.get('change')!r}, expected {INSERT_CROSSING!r}", path=where)
            log = views.setdefault(log_id, LogView(dataset, log_id))
            if frame == "wgs84" and log.city is None:
                raise DataError("the log's city is unknown, so WGS84 cannot be converted", path=where)
            xy = _corners(feature, where, frame == "city", log.city)
            width, length = crossing_size(xy)
            if not (WIDTH_RANGE_M[0] <= width <= WIDTH_RANGE_M[1] and LENGTH_RANGE_M[0] <= length <= LENGTH_RANGE_M[1]):
                raise DataError(
                    f"implausible crossing size {width:.1f} m x {length:.1f} m (width {WIDTH_RANGE_M[0]:g}-"
                    f"{WIDTH_RANGE_M[1]:g} m, length {LENGTH_RANGE_M[0]:g}-{LENGTH_RANGE_M[1]:g} m)",
                    path=where,
                )
            poses = log.city_SE3_ego
            # Visibility first (with the nearest ego height), so a far-off edit is reported as such.
            nearest = np.argmin(np.linalg.norm(poses[:, :2, 3] - xy.mean(axis=0), axis=1))
            provisional = np.concatenate([xy, np.full((4, 1), poses[nearest, 2, 3])], axis=1)
            if visible_in_frames(polygon_crossing(provisional, 0), poses, dataset.config) == 0:
                raise DataError("not visible from any frame of the log", path=where)
            corners = np.concatenate([xy, log.heights(xy, where)[:, None]], axis=1)
            if log_id not in polygons:
                crossings = log.elements.take(np.nonzero(log.elements.kind == PED_CROSSING)[0])
                polygons[log_id] = crossings.polygons()
            polygon = shapely.Polygon(xy)
            worst = max((polygon_iou(polygon, p) for p in polygons[log_id]), default=0.0)
            if worst > MAX_OVERLAP_IOU:
                raise DataError(
                    f"overlaps an existing crossing or edit (IoU {worst:.2f} > {MAX_OVERLAP_IOU})", path=where
                )
            polygons[log_id].append(polygon)
            edits.append(CrossingEdit(log_id=log_id, corners=corners, where=where))
    return edits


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
