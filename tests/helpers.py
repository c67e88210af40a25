"""Helpers to build small AV2-layout logs by hand for unit tests."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from pyarrow import feather

REPO = Path(__file__).resolve().parents[1]
FIXTURE_ROOT = Path(os.environ.get("EXELMAP_FIXTURES", REPO.parent / "shared" / "fixtures")).resolve()
AV2_LOG_IDS = (
    "3b3570b4-7b0b-3268-a571-b0889dbf40b6",
    "7fab2350-7eaf-3b7e-a39d-6937a4c1bede",
    "adcf7d18-0510-35b0-a2fa-b4cea13a6d76",
)
CALIBRATED_LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def pts(*xy: tuple[float, float], z: float = 0.0) -> list[dict[str, float]]:
    return [{"x": float(x), "y": float(y), "z": z} for x, y in xy]


def straight_lane(
    lane_id: int,
    x0: float,
    x1: float,
    y: float = 0.0,
    width: float = 3.5,
    successors: list[int] | None = None,
    left_mark: str = "DASHED_WHITE",
    right_mark: str = "SOLID_WHITE",
    is_intersection: bool = False,
    lane_type: str = "VEHICLE",
    **extra: Any,
) -> dict[str, Any]:
    """A lane along +x (or -x if x1 < x0) from x0 to x1 at lateral position y, boundaries ±width/2."""
    sign = 1.0 if x1 >= x0 else -1.0
    half = width / 2
    return {
        "id": lane_id,
        "is_intersection": is_intersection,
        "lane_type": lane_type,
        "left_lane_boundary": pts((x0, y + sign * half), (x1, y + sign * half)),
        "right_lane_boundary": pts((x0, y - sign * half), (x1, y - sign * half)),
        "left_lane_mark_type": left_mark,
        "right_lane_mark_type": right_mark,
        "successors": successors or [],
        "predecessors": [],
        "right_neighbor_id": None,
        "left_neighbor_id": None,
        **extra,
    }


def crossing(crossing_id: int, x: float, y0: float, y1: float, width: float = 3.0) -> dict[str, Any]:
    """A crossing across a road along x: edges parallel to y at x ± width/2."""
    return {
        "id": crossing_id,
        "edge1": pts((x - width / 2, y0), (x - width / 2, y1)),
        "edge2": pts((x + width / 2, y0), (x + width / 2, y1)),
    }


def map_dict(lanes: list[dict[str, Any]], crossings: list[dict[str, Any]] = ()) -> dict[str, Any]:
    return {
        "pedestrian_crossings": {str(c["id"]): c for c in crossings},
        "lane_segments": {str(lane["id"]): lane for lane in lanes},
        "drivable_areas": {},
    }


def write_log(
    root: Path,
    log_id: str,
    the_map: dict[str, Any] | str | None,
    poses_xy_yaw: np.ndarray | None = None,
    duration_s: float = 5.0,
    rate_hz: float = 20.0,
    city: str = "PIT",
) -> Path:
    """Write a log folder: map JSON (a dict, raw text, or None for no map) and poses (x, y, yaw per row)."""
    log_dir = root / log_id
    (log_dir / "map").mkdir(parents=True, exist_ok=True)
    if the_map is not None:
        text = the_map if isinstance(the_map, str) else json.dumps(the_map)
        (log_dir / "map" / f"log_map_archive_{log_id}____{city}_city_00000.json").write_text(text)
    if poses_xy_yaw is None:
        n = int(duration_s * rate_hz) + 1
        poses_xy_yaw = np.stack([np.linspace(0.0, 10.0, n), np.zeros(n), np.zeros(n)], axis=1)
    write_poses(log_dir, poses_xy_yaw, rate_hz)
    return log_dir


def write_poses(log_dir: Path, xy_yaw: np.ndarray, rate_hz: float = 20.0, t0_ns: int = 315_966_000_000_000_000) -> None:
    n = len(xy_yaw)
    yaw = xy_yaw[:, 2]
    table = pa.table(
        {
            "timestamp_ns": (t0_ns + np.round(np.arange(n) * 1e9 / rate_hz)).astype(np.int64),
            "qw": np.cos(yaw / 2),
            "qx": np.zeros(n),
            "qy": np.zeros(n),
            "qz": np.sin(yaw / 2),
            "tx_m": xy_yaw[:, 0].astype(float),
            "ty_m": xy_yaw[:, 1].astype(float),
            "tz_m": np.zeros(n),
        }
    )
    feather.write_feather(table, log_dir / "city_SE3_egovehicle.feather")


def add_camera_images(log_dir: Path, rate_hz: float = 10.0, size: tuple[int, int] = (48, 64), seed: int = 0) -> None:
    """Write noise JPEGs `sensors/cameras/<camera>/<ts>.jpg` for the ring cameras of a log, within its poses."""
    import torch
    from torchvision.io import encode_jpeg

    from exelmap.data.cameras import RING_CAMERAS

    stamps = feather.read_table(log_dir / "city_SE3_egovehicle.feather")["timestamp_ns"].to_numpy()
    g = torch.Generator().manual_seed(seed)
    for k, cam in enumerate(RING_CAMERAS):
        folder = log_dir / "sensors" / "cameras" / cam
        folder.mkdir(parents=True, exist_ok=True)
        h, w = (size[1], size[0]) if cam == "ring_front_center" else size
        for t in np.arange(stamps[0] + 20_000_000 + k * 1_000_000, stamps[-1], int(1e9 / rate_hz)):
            img = torch.randint(0, 255, (3, h, w), dtype=torch.uint8, generator=g)
            (folder / f"{int(t)}.jpg").write_bytes(encode_jpeg(img).numpy().tobytes())
