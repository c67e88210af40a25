"""Candidate crossing insertions for human review (`exelmap synth propose`).

After TbV's synthetic crossing insertion, placed where a reviewer would expect paint:

1. A waypoint is drawn on a lane centerline within 15 m of the ego trajectory: on the last 15 m of a lane that
   leads into an intersection (an intersection approach) with weight 0.9, elsewhere on non-intersection lanes with
   weight 0.2; lanes inside intersections are not used.
2. The crossing runs along the centerline's normal there, across the whole road: the normal line is cut by the
   union of the nearby non-intersection lane polygons, and the piece through the waypoint is the crossing's span.
3. Its width is drawn from N(3.5, 1) m, clipped to 2–4 m.
4. It is rejected if its span is under 3 m, if it comes within 1 m of an existing crossing or another proposal
   (stricter than the IoU ≤ 0.05 that edits must meet), or if it is in no frame's field of view.

The output is a GeoJSON file in WGS84 that a reviewer edits in a GIS and feeds back with `synth --edits`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray
from tqdm import tqdm

from exelmap.data.dataset import LogView, PreparedDataset
from exelmap.data.elements import LANE, PED_CROSSING, MapElements
from exelmap.data.geometry import arc_params, interp_ragged
from exelmap.data.outputs import check_output_file
from exelmap.data.prepare import PrepareConfig
from exelmap.errors import UsageError
from exelmap.synth.changes import log_rng, polygon_crossing
from exelmap.synth.edits import visible_in_frames, write_crossing_geojson

APPROACH_M = 15.0
NEAR_EGO_M = 15.0
WAYPOINT_SPACING_M = 1.0
CLEARANCE_M = 1.0


@dataclass(frozen=True)
class Proposal:
    """A proposed crossing: `(4, 3)` city-frame corners on the lane `element_id`, with its sampling weight."""

    log_id: str
    corners: NDArray[np.float64]
    element_id: int
    weight: float
    width: float


def _waypoints(lanes: MapElements, successors_in_intersection: NDArray[np.bool_]) -> tuple[np.ndarray, ...]:
    """Waypoints every metre along each lane centerline: positions, tangents, lane index, distance to lane end."""
    center = lanes.centerline
    params = arc_params(center, lanes.offsets)
    length = params[lanes.offsets[1:] - 1]
    counts = np.maximum((length // WAYPOINT_SPACING_M).astype(np.int64), 1)
    owner = np.repeat(np.arange(len(lanes)), counts)
    query = (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts) + 0.5) * WAYPOINT_SPACING_M
    query = np.minimum(query, length[owner])
    points = interp_ragged(center, lanes.offsets, params, owner, query)
    ahead = interp_ragged(center, lanes.offsets, params, owner, np.minimum(query + 0.5, length[owner]))
    behind = interp_ragged(center, lanes.offsets, params, owner, np.maximum(query - 0.5, 0.0))
    tangent = ahead[:, :2] - behind[:, :2]
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    to_end = length[owner] - query
    approach = successors_in_intersection[owner] & (to_end <= APPROACH_M)
    return points, tangent, owner, approach


def propose_log(dataset: PreparedDataset, log_id: str, per_log: int, seed: int, attempts: int = 200) -> list[Proposal]:
    """Up to `per_log` non-overlapping, visible crossing proposals for one log."""
    log = LogView(dataset, log_id)
    return place_crossings(
        log.elements, log.city_SE3_ego, dataset.config, per_log, log_rng(seed, log_id), log_id, attempts
    )


def place_crossings(
    elements: MapElements,
    city_SE3_ego: NDArray[np.float64],
    config: PrepareConfig,
    count: int,
    rng: np.random.Generator,
    log_id: str = "",
    attempts: int = 200,
) -> list[Proposal]:
    """Up to `count` crossings placed by the rule of the module docstring, clear of the map's crossings and of
    each other and seen in `config`'s field of view from some pose of `city_SE3_ego` `(N, 4, 4)`.

    The one rule for every crossing that is not read from a real map: proposals, and the demo world's own
    crossings (`exelmap.world.town`), so that a fake crossing cannot be told from a real one by its geometry.
    """
    is_lane = (elements.kind == LANE) & ~elements.is_intersection
    lanes = elements.take(np.nonzero(is_lane)[0])
    if len(lanes) == 0 or len(city_SE3_ego) == 0 or count < 1:
        return []
    intersection_ids = set(elements.element_id[elements.is_intersection].tolist())
    leads_in = np.asarray([any(s in intersection_ids for s in succ) for succ in lanes.successors], dtype=bool)
    points, tangent, owner, approach = _waypoints(lanes, leads_in)
    ego = city_SE3_ego[:, :2, 3]
    near = shapely.STRtree(shapely.points(ego))
    close = np.zeros(len(points), dtype=bool)
    hits = near.query(shapely.points(points[:, :2]), predicate="dwithin", distance=NEAR_EGO_M)
    close[np.unique(hits[0])] = True
    weight = np.where(approach, 0.9, 0.2) * close
    if weight.sum() == 0:
        return []
    lane_polygons = lanes.polygons()
    lane_tree = shapely.STRtree(lane_polygons)
    taken = elements.take(np.nonzero(elements.kind == PED_CROSSING)[0]).polygons()
    placed: list[Proposal] = []
    for _ in range(attempts):
        if len(placed) == count:
            break
        i = int(rng.choice(len(points), p=weight / weight.sum()))
        width = float(np.clip(rng.normal(3.5, 1.0), 2.0, 4.0))
        origin, t = points[i, :2], tangent[i]
        normal = np.array([-t[1], t[0]])
        line = shapely.LineString([origin - 40 * normal, origin + 40 * normal])
        nearby = [lane_polygons[j] for j in lane_tree.query(line)]
        road = shapely.union_all(shapely.make_valid(nearby)) if nearby else shapely.Polygon()
        spans = [g for g in shapely.get_parts(shapely.intersection(line, road)) if g.geom_type == "LineString"]
        span = next((g for g in spans if g.distance(shapely.Point(origin)) < 1e-6), None)
        if span is None or span.length < 3.0:
            continue
        a, b = np.asarray(span.coords)[[0, -1]]
        xy = np.array([a - t * width / 2, b - t * width / 2, b + t * width / 2, a + t * width / 2])
        polygon = shapely.Polygon(xy)
        # Stricter than edit validation: a proposal keeps clear of every crossing, not just a small overlap.
        if any(polygon.distance(p) < CLEARANCE_M for p in taken):
            continue
        corners = np.concatenate([xy, np.full((4, 1), points[i, 2])], axis=1)
        if visible_in_frames(polygon_crossing(corners, 0), city_SE3_ego, config) == 0:
            continue
        taken.append(polygon)
        placed.append(Proposal(log_id, corners, int(lanes.element_id[owner[i]]), float(weight[i]), width))
    return placed


def _is_proposals(path: Path) -> bool:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(doc, dict) and doc.get("type") == "FeatureCollection"


def propose(data: Path, out: Path, per_log: int = 3, seed: int = 0, progress: bool = True) -> list[Proposal]:
    """Write crossing proposals for every log of a prepared dataset as a WGS84 GeoJSON file (see module doc).

    Args:
        data: a prepared dataset.
        out: the GeoJSON file to write.
        per_log: proposals per log (fewer where the map leaves no room).
        seed: same seed, same proposals.
        progress: show a progress bar.

    Returns:
        The proposals written.

    Raises:
        UsageError: `per_log` below 1, or an `out` that is an input or an existing file not a GeoJSON of ours.
    """
    if per_log < 1:
        raise UsageError(f"--per-log must be at least 1, got {per_log}")
    out = Path(out)
    ours = out.suffix.lower() in (".geojson", ".json") and out.is_file() and _is_proposals(out)
    check_output_file(out, [data], is_ours=ours)
    dataset = PreparedDataset(data)
    proposals = []
    for log_id in tqdm(dataset.log_ids(), desc="propose", unit="log", disable=not progress):
        proposals += propose_log(dataset, log_id, per_log, seed)
    features: list[dict[str, Any]] = [
        {
            "log_id": p.log_id,
            "corners": p.corners,
            "change": "insert_crossing",
            "lane_element_id": p.element_id,
            "weight": p.weight,
            "width_m": round(p.width, 2),
        }
        for p in proposals
    ]
    write_crossing_geojson(out, features, {log_id: dataset.city(log_id) for log_id in {p.log_id for p in proposals}})
    return proposals
