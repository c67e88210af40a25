"""Camera rig (calibration) and image index of a log.

Calibration is read with av2 (`calibration/intrinsics.feather`, `calibration/egovehicle_SE3_sensor.feather`);
images are `sensors/cameras/<camera>/<timestamp_ns>.jpg`. `ego_SE3_cam` maps camera-frame points into the ego frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from av2.datasets.sensor.constants import RingCameras
from av2.geometry.camera.pinhole_camera import Intrinsics
from av2.utils.io import read_ego_SE3_sensor
from numpy.typing import NDArray
from pyarrow import feather

from exelmap.errors import DataError

RING_CAMERAS: tuple[str, ...] = tuple(c.value for c in RingCameras)
REFERENCE_CAMERA = "ring_front_center"
_INTRINSIC_COLUMNS = ("sensor_name", "fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2", "k3", "height_px", "width_px")


@dataclass(frozen=True)
class CameraCalibration:
    """One camera of the rig.

    Args:
        name: camera name, e.g. "ring_front_center".
        width: image width, pixels.
        height: image height, pixels.
        K: `(3, 3)` intrinsic matrix.
        distortion: `(3,)` radial distortion k1, k2, k3 (AV2 images are not undistorted).
        ego_SE3_cam: `(4, 4)` camera pose in the ego frame.
    """

    name: str
    width: int
    height: int
    K: NDArray[np.float64]
    distortion: NDArray[np.float64]
    ego_SE3_cam: NDArray[np.float64]


def read_rig(log_dir: Path, cameras: tuple[str, ...] = RING_CAMERAS) -> list[CameraCalibration]:
    """Read the calibration of `cameras`; an empty list when the log has no `calibration/` folder.

    Raises:
        DataError: a calibration file is unreadable, lacks a column or a camera, or holds non-finite values.
    """
    folder = Path(log_dir) / "calibration"
    if not folder.is_dir():
        return []
    intrinsics_path = folder / "intrinsics.feather"
    extrinsics_path = folder / "egovehicle_SE3_sensor.feather"
    for path in (intrinsics_path, extrinsics_path):
        if not path.is_file():
            raise DataError("missing calibration file", path=path)
    try:
        intrinsics = feather.read_table(intrinsics_path).to_pylist()
        extrinsics = read_ego_SE3_sensor(Path(log_dir))
    except KeyError as e:
        raise DataError("missing column", path=extrinsics_path, field=str(e)) from None
    except Exception as e:
        raise DataError(f"cannot read calibration: {e}", path=folder) from None
    rows = {row.get("sensor_name"): row for row in intrinsics}
    rig = []
    for name in cameras:
        if name not in rows:
            raise DataError(f"no row for camera {name}", path=intrinsics_path, field="sensor_name")
        if name not in extrinsics:
            raise DataError(f"no row for camera {name}", path=extrinsics_path, field="sensor_name")
        row = rows[name]
        for column in _INTRINSIC_COLUMNS[1:]:
            value = row.get(column)
            if not isinstance(value, int | float) or not np.isfinite(value):
                raise DataError(f"{value!r} for camera {name}", path=intrinsics_path, field=column)
        ego_SE3_cam = extrinsics[name].transform_matrix
        if not np.all(np.isfinite(ego_SE3_cam)):
            raise DataError(f"non-finite pose for {name}", path=extrinsics_path)
        intr = Intrinsics(
            fx_px=float(row["fx_px"]),
            fy_px=float(row["fy_px"]),
            cx_px=float(row["cx_px"]),
            cy_px=float(row["cy_px"]),
            width_px=int(row["width_px"]),
            height_px=int(row["height_px"]),
        )
        rig.append(
            CameraCalibration(
                name=name,
                width=intr.width_px,
                height=intr.height_px,
                K=intr.K,
                distortion=np.asarray([row["k1"], row["k2"], row["k3"]], dtype=np.float64),
                ego_SE3_cam=ego_SE3_cam,
            )
        )
    return rig


def image_timestamps(log_dir: Path, camera: str) -> NDArray[np.int64]:
    """Sorted timestamps (ns) of the camera's images `sensors/cameras/<camera>/<timestamp_ns>.jpg` (empty if none)."""
    folder = Path(log_dir) / "sensors" / "cameras" / camera
    if not folder.is_dir():
        return np.zeros(0, dtype=np.int64)
    stamps = [int(p.stem) for p in folder.glob("*.jpg") if p.stem.isdigit()]
    return np.sort(np.asarray(stamps, dtype=np.int64))


def image_path(log_dir: Path, camera: str, timestamp_ns: int) -> Path:
    """Path of one camera image."""
    return Path(log_dir) / "sensors" / "cameras" / camera / f"{timestamp_ns}.jpg"
