"""Procedural towns written in the exact AV2 sensor-log layout, so `prepare` reads them like real logs.

A town is a grid of intersections joined by two-way roads (one or two lanes per direction, right-hand traffic).
Each log folder gets what a real AV2 log has:

- `map/log_map_archive_<log_id>____<CITY>_city_<n>.json`: lane segments with mark types, successors, predecessors
  and neighbours (the innermost lane's left neighbour drives the other way), intersection connectors
  (straight, left and right turns), crossings near the drive (placed by the rule crossing proposals follow),
  drivable areas;
- `map/<log_id>_ground_height_surface____<CITY>.npy` + `map/<log_id>___img_Sim2_city.json`: a ground-height raster;
- `city_SE3_egovehicle.feather`: an ego trajectory along the lane graph at `pose_rate_hz`;
- `calibration/intrinsics.feather`, `calibration/egovehicle_SE3_sensor.feather`: a 7-ring-camera rig with
  AV2-like intrinsics and extrinsics (camera frame: x right, y down, z forward).

Everything is drawn from one seed: the same seed gives the same bytes.
"""

from __future__ import annotations

import itertools
import json
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from av2.geometry.geometry import mat_to_quat
from av2.geometry.utm import CityName
from pyarrow import feather

from exelmap.data.av2_map import parse_map_dict
from exelmap.data.cameras import RING_CAMERAS
from exelmap.data.prepare import PrepareConfig
from exelmap.data.resegment import lane_elements
from exelmap.synth.propose import place_crossings
from exelmap.world.render import Paint, write_camera_images

# Ring camera yaw (degrees, ego frame, counter-clockwise from forward) and image size (width, height), as in AV2.
_RIG: dict[str, tuple[float, tuple[int, int]]] = {
    "ring_front_center": (0.0, (1550, 2048)),
    "ring_front_left": (45.0, (2048, 1550)),
    "ring_front_right": (-45.0, (2048, 1550)),
    "ring_side_left": (99.0, (2048, 1550)),
    "ring_side_right": (-99.0, (2048, 1550)),
    "ring_rear_left": (153.0, (2048, 1550)),
    "ring_rear_right": (-153.0, (2048, 1550)),
}
# Height of the ego frame's origin (the rear axle) above the ground: 0.27–0.38 m in the real fixture logs (pose z
# against the ground-height raster), so the road surface lies near z = -0.33 m in the ego frame, as in AV2.
EGO_ABOVE_GROUND_M = 0.33
# Camera axes (x right, y down, z forward) expressed in the ego frame (x forward, y left, z up), yaw 0.
_EGO_R_CAM0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class WorldConfig:
    """Configuration of one generated town and log.

    Args:
        grid: intersections per side of the square town grid.
        block_m: distance between neighbouring intersection centres, metres.
        lane_width: metres.
        max_lanes_per_direction: each road gets 1 … this many lanes per direction.
        crossings: pedestrian crossings placed near the drive, by the rule crossing proposals follow
            (`exelmap.synth.propose.place_crossings`): a fake crossing made by proposing one is drawn from the
            same distribution as the world's own, so only the paint in the images tells them apart.
        duration_s: length of the ego trajectory, seconds.
        pose_rate_hz: ego pose rate (AV2 poses run at about 170 Hz; 20 Hz is plenty for 2–10 Hz frames).
        speed_mps: mean ego speed.
        city: AV2 city whose frame the town is placed in (for city ↔ WGS84 conversion).
        origin_m: city-frame position of the town's first intersection.
        raster_resolution_m: ground-height raster cell size.
        render: write camera images of the painted world (`exelmap.world.render`).
        image_rate_hz: camera frame rate of the rendered images.
        image_scale: rendered image size relative to the calibrated size (the calibration keeps full size).
        real_changes: crossings near the drive that the map and the world disagree on, each way: this many are
            painted but not mapped (to insert) and as many mapped but not painted (to delete). They are listed in
            `map_changes.json` in the TbV label format, for `exelmap synth tbv`.
        twin: write the unchanged twin of the log with `real_changes`: the same town, drive, map and rig (all
            drawn from the same seed), under another log id (`twin_log_id`), with the world painted exactly as
            mapped and an empty change list. A changed log and its twin give a model that does not read the images
            the same input frame for frame, so on a set of such pairs it cannot score above chance.
    """

    grid: int = 3
    block_m: float = 80.0
    lane_width: float = 3.5
    max_lanes_per_direction: int = 2
    crossings: int = 5
    duration_s: float = 16.0
    pose_rate_hz: float = 20.0
    speed_mps: float = 8.0
    city: str = "PIT"
    origin_m: tuple[float, float] = (2000.0, 1500.0)
    raster_resolution_m: float = 1.0
    render: bool = True
    image_rate_hz: float = 2.0
    image_scale: float = 0.125
    real_changes: int = 0
    twin: bool = False


def twin_log_id(log_id: str) -> str:
    """The log id of the unchanged twin of the generated log `log_id` (`WorldConfig.twin`)."""
    return str(uuid.uuid5(uuid.UUID(log_id), "unchanged twin"))


@dataclass
class _Lane:
    id: int
    left: np.ndarray  # (N, 3) city frame
    right: np.ndarray
    left_mark: str
    right_mark: str
    is_intersection: bool
    successors: list[int]
    predecessors: list[int]
    left_neighbor: int | None = None
    right_neighbor: int | None = None


class _Town:
    """Geometry and topology of one generated town (city frame)."""

    def __init__(self, config: WorldConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng
        self.lanes: dict[int, _Lane] = {}
        self.crossings: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.areas: list[np.ndarray] = []
        self._next_id = int(rng.integers(10_000_000, 20_000_000))
        g = config.grid
        # Lanes per direction for horizontal roads (row j) and vertical roads (column i).
        self.h_lanes = rng.integers(1, config.max_lanes_per_direction + 1, size=g)
        self.v_lanes = rng.integers(1, config.max_lanes_per_direction + 1, size=g)
        # (node, "in" | "out", direction from the node along the road, lane k) -> id of the lane ending / starting.
        self.ends: dict[tuple, int] = {}
        self._innermost: dict[tuple, list[int]] = {}
        self._build()

    # -- helpers -----------------------------------------------------------------------------------------
    def new_id(self) -> int:
        self._next_id += int(self.rng.integers(1, 50))
        return self._next_id

    def ground(self, xy: np.ndarray) -> np.ndarray:
        """Ground height (metres) at city-frame `(N, 2)` points: a gentle slope with a long wave."""
        x, y = xy[..., 0] - self.config.origin_m[0], xy[..., 1] - self.config.origin_m[1]
        return 60.0 + 0.02 * x + 0.01 * y + 0.8 * np.sin(x / 70.0) * np.cos(y / 90.0)

    def lift(self, xy: np.ndarray) -> np.ndarray:
        return np.concatenate([xy, self.ground(xy)[..., None]], axis=-1)

    def node(self, i: int, j: int) -> np.ndarray:
        ox, oy = self.config.origin_m
        return np.array([ox + i * self.config.block_m, oy + j * self.config.block_m])

    def mouth(self, i: int, j: int) -> float:
        """Half size of the intersection box at node (i, j)."""
        return float(max(self.h_lanes[j], self.v_lanes[i]) * self.config.lane_width + 3.0)

    # -- roads -------------------------------------------------------------------------------------------
    def _build(self) -> None:
        g = self.config.grid
        for j in range(g):
            for i in range(g - 1):
                self._road((i, j), (i + 1, j), int(self.h_lanes[j]))
        for i in range(g):
            for j in range(g - 1):
                self._road((i, j), (i, j + 1), int(self.v_lanes[i]))
        for i in range(g):
            for j in range(g):
                self._intersection(i, j)

    def _road(self, a: tuple[int, int], b: tuple[int, int], n: int) -> None:
        """Two-way road from node a to node b with n lanes per direction."""
        lw = self.config.lane_width
        pa_, pb = self.node(*a), self.node(*b)
        axis = (pb - pa_) / np.linalg.norm(pb - pa_)
        start = pa_ + axis * self.mouth(*a)
        end = pb - axis * self.mouth(*b)
        self.areas.append(self._rect(start, end, n * lw))
        length = float(np.linalg.norm(end - start))
        cut = float(self.rng.uniform(0.25, 0.45)) * length
        for direction, (s, e, na, nb) in enumerate(((start, end, a, b), (end, start, b, a))):
            fwd = (e - s) / np.linalg.norm(e - s)
            right = np.array([fwd[1], -fwd[0]])
            ids_per_lane = []
            # Every lane of the road is split into AV2 segments at the same, mirror-symmetric places, so neighbours
            # (also opposite-direction ones) span the same stretch; near the stop line a dashed divider turns solid.
            cuts = [0.0, 12.0, cut, length - cut, length - 12.0, length]
            for k in range(n):
                left_off, right_off = k * lw, (k + 1) * lw
                left_mark = "DOUBLE_SOLID_YELLOW" if k == 0 else "DASHED_WHITE"
                right_mark = "SOLID_WHITE" if k == n - 1 else "DASHED_WHITE"
                ids = []
                for c0, c1 in itertools.pairwise(cuts):
                    near_stop = c1 == length and n > 1
                    lm = "SOLID_WHITE" if near_stop and left_mark == "DASHED_WHITE" else left_mark
                    rm = "SOLID_WHITE" if near_stop and right_mark == "DASHED_WHITE" else right_mark
                    ts = np.linspace(c0, c1, max(2, int((c1 - c0) / 10.0) + 1))
                    center = s[None] + ts[:, None] * fwd[None]
                    lane = _Lane(
                        id=self.new_id(),
                        left=self.lift(center + right * left_off),  # right-hand traffic: lanes right of the axis
                        right=self.lift(center + right * right_off),
                        left_mark=lm,
                        right_mark=rm,
                        is_intersection=False,
                        successors=[],
                        predecessors=[],
                    )
                    self.lanes[lane.id] = lane
                    if ids:
                        self._link(ids[-1], lane.id)
                    ids.append(lane.id)
                ids_per_lane.append(ids)
                self.ends[(nb, "in", tuple(np.round(-fwd).astype(int)), k)] = ids[-1]
                self.ends[(na, "out", tuple(np.round(fwd).astype(int)), k)] = ids[0]
            # Same-direction neighbours share a boundary (stored twice, identically).
            for k in range(n - 1):
                for left_id, right_id in zip(ids_per_lane[k], ids_per_lane[k + 1], strict=True):
                    self.lanes[left_id].right_neighbor = right_id
                    self.lanes[right_id].left_neighbor = left_id
            self._innermost[(a, b, direction)] = ids_per_lane[0]
        # The innermost lanes of the two directions are each other's (opposite-direction) left neighbours.
        for x, y in zip(self._innermost[(a, b, 0)], reversed(self._innermost[(a, b, 1)]), strict=False):
            self.lanes[x].left_neighbor = y
            self.lanes[y].left_neighbor = x

    def _rect(self, s: np.ndarray, e: np.ndarray, half_width: float) -> np.ndarray:
        fwd = (e - s) / np.linalg.norm(e - s)
        left = np.array([-fwd[1], fwd[0]]) * half_width
        return self.lift(np.array([s + left, e + left, e - left, s - left, s + left]))

    def _link(self, a: int, b: int) -> None:
        self.lanes[a].successors.append(b)
        self.lanes[b].predecessors.append(a)

    # -- intersections -----------------------------------------------------------------------------------
    def _intersection(self, i: int, j: int) -> None:
        node = (i, j)
        center, m = self.node(i, j), self.mouth(i, j)
        self.areas.append(self._rect(center - np.array([m, 0.0]), center + np.array([m, 0.0]), m))
        for d_in in self._directions(node, "in"):  # unit vector from the node along the road the lane comes from
            travel = -np.asarray(d_in, dtype=float)
            n_in = self._count(node, "in", d_in)
            for d_out in self._directions(node, "out"):
                exit_dir = np.asarray(d_out, dtype=float)
                if np.allclose(exit_dir, -travel):
                    continue  # no U-turns
                n_out = self._count(node, "out", d_out)
                turn = travel[0] * exit_dir[1] - travel[1] * exit_dir[0]  # > 0 left, < 0 right, 0 straight
                if turn == 0:
                    pairs = [(k, k) for k in range(min(n_in, n_out))]
                else:
                    pairs = [(0, 0)] if turn > 0 else [(n_in - 1, n_out - 1)]
                for k_in, k_out in pairs:
                    self._connector(self.ends[(node, "in", d_in, k_in)], self.ends[(node, "out", d_out, k_out)])

    def place_crossings(self, city_SE3_ego: np.ndarray) -> None:
        """`config.crossings` crossings near the drive `(N, 4, 4)`, placed as proposals are (on the lane elements
        `prepare` makes of this town's map, so both see the same lanes)."""
        lanes = lane_elements(parse_map_dict(self.map_json(), Path("town.json")).static_map)
        placed = place_crossings(lanes, city_SE3_ego, PrepareConfig(), self.config.crossings, self.rng)
        for p in placed:
            c = p.corners
            self.crossings[self.new_id()] = (self.lift(c[[0, 1], :2]), self.lift(c[[3, 2], :2]))

    def _directions(self, node: tuple[int, int], io: str) -> list[tuple[int, int]]:
        return sorted({d for (nd, kind, d, _) in self.ends if nd == node and kind == io})

    def _count(self, node: tuple[int, int], io: str, d: tuple[int, int]) -> int:
        return sum(1 for (nd, kind, dd, _) in self.ends if nd == node and kind == io and dd == d)

    def _connector(self, src: int, dst: int) -> None:
        """An intersection lane from the end of `src` to the start of `dst`: quadratic Bézier boundaries."""
        a, b = self.lanes[src], self.lanes[dst]
        p0_l, p0_r = a.left[-1, :2], a.right[-1, :2]
        p2_l, p2_r = b.left[0, :2], b.right[0, :2]
        d0 = a.left[-1, :2] - a.left[-2, :2]
        d2 = b.left[1, :2] - b.left[0, :2]
        t = np.linspace(0.0, 1.0, 12)[:, None]

        def curve(p0: np.ndarray, p2: np.ndarray) -> np.ndarray:
            cross = d0[0] * d2[1] - d0[1] * d2[0]
            if abs(cross) < 1e-9:  # straight through
                return p0 + t * (p2 - p0)
            s = ((p2 - p0)[0] * d2[1] - (p2 - p0)[1] * d2[0]) / cross
            p1 = p0 + s * d0
            return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2

        lane = _Lane(
            id=self.new_id(),
            left=self.lift(curve(p0_l, p2_l)),
            right=self.lift(curve(p0_r, p2_r)),
            left_mark="NONE",
            right_mark="NONE",
            is_intersection=True,
            successors=[],
            predecessors=[],
        )
        self.lanes[lane.id] = lane
        self._link(src, lane.id)
        self._link(lane.id, dst)

    # -- output ------------------------------------------------------------------------------------------
    def paint(self, unpainted: set[int]) -> Paint:
        """The ground paint of the world: roads, lane markings, and every crossing not in `unpainted`."""
        lines = []
        for lane in self.lanes.values():
            for line, mark in ((lane.left, lane.left_mark), (lane.right, lane.right_mark)):
                if mark != "NONE":
                    lines.append((line[:, :2], mark))
        crossings = [(e1[:, :2], e2[:, :2]) for cid, (e1, e2) in self.crossings.items() if cid not in unpainted]
        return Paint(road=[a[:, :2] for a in self.areas], lines=lines, crossings=crossings)

    def map_json(self, unmapped: set[int] = frozenset()) -> dict[str, Any]:
        def points(a: np.ndarray) -> list[dict[str, float]]:
            return [{"x": round(float(p[0]), 3), "y": round(float(p[1]), 3), "z": round(float(p[2]), 3)} for p in a]

        lanes = {
            str(lane.id): {
                "id": lane.id,
                "is_intersection": lane.is_intersection,
                "lane_type": "VEHICLE",
                "left_lane_boundary": points(lane.left),
                "left_lane_mark_type": lane.left_mark,
                "right_lane_boundary": points(lane.right),
                "right_lane_mark_type": lane.right_mark,
                "successors": lane.successors,
                "predecessors": lane.predecessors,
                "right_neighbor_id": lane.right_neighbor,
                "left_neighbor_id": lane.left_neighbor,
            }
            for lane in self.lanes.values()
        }
        crossings = {
            str(cid): {"edge1": points(e1), "edge2": points(e2), "id": cid}
            for cid, (e1, e2) in self.crossings.items()
            if cid not in unmapped
        }
        areas = {}
        for poly in self.areas:
            aid = self.new_id()
            areas[str(aid)] = {"area_boundary": points(poly), "id": aid}
        return {"pedestrian_crossings": crossings, "lane_segments": lanes, "drivable_areas": areas}

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """A drive along the lane graph: `(N,)` timestamps offsets (s) and `(N, 4, 4)` city_SE3_ego."""
        cfg = self.config
        current = int(self.rng.choice(sorted(i for i, lane in self.lanes.items() if not lane.is_intersection)))
        needed = cfg.speed_mps * cfg.duration_s * 1.3 + 20.0
        path = [0.5 * (self.lanes[current].left + self.lanes[current].right)]
        length = float(np.sum(np.linalg.norm(np.diff(path[0][:, :2], axis=0), axis=1)))
        while length < needed:
            successors = self.lanes[current].successors
            if not successors:
                break
            current = int(self.rng.choice(successors))
            center = 0.5 * (self.lanes[current].left + self.lanes[current].right)
            path.append(center[1:])
            length += float(np.sum(np.linalg.norm(np.diff(center[:, :2], axis=0), axis=1)))
        line = np.concatenate(path)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line[:, :2], axis=0), axis=1))])
        n = round(cfg.duration_s * cfg.pose_rate_hz) + 1
        times = np.arange(n) / cfg.pose_rate_hz
        speed = cfg.speed_mps * (
            1.0 + 0.15 * np.sin(2 * np.pi * times / max(cfg.duration_s, 1e-6) + self.rng.uniform(0, 6))
        )
        dist = np.minimum(np.concatenate([[0.0], np.cumsum(speed[1:] / cfg.pose_rate_hz)]) + 5.0, s[-1] - 0.5)
        xy = np.stack([np.interp(dist, s, line[:, 0]), np.interp(dist, s, line[:, 1])], axis=1)
        ahead = np.stack([np.interp(dist + 1.0, s, line[:, 0]), np.interp(dist + 1.0, s, line[:, 1])], axis=1)
        yaw = np.arctan2(ahead[:, 1] - xy[:, 1], ahead[:, 0] - xy[:, 0])
        poses = np.tile(np.eye(4), (n, 1, 1))
        poses[:, 0, 0], poses[:, 0, 1] = np.cos(yaw), -np.sin(yaw)
        poses[:, 1, 0], poses[:, 1, 1] = np.sin(yaw), np.cos(yaw)
        poses[:, :2, 3] = xy
        poses[:, 2, 3] = self.ground(xy) + EGO_ABOVE_GROUND_M
        return times, poses


def rig_tables(rng: np.random.Generator) -> tuple[pa.Table, pa.Table]:
    """`(intrinsics, egovehicle_SE3_sensor)` feather tables of a 7-ring-camera rig like AV2's."""
    names, intr, extr = [], [], []
    for name in RING_CAMERAS:
        yaw_deg, (w, h) = _RIG[name]
        f = (1770.0 if name == "ring_front_center" else 1685.0) * float(rng.uniform(0.99, 1.01))
        names.append(name)
        intr.append((f, f, w / 2 + float(rng.normal(0, 2)), h / 2 + float(rng.normal(0, 2)), -0.25, 0.1, -0.02, h, w))
        yaw = np.deg2rad(yaw_deg + float(rng.normal(0, 0.3)))
        pitch = np.deg2rad(float(rng.normal(-1.0, 0.2)))  # slightly down
        rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        ry = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
        rotation = rz @ ry @ _EGO_R_CAM0
        position = np.array([1.3 * np.cos(yaw) + 0.3, 1.0 * np.sin(yaw), 1.9 - EGO_ABOVE_GROUND_M])
        extr.append((*mat_to_quat(rotation).tolist(), *position.tolist()))
    intr_cols = ("fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2", "k3", "height_px", "width_px")
    intrinsics = pa.table(
        {"sensor_name": names}
        | {
            c: pa.array([row[k] for row in intr], pa.uint16() if c.endswith("px") and c[0] in "hw" else pa.float64())
            for k, c in enumerate(intr_cols)
        }
    )
    extr_cols = ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
    extrinsics = pa.table({"sensor_name": names} | {c: [row[k] for row in extr] for k, c in enumerate(extr_cols)})
    return intrinsics, extrinsics


def generate_log(out: Path, seed: int, config: WorldConfig | None = None) -> Path:
    """Generate one town and drive and write it as an AV2 sensor log folder under `out`.

    Args:
        out: folder to write the log folder into.
        seed: everything (town, drive, rig, log id) is drawn from this seed.
        config: world settings.

    Returns:
        The log folder `out/<log_id>`.
    """
    config = config or WorldConfig()
    if config.grid < 2:
        raise ValueError(f"a town needs at least a 2 x 2 grid, got {config.grid}")
    if config.city not in CityName.__members__:
        raise ValueError(f"unknown AV2 city {config.city!r}")
    if config.twin and not config.real_changes:
        raise ValueError("an unchanged twin needs a log with real changes (real_changes > 0)")
    rng = np.random.default_rng(seed)
    log_id = str(uuid.UUID(int=int(rng.integers(0, 2**63)) << 64 | int(rng.integers(0, 2**63)), version=4))
    if config.twin:
        log_id = twin_log_id(log_id)
    town = _Town(config, rng)
    log_dir = Path(out) / log_id
    map_dir = log_dir / "map"
    map_dir.mkdir(parents=True, exist_ok=True)
    # Ground-height raster over the town (+ margin) and its Sim2: img = s * (city + t).
    margin = 30.0
    lo = np.asarray(config.origin_m) - margin
    size = (config.grid - 1) * config.block_m + 2 * margin
    cells = int(np.ceil(size / config.raster_resolution_m))
    v, u = np.mgrid[0:cells, 0:cells]
    centers = lo + (np.stack([u, v], axis=-1) + 0.5) * config.raster_resolution_m
    np.save(map_dir / f"{log_id}_ground_height_surface____{config.city}.npy", town.ground(centers).astype(np.float16))
    scale = 1.0 / config.raster_resolution_m
    (map_dir / f"{log_id}___img_Sim2_city.json").write_text(
        json.dumps({"R": [1.0, 0.0, 0.0, 1.0], "t": [float(-lo[0]), float(-lo[1])], "s": scale})
    )

    times, poses = town.trajectory()
    town.place_crossings(poses)
    painted_only, mapped_only = _real_changes(town, poses, config.real_changes, rng)
    (map_dir / f"log_map_archive_{log_id}____{config.city}_city_{seed % 100000:05d}.json").write_text(
        json.dumps(town.map_json(unmapped=painted_only))
    )
    t0 = 315_966_000_000_000_000 + int(rng.integers(0, 10**12))
    quats = mat_to_quat(poses[:, :3, :3])
    feather.write_feather(
        pa.table(
            {
                "timestamp_ns": (t0 + np.round(times * 1e9)).astype(np.int64),
                "qw": quats[:, 0],
                "qx": quats[:, 1],
                "qy": quats[:, 2],
                "qz": quats[:, 3],
                "tx_m": poses[:, 0, 3],
                "ty_m": poses[:, 1, 3],
                "tz_m": poses[:, 2, 3],
            }
        ),
        log_dir / "city_SE3_egovehicle.feather",
    )
    intrinsics, extrinsics = rig_tables(rng)
    (log_dir / "calibration").mkdir(exist_ok=True)
    feather.write_feather(intrinsics, log_dir / "calibration" / "intrinsics.feather")
    feather.write_feather(extrinsics, log_dir / "calibration" / "egovehicle_SE3_sensor.feather")
    if config.real_changes:
        events = [
            {"change_type": change, "polygon": _corners(town.crossings[cid]).tolist()}
            for change, ids in (("insert_crosswalk", painted_only), ("delete_crosswalk", mapped_only))
            for cid in sorted(ids)
            if not config.twin
        ]
        (log_dir / "map_changes.json").write_text(json.dumps({"log_id": log_id, "events": events}))
    if config.render:
        hi = lo + size
        write_camera_images(
            log_dir,
            town.paint(unpainted=painted_only if config.twin else mapped_only),
            (lo[0], lo[1], hi[0], hi[1]),
            config.image_rate_hz,
            config.image_scale,
            rng,
        )
    return log_dir


def _corners(edges: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """`(4, 2)` polygon of a crossing: edge1's two points, then edge2's in reverse."""
    e1, e2 = edges
    return np.array([e1[0, :2], e1[-1, :2], e2[-1, :2], e2[0, :2]]).round(3)


def _real_changes(town: _Town, poses: np.ndarray, k: int, rng: np.random.Generator) -> tuple[set[int], set[int]]:
    """`k` crossings painted but not mapped and `k` mapped but not painted, among those within 20 m of the drive."""
    if k == 0:
        return set(), set()
    near = sorted(
        cid
        for cid, (e1, e2) in town.crossings.items()
        if np.min(np.linalg.norm(poses[:, None, :2, 3] - np.concatenate([e1, e2])[None, :, :2], axis=-1)) < 20.0
    )
    chosen = rng.permutation(near)[: 2 * k].tolist()
    return set(chosen[:k]), set(chosen[k:])
