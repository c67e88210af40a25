"""Frames and normalisations of the network.

- Ego frame (x forward, y left, z up, metres) ↔ normalised geometry: x, y to `[0, 1]` over the field of view, z over
  `z_range`.
- BEV grid: `bev_h` rows along ego x, `bev_w` columns along ego y. A BEV sampling location is `(column, row)`
  normalised to `[0, 1]`, i.e. `((y + fov_y) / 2 fov_y, (x + fov_x) / 2 fov_x)`, as `grid_sample` expects.
- BEV cell targets: a cell belongs to an element when the element's outline (left boundary, right boundary
  reversed) meets the cell's square; an element's mask target is the share of each cell's square its outline covers.
- Cameras: `cam_SE3_ego = inverse(ego_SE3_cam)`; a point projects to `K @ p_cam / z_cam` (pixels of the resized
  image), in front of the camera and inside the image; normalised by the image size.
- Perspective targets: each current-map element's outline, with its points' own heights, clipped at 0.5 m in front
  of a camera and projected into it, filled on a grid of `perspective_stride` pixels (pixel centres); a pixel whose
  ray meets the frame's road plane (the elements' median height) outside the field of view less 1 m is ignored,
  since the map there is cropped away.
"""

from __future__ import annotations

import numpy as np
import shapely
import torch
from numpy.typing import NDArray
from torch import Tensor

from exelmap.data.predictions import outlines
from exelmap.model.config import ModelConfig


def normalize(points: Tensor, config: ModelConfig) -> Tensor:
    """Ego-frame metres `(..., 3)` → `[0, 1]` (x, y over the field of view, z over `z_range`)."""
    lo = points.new_tensor([-config.fov_x, -config.fov_y, config.z_range[0]])
    hi = points.new_tensor([config.fov_x, config.fov_y, config.z_range[1]])
    return (points - lo) / (hi - lo)


def denormalize(points: Tensor, config: ModelConfig) -> Tensor:
    """Inverse of `normalize`."""
    lo = points.new_tensor([-config.fov_x, -config.fov_y, config.z_range[0]])
    hi = points.new_tensor([config.fov_x, config.fov_y, config.z_range[1]])
    return points * (hi - lo) + lo


def bev_location(xy: Tensor, config: ModelConfig) -> Tensor:
    """Ego-frame `(..., 2)` x, y metres → BEV sampling locations `(..., 2)` = (column, row) in `[0, 1]`."""
    return torch.stack(
        [(xy[..., 1] + config.fov_y) / (2 * config.fov_y), (xy[..., 0] + config.fov_x) / (2 * config.fov_x)], -1
    )


def bev_cell_centers(config: ModelConfig, device: torch.device | None = None) -> Tensor:
    """`(bev_h · bev_w, 2)` ego-frame x, y of the BEV cell centres, row-major (row = x index)."""
    i = (torch.arange(config.bev_h, device=device) + 0.5) / config.bev_h
    j = (torch.arange(config.bev_w, device=device) + 0.5) / config.bev_w
    x = i * 2 * config.fov_x - config.fov_x
    y = j * 2 * config.fov_y - config.fov_y
    gx, gy = torch.meshgrid(x, y, indexing="ij")
    return torch.stack([gx, gy], -1).reshape(-1, 2)


def bev_cell_elements(
    points: NDArray[np.floating], kind: NDArray[np.integer], config: ModelConfig
) -> NDArray[np.int64]:
    """`(num_classes, bev_h · bev_w)`: per class and cell (row-major, as `bev_cell_centers`), the index of the
    element of `(T, 3, P, 3)` ego-frame elements (centerline, left, right) of `(T,)` classes that covers the cell,
    -1 where none does; of several, the one whose centerline's mean point is nearest the cell's centre."""
    out = np.full((config.num_classes, config.bev_h * config.bev_w), -1, np.int64)
    if len(points) == 0:
        return out
    points = np.asarray(points, np.float64)
    centers = bev_cell_centers(config).numpy().astype(np.float64)
    element, cell = shapely.STRtree(_cell_squares(config)).query(outlines(points), predicate="intersects")
    distance = np.linalg.norm(points[element, 0, :, :2].mean(1) - centers[cell], axis=1)
    order = np.argsort(-distance, kind="stable")  # the nearest written last
    out[np.asarray(kind)[element[order]], cell[order]] = element[order]
    return out


def bev_cell_coverage(points: NDArray[np.floating], config: ModelConfig) -> NDArray[np.float32]:
    """`(T, bev_h · bev_w)` in `[0, 1]`: the share of each BEV cell's square (row-major, as `bev_cell_centers`) that
    the outline of each of `(T, 3, P, 3)` ego-frame elements (centerline, left, right) covers (the instance-mask
    targets of `ModelConfig.w_mask`)."""
    out = np.zeros((len(points), config.bev_h * config.bev_w), np.float32)
    if len(points) == 0:
        return out
    squares = _cell_squares(config)
    shapes = outlines(np.asarray(points, np.float64))
    element, cell = shapely.STRtree(squares).query(shapes, predicate="intersects")
    shared = shapely.area(shapely.intersection(shapes[element], squares[cell])) / shapely.area(squares[cell])
    out[element, cell] = np.clip(shared, 0.0, 1.0)
    return out


def _cell_squares(config: ModelConfig) -> NDArray[np.object_]:
    """`(bev_h · bev_w,)` the BEV cells' squares, ego-frame metres, row-major."""
    centers = bev_cell_centers(config).numpy().astype(np.float64)
    hx, hy = config.fov_x / config.bev_h, config.fov_y / config.bev_w
    return shapely.box(centers[:, 0] - hx, centers[:, 1] - hy, centers[:, 0] + hx, centers[:, 1] + hy)


def bev_cell_targets(
    points: NDArray[np.floating], kind: NDArray[np.integer], config: ModelConfig
) -> NDArray[np.float32]:
    """`(num_classes, bev_h · bev_w)` 0/1: the cells each class's elements cover (`bev_cell_elements`)."""
    return (bev_cell_elements(points, kind, config) >= 0).astype(np.float32)


def cells_covered(points: Tensor, mask: Tensor, config: ModelConfig) -> Tensor:
    """`(B, bev_h · bev_w)` bool: cells whose centre lies inside one of the valid elements, or next to such a cell.

    Args:
        points: `(B, M, 3, P, 3)` elements (centerline, left, right), ego frame, metres.
        mask: `(B, M)` bool, valid elements.
    """
    b = points.shape[0]
    ring = torch.cat([points[:, :, 1, :, :2], points[:, :, 2].flip(2)[..., :2]], 2)  # (B, M, V, 2) outlines
    a, z = ring, ring.roll(-1, dims=2)  # edges a → z
    c = bev_cell_centers(config, points.device)
    cx, cy = c[:, 0, None], c[:, 1, None]  # (HW, 1) against (B, M, 1, V)
    ax, ay, zx, zy = (v[:, :, None] for v in (a[..., 0], a[..., 1], z[..., 0], z[..., 1]))
    spans = (ay > cy) != (zy > cy)
    x_cross = ax + (cy - ay) * (zx - ax) / torch.where(zy == ay, torch.ones_like(zy), zy - ay)
    inside = ((spans & (cx < x_cross)).sum(-1) % 2 == 1) & mask[..., None]  # crossing-number test, (B, M, HW)
    grid = inside.any(1).view(b, 1, config.bev_h, config.bev_w).float()
    return torch.nn.functional.max_pool2d(grid, 3, stride=1, padding=1).view(b, -1) > 0


def project_to_cameras(
    points: Tensor, K: Tensor, ego_SE3_cam: Tensor, image_size: tuple[int, int]
) -> tuple[Tensor, Tensor]:
    """Project ego-frame points into every camera.

    Args:
        points: `(Q, Z, 3)` ego-frame points shared by the batch (e.g. BEV pillars: Z heights per cell), or
            `(B, Q, Z, 3)` per frame (e.g. the decoder queries' reference points).
        K: `(B, N, 3, 3)` intrinsics in pixels of the `image_size` images.
        ego_SE3_cam: `(B, N, 4, 4)` camera poses.
        image_size: `(height, width)`.

    Returns:
        `(B, N, Q, Z, 2)` locations normalised to `[0, 1]` (u / width, v / height) and `(B, N, Q, Z)` validity
        (in front of the camera, inside the image).
    """
    cam_SE3_ego = torch.linalg.inv(ego_SE3_cam)
    if points.dim() == 3:
        p_cam = torch.einsum("bnij,qj->bnqi", cam_SE3_ego[..., :3, :3], points.reshape(-1, 3))
    else:
        p_cam = torch.einsum("bnij,bqj->bnqi", cam_SE3_ego[..., :3, :3], points.flatten(1, 2))
    p_cam = p_cam + cam_SE3_ego[..., None, :3, 3]
    depth = p_cam[..., 2]
    uvw = torch.einsum("bnij,bnqj->bnqi", K, p_cam)
    uv = uvw[..., :2] / depth.clamp(min=1e-5)[..., None]
    h, w = image_size
    norm = uv / uv.new_tensor([w, h])
    valid = (depth > 0.1) & (norm >= 0).all(-1) & (norm <= 1).all(-1)
    shape = (*K.shape[:2], *points.shape[-3:-1])
    return norm.reshape(*shape, 2), valid.reshape(shape)


NEAR_M = 0.5  # perspective targets: outlines are clipped this far in front of the camera


def perspective_stride(config: ModelConfig) -> int:
    """Pixels per cell of the perspective targets: half the finest FPN level's stride (C3: 8, C2: 4)."""
    return 2 ** (config.fpn_start_level - 1)


def perspective_targets(
    points: NDArray[np.floating],
    kind: NDArray[np.integer],
    K: NDArray[np.floating],
    ego_SE3_cam: NDArray[np.floating],
    config: ModelConfig,
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """What each camera sees of the current map's elements (see module doc; `ModelConfig.w_perspective`).

    Args:
        points: `(T, 3, P, 3)` ego-frame elements (centerline, left, right), metres, cropped to the field of view.
        kind: `(T,)` their classes.
        K: `(N, 3, 3)` intrinsics in pixels of the `image_size` images.
        ego_SE3_cam: `(N, 4, 4)` camera poses.

    Returns:
        `(N, num_classes, h, w)` 0/1 masks and `(N, h, w)` bool pixels to learn from, on the grid of
        `perspective_stride` pixels (`h = image height // stride`).
    """
    stride = perspective_stride(config)
    h, w = config.image_size[0] // stride, config.image_size[1] // stride
    n = len(K)
    masks = np.zeros((n, config.num_classes, h, w), np.float32)
    points = np.asarray(points, np.float64)
    rings = np.concatenate([points[:, 1], points[:, 2, ::-1]], axis=1)  # (T, 2P, 3) outlines with heights
    road_z = float(np.median(points[..., 2])) if len(points) else 0.0
    v, u = np.mgrid[0:h, 0:w]
    pixels = np.stack([(u + 0.5) * stride, (v + 0.5) * stride, np.ones_like(u, dtype=np.float64)], -1).reshape(-1, 3)
    valid = np.ones((n, h, w), bool)
    for c in range(n):
        ego_SE3 = np.asarray(ego_SE3_cam[c], np.float64)
        rays = pixels @ np.linalg.inv(np.asarray(K[c], np.float64)).T @ ego_SE3[:3, :3].T  # (h·w, 3) ego frame
        origin = ego_SE3[:3, 3]
        down = rays[:, 2] < -1e-9
        t = np.where(down, (road_z - origin[2]) / np.where(down, rays[:, 2], -1.0), 0.0)
        ground = origin[:2] + t[:, None] * rays[:, :2]
        outside = (np.abs(ground[:, 0]) > config.fov_x - 1) | (np.abs(ground[:, 1]) > config.fov_y - 1)
        valid[c] = ~(down & outside).reshape(h, w)
        cam_SE3_ego = np.linalg.inv(ego_SE3)
        in_cam = rings @ cam_SE3_ego[:3, :3].T + cam_SE3_ego[:3, 3]  # (T, 2P, 3)
        for k in np.nonzero((in_cam[..., 2] > NEAR_M).any(1))[0]:
            ring = _clip_near(in_cam[k]) @ np.asarray(K[c], np.float64).T
            _fill(masks[c, int(kind[k])], ring[:, :2] / ring[:, 2:] / stride - 0.5)  # cell centres at integers
    return masks, valid


def _clip_near(ring: NDArray[np.float64]) -> NDArray[np.float64]:
    """The closed polygon `(V, 3)` (camera frame) clipped to z ≥ `NEAR_M` (Sutherland–Hodgman on one plane)."""
    out = []
    for a, b in zip(ring, np.roll(ring, -1, axis=0), strict=True):
        if a[2] >= NEAR_M:
            out.append(a)
        if (a[2] >= NEAR_M) != (b[2] >= NEAR_M):
            out.append(a + (NEAR_M - a[2]) / (b[2] - a[2]) * (b - a))
    return np.asarray(out)


def _fill(mask: NDArray[np.float32], ring: NDArray[np.float64]) -> None:
    """Set to 1 the cells of `mask` `(h, w)` whose centre (integer column, row) lies inside the polygon `(V, 2)`
    (column, row): the crossing-number test over the polygon's bounding box."""
    h, w = mask.shape
    (c0, r0), (c1, r1) = np.ceil(ring.min(0)).astype(int), np.floor(ring.max(0)).astype(int)
    c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, w - 1), min(r1, h - 1)
    if c0 > c1 or r0 > r1:
        return
    rows, cols = np.mgrid[r0 : r1 + 1, c0 : c1 + 1]
    a, z = ring, np.roll(ring, -1, axis=0)  # edges a → z
    y = rows[..., None].astype(np.float64)
    spans = (a[:, 1] > y) != (z[:, 1] > y)
    dy = np.where(z[:, 1] == a[:, 1], 1.0, z[:, 1] - a[:, 1])
    x_cross = a[:, 0] + (y - a[:, 1]) * (z[:, 0] - a[:, 0]) / dy
    inside = (spans & (cols[..., None] < x_cross)).sum(-1) % 2 == 1
    mask[r0 : r1 + 1, c0 : c1 + 1][inside] = 1.0
