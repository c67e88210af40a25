"""Camera visibility of ground-truth elements: the frustum test TbV's own evaluation applies (`--visible-only`).

By default exelmap counts a frame as changed when a changed element lies in its ±25 m field of view, as the paper's
per-frame labels do. TbV instead asks whether the change can be seen: in range and inside a camera frustum. With
`EvalConfig.visible_only`, a ground-truth changed element counts for (a)–(f) only if one of its points projects
into one of the frame's camera images (in front of the camera, inside the image): a pinhole projection with the
frame's `K` and `ego_SE3_cam` (lens distortion ignored: AV2's ring cameras are rectified).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from exelmap.data.predictions import FrameElements

MIN_DEPTH_M = 0.5  # points closer to the camera plane than this do not count as seen


def visible_in_cameras(points_ego: NDArray[np.float64], cameras: list[dict[str, Any]]) -> NDArray[np.bool_]:
    """`(N,)` whether any of each element's points projects into any camera image.

    Args:
        points_ego: `(N, K, 3)` points per element, ego frame (x forward, y left, z up), metres.
        cameras: the frame's `cameras` records (`K` row-major 3×3, `ego_SE3_cam` row-major 4×4, `width`, `height`).
    """
    n = len(points_ego)
    seen = np.zeros(n, dtype=bool)
    if n == 0:
        return seen
    homogeneous = np.concatenate([points_ego, np.ones((*points_ego.shape[:2], 1))], axis=-1)  # (N, K, 4)
    for cam in cameras:
        K = np.asarray(cam["K"], dtype=np.float64).reshape(3, 3)
        cam_SE3_ego = np.linalg.inv(np.asarray(cam["ego_SE3_cam"], dtype=np.float64).reshape(4, 4))
        p_cam = homogeneous @ cam_SE3_ego.T  # (N, K, 4), camera frame: x right, y down, z forward
        z = p_cam[..., 2]
        uv = (p_cam[..., :3] @ K.T)[..., :2] / np.maximum(z, 1e-9)[..., None]
        inside = (z > MIN_DEPTH_M) & (uv[..., 0] >= 0) & (uv[..., 0] < cam["width"])
        inside &= (uv[..., 1] >= 0) & (uv[..., 1] < cam["height"])
        seen |= inside.any(axis=1)
    return seen


def visible_elements(elements: FrameElements, cameras: list[list[dict[str, Any]]]) -> NDArray[np.bool_]:
    """`(N,)` camera visibility of every element of every frame (`cameras[f]`: frame f's camera records)."""
    out = np.zeros(len(elements), dtype=bool)
    points = elements.points.reshape(len(elements), -1, 3)  # centerline, left and right points together
    for f, cams in enumerate(cameras):
        a, b = elements.frame_offsets[f], elements.frame_offsets[f + 1]
        if b > a and cams:
            out[a:b] = visible_in_cameras(points[a:b], cams)
    return out
