"""Camera images of a generated world: the ground-plane paint of the *current* world seen through each camera.

Per log, the paint is drawn once as a top-down texture in the city frame (`TEXTURE_M_PER_PX`): road surface
(drivable areas), lane markings from the mark types (solid, dashed, double; white or yellow) and zebra crossings.
Per camera image, every pixel's ray (from K and `ego_SE3_cam`, at the frame's `city_SE3_ego`) is intersected with
the ground-height raster (two fixed-point steps on the surface) and the texture is sampled there; rays that miss
the ground within `MAX_RANGE_M` see the sky. Each log gets its own lighting (brightness, contrast, tint), each image
some blur and sensor noise, so the task is not trivial. Works with any rig, the real AV2 calibration included.

The world rendered can differ from the map written (`WorldConfig.real_changes`): those crossings are real changes.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw, ImageFilter

TEXTURE_M_PER_PX = 0.1
MAX_RANGE_M = 80.0
ASPHALT = (72, 72, 76)
GROUND = (96, 108, 84)
WHITE = (228, 228, 222)
YELLOW = (222, 178, 48)
SKY_TOP, SKY_HORIZON = (110, 150, 205), (200, 210, 222)
DASH_M, GAP_M, LINE_M = 3.0, 6.0, 0.15
ZEBRA_BAR_M, ZEBRA_GAP_M, ZEBRA_START_M = 0.6, 0.6, 0.3  # a crossing's bars, along its edges


@dataclass
class Paint:
    """What is painted on the ground of a world (city frame).

    Args:
        road: drivable-area polygons, each `(N, 2)`.
        lines: marking polylines `(N, 2)` with their av2 mark type.
        crossings: painted crossings as `(edge1 (2, 2), edge2 (2, 2))`.
    """

    road: list[NDArray[np.float64]]
    lines: list[tuple[NDArray[np.float64], str]]
    crossings: list[tuple[NDArray[np.float64], NDArray[np.float64]]]


class Texture:
    """The paint rasterised top-down: `image[row, col]` covers city `(x0 + col·res, y0 + row·res)`."""

    def __init__(self, paint: Paint, bounds: tuple[float, float, float, float], res: float = TEXTURE_M_PER_PX) -> None:
        x0, y0, x1, y1 = bounds
        self.origin, self.res = np.array([x0, y0]), res
        w, h = int(np.ceil((x1 - x0) / res)), int(np.ceil((y1 - y0) / res))
        img = Image.new("RGB", (w, h), GROUND)
        draw = ImageDraw.Draw(img)

        def px(xy: NDArray[np.float64]) -> list[tuple[float, float]]:
            p = (np.asarray(xy)[:, :2] - self.origin) / res
            return [tuple(v) for v in p.tolist()]

        for polygon in paint.road:
            draw.polygon(px(polygon), fill=ASPHALT)
        width = max(1, round(LINE_M / res))
        for line, mark in paint.lines:
            colour = YELLOW if "YELLOW" in mark else WHITE
            offsets = (-0.12, 0.12) if mark.startswith("DOUBLE") else (0.0,)
            for off in offsets:
                shifted = _offset(line, off)
                for piece in _dashes(shifted) if "DASH" in mark else [shifted]:
                    draw.line(px(piece), fill=colour, width=width)
        for e1, e2 in paint.crossings:
            for bar in _zebra_bars(e1, e2):
                draw.polygon(px(bar), fill=WHITE)
        self.image = np.asarray(img)

    def sample(self, xy: NDArray[np.float64]) -> NDArray[np.uint8]:
        """Colours `(N, 3)` at city points `(N, 2)` (nearest texel; outside the texture: the ground colour)."""
        col = np.floor((xy[:, 0] - self.origin[0]) / self.res).astype(np.int64)
        row = np.floor((xy[:, 1] - self.origin[1]) / self.res).astype(np.int64)
        h, w = self.image.shape[:2]
        inside = (col >= 0) & (row >= 0) & (col < w) & (row < h)
        out = np.empty((len(xy), 3), np.uint8)
        out[:] = GROUND
        out[inside] = self.image[row[inside], col[inside]]
        return out


def _offset(line: NDArray[np.float64], d: float) -> NDArray[np.float64]:
    if d == 0:
        return line[:, :2]
    t = np.gradient(line[:, :2], axis=0)
    n = np.stack([-t[:, 1], t[:, 0]], 1) / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    return line[:, :2] + d * n


def _dashes(line: NDArray[np.float64]) -> list[NDArray[np.float64]]:
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    pieces = []
    for start in np.arange(0.0, s[-1], DASH_M + GAP_M):
        t = np.linspace(start, min(start + DASH_M, s[-1]), 4)
        pieces.append(np.stack([np.interp(t, s, line[:, 0]), np.interp(t, s, line[:, 1])], 1))
    return pieces


def _zebra_bars(e1: NDArray[np.float64], e2: NDArray[np.float64]) -> list:
    """Bars between the two edges, `ZEBRA_BAR_M` wide, `ZEBRA_GAP_M` apart, the first `ZEBRA_START_M` from edge1's
    first point, repeating along the walking direction (the edges' direction)."""
    a0, a1 = e1[0, :2], e1[-1, :2]
    b0, b1 = e2[0, :2], e2[-1, :2]
    if np.dot(a1 - a0, b1 - b0) < 0:
        b0, b1 = b1, b0
    length = np.linalg.norm(a1 - a0)
    bars = []
    for s in np.arange(ZEBRA_START_M, length - ZEBRA_BAR_M, ZEBRA_BAR_M + ZEBRA_GAP_M):
        u0, u1 = s / length, (s + ZEBRA_BAR_M) / length
        bars.append(np.array([a0 + u0 * (a1 - a0), a0 + u1 * (a1 - a0), b0 + u1 * (b1 - b0), b0 + u0 * (b1 - b0)]))
    return bars


@dataclass(frozen=True)
class Look:
    """Per-log appearance: brightness, contrast, RGB tint; per-image blur and noise ranges."""

    brightness: float
    contrast: float
    tint: tuple[float, float, float]
    blur: tuple[float, float]
    noise: tuple[float, float]

    @staticmethod
    def draw(rng: np.random.Generator) -> Look:
        return Look(
            brightness=float(rng.uniform(0.65, 1.25)),
            contrast=float(rng.uniform(0.75, 1.15)),
            tint=tuple(float(v) for v in rng.uniform(0.9, 1.1, 3)),
            blur=(0.0, float(rng.uniform(0.4, 1.4))),
            noise=(2.0, float(rng.uniform(4.0, 10.0))),
        )


def camera_rays(K: NDArray[np.float64], size: tuple[int, int]) -> NDArray[np.float32]:
    """`(H, W, 3)` camera-frame ray directions through the pixel centres of a `size = (width, height)` image."""
    w, h = size
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    return (np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T).astype(np.float32)


def ground_hits(
    ground: object, city_SE3_cam: NDArray[np.float64], rays: NDArray[np.float32]
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """Where the pixels' rays meet the ground within `MAX_RANGE_M`: the flat indices `(M,)` of the pixels that see
    it, their ray lengths `(M,)` and their ground points `(M, 2)` (city frame). The ray is intersected with the
    plane at the ground height below the camera, then with the plane at the height found there.

    Args:
        ground: av2 `GroundHeightLayer` of the log (`get_ground_height_at_xy`).
        city_SE3_cam: `(4, 4)` camera pose in the city frame.
        rays: `camera_rays` of the image.
    """
    dirs = (rays.reshape(-1, 3) @ city_SE3_cam[:3, :3].T.astype(np.float32)).astype(np.float64)
    origin = city_SE3_cam[:3, 3]
    down = np.nonzero(dirs[:, 2] < -1e-4)[0]
    d = dirs[down]
    z = np.full(len(d), float(ground.get_ground_height_at_xy(origin[None, :2])[0]))
    t = (z - origin[2]) / d[:, 2]
    zz = ground.get_ground_height_at_xy(origin[:2] + t[:, None] * d[:, :2])
    t = (np.where(np.isfinite(zz), zz, z) - origin[2]) / d[:, 2]
    near = (t > 0) & (t < MAX_RANGE_M)
    idx, t = down[near], t[near]
    return idx, t, origin[:2] + t[:, None] * dirs[idx, :2]


def render_image(
    texture: Texture,
    ground: object,
    city_SE3_cam: NDArray[np.float64],
    rays: NDArray[np.float32],
    look: Look,
    rng: np.random.Generator,
) -> bytes:
    """One JPEG: the camera's view of the painted ground.

    Args:
        texture: the world's paint.
        ground: av2 `GroundHeightLayer` of the log (`get_ground_height_at_xy`).
        city_SE3_cam: `(4, 4)` camera pose in the city frame at the image's time.
        rays: `camera_rays` of the image.
        look: the log's appearance.
        rng: per-image randomness (blur, noise).
    """
    h, w = rays.shape[:2]
    v = np.repeat(np.arange(h) + 0.5, w)
    sky_mix = np.clip(v / h * 1.6, 0, 1)[:, None]
    colour = (1 - sky_mix) * np.array(SKY_TOP) + sky_mix * np.array(SKY_HORIZON)
    idx, t, xy = ground_hits(ground, city_SE3_cam, rays)
    fog = (t / MAX_RANGE_M)[:, None]
    paint = texture.sample(xy).astype(np.float64)
    colour[idx] = (1 - 0.5 * fog) * paint + 0.5 * fog * np.array(SKY_HORIZON)
    colour = ((colour - 128) * look.contrast + 128) * look.brightness * np.array(look.tint)
    img = Image.fromarray(np.clip(colour, 0, 255).astype(np.uint8).reshape(h, w, 3))
    radius = float(rng.uniform(*look.blur))
    if radius > 0.05:
        img = img.filter(ImageFilter.GaussianBlur(radius))
    arr = np.asarray(img).astype(np.float32) + rng.normal(0, rng.uniform(*look.noise), (h, w, 3)).astype(np.float32)
    buf = io.BytesIO()
    Image.fromarray(np.clip(arr, 0, 255).astype(np.uint8)).save(buf, format="JPEG", quality=88)
    return buf.getvalue()


def write_camera_images(
    log_dir: Path,
    paint: Paint,
    bounds: tuple[float, float, float, float],
    rate_hz: float,
    scale: float,
    rng: np.random.Generator,
) -> int:
    """Render `sensors/cameras/<camera>/<timestamp_ns>.jpg` for the log's rig at `rate_hz`; returns images written.

    Images are `scale` times the calibrated size (K is scaled to match for rendering; the calibration files keep
    the full size, so loaders scale K from the calibrated size).
    """
    from av2.map.map_api import GroundHeightLayer

    from exelmap.data.cameras import read_rig
    from exelmap.data.poses import interpolate_poses, read_poses

    texture = Texture(paint, bounds)
    ground = GroundHeightLayer.from_file(log_dir / "map")
    pose_ns, poses = read_poses(log_dir)
    rig = read_rig(log_dir)
    look = Look.draw(rng)
    count = 0
    for k, cam in enumerate(rig):
        # Cameras fire at the same rate, slightly out of phase, as in AV2.
        stamps = np.arange(pose_ns[0] + 10_000_000 + k * 3_000_000, pose_ns[-1], int(1e9 / rate_hz), dtype=np.int64)
        frame_poses = interpolate_poses(pose_ns, poses, stamps)
        w, h = max(16, round(cam.width * scale)), max(16, round(cam.height * scale))
        rays = camera_rays(np.diag([w / cam.width, h / cam.height, 1.0]) @ cam.K, (w, h))
        folder = log_dir / "sensors" / "cameras" / cam.name
        folder.mkdir(parents=True, exist_ok=True)
        for t, pose in zip(stamps.tolist(), frame_poses, strict=True):
            (folder / f"{t}.jpg").write_bytes(render_image(texture, ground, pose @ cam.ego_SE3_cam, rays, look, rng))
            count += 1
    return count
