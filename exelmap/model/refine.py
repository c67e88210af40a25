"""Edge refinement from the camera pixels (`ModelConfig.edge_refine_points`).

The decoder places an element from the BEV, whose `tiny` cells are 2 m: a crossing's painted edges (its left and
right boundaries, which run across the road) come out half a metre to a metre off along the road, although the
pixels show them (docs/benchmarks.md, "Where the width is lost, probed"). This module reads the pixels themselves:

- at `edge_refine_points` points evenly along each of a query's two boundaries (the last decoder layer's, ego
  frame, metres), a profile of `EDGE_SAMPLES` road points from `-EDGE_RANGE_M` to `+EDGE_RANGE_M` along the
  boundary's outward normal in the ground plane (the centerline's left-hand normal for the left boundary, its
  negative for the right), at the boundary point's height;
- each profile point is projected into every present camera (`project_to_cameras`) and the normalised image is
  sampled there (bilinear); the cameras that see it are averaged, and a fourth channel holds the share that do;
- a small 1-D convolution over each profile (`evidence`), shared by both sides and every point, reads the samples'
  four channels and the query's class probabilities and scores each sample as the place of the boundary; a side's
  scores are summed over its points (those on the gaps between a crossing's bars add about the same to every
  sample), and its outward shift is their soft-argmax over the samples' offsets, within ±`EDGE_RANGE_M` by
  construction and zero at initialisation (equal scores). So the head finds a step in the profile wherever it
  lies, as a keypoint head does, where the multilayer perceptron it replaced had to learn every offset apart
  (docs/benchmarks.md, "The edge refiner's head");
- the boundary moves by its shift along its normal, the centerline by the mean of both: the element keeps its shape
  and its length across the road, and its width and position along the road follow the paint.

Only queries that detect (with `prior_mode = "queries"`, not the prior elements' slots, whose geometry is the
stale map's) are moved. The sampling positions are detached: the shift learns from the pixels, the decoder from its
own loss on the unrefined geometry (`coarse_points`, `exelmap.model.losses`). With `edge_refine_noise_m`, training
also refines every query from its unrefined geometry with its boundaries moved by noise (`denoised_points`), so
that every matched element teaches the shift.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from exelmap.model.config import ModelConfig
from exelmap.model.decoder import resample_polyline
from exelmap.model.geometry import project_to_cameras

EDGE_RANGE_M = 2.0  # a profile reaches this far either side of the boundary, and so does a shift
EDGE_SAMPLES = 17  # road points per profile (0.25 m apart)
HIDDEN = 32


def left_normal(points: Tensor) -> Tensor:
    """`(B, Q, P, 3)` unit normals in the ground plane of elements `(B, Q, 3, P, 3)`: the left-hand normal of the
    centerline's tangent. The left boundary lies on that side (AV2's left, and the crossings' canonical
    orientation), and a zero width has a normal too."""
    c = points[:, :, 0, :, :2]
    tangent = torch.cat([c[:, :, 1:2] - c[:, :, :1], c[:, :, 2:] - c[:, :, :-2], c[:, :, -1:] - c[:, :, -2:-1]], 2)
    normal = torch.stack([-tangent[..., 1], tangent[..., 0], torch.zeros_like(tangent[..., 0])], -1)
    return normal / normal.norm(dim=-1, keepdim=True).clamp(min=1e-6)


def moved_apart(points: Tensor, normal: Tensor, shift: Tensor) -> Tensor:
    """Elements `(B, Q, 3, P, 3)` with the left boundary moved `shift[..., 0]` metres along `normal` `(B, Q, P, 3)`
    and the right `shift[..., 1]` against it (`shift` `(B, Q, 2)`: outward), the centerline between them."""
    left = points[:, :, 1] + shift[:, :, 0, None, None] * normal
    right = points[:, :, 2] - shift[:, :, 1, None, None] * normal
    return torch.stack([(left + right) / 2, left, right], 2)


class EdgeRefiner(nn.Module):
    """See module docstring."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.register_buffer("steps", torch.linspace(-EDGE_RANGE_M, EDGE_RANGE_M, EDGE_SAMPLES), persistent=False)
        self.evidence = nn.Sequential(  # (N, 4 + C, S) -> (N, 1, S): a score per sample, from 11 samples around it
            nn.Conv1d(4 + config.num_classes, HIDDEN, 5, padding=2),
            nn.ReLU(inplace=True),
            nn.Conv1d(HIDDEN, HIDDEN, 5, padding=2),
            nn.ReLU(inplace=True),
            nn.Conv1d(HIDDEN, 1, 3, padding=1),
        )
        nn.init.zeros_(self.evidence[-1].weight)
        nn.init.zeros_(self.evidence[-1].bias)

    def first_query(self) -> int:
        """The first query that is refined: after the prior elements' slots with `prior_mode = "queries"`."""
        return self.config.max_prior_elements if self.config.prior_mode == "queries" else 0

    def profiles(
        self, points: Tensor, images: Tensor, K: Tensor, ego_SE3_cam: Tensor, cam_mask: Tensor
    ) -> tuple[Tensor, Tensor]:
        """The pixel profiles across both boundaries of elements `points` `(B, Q, 3, P, 3)` (ego frame, metres).

        Returns:
            `(B, Q, 2, R, S, 4)` per side (left, right), point along the boundary and sample (from inside to
            outside): the mean normalised RGB of the cameras that see the profile point and the share of the
            present cameras that do (0 and 0 where none does); and `(B, Q, P, 3)` the left boundary's outward
            normal (unit, in the ground plane, the centerline's left-hand normal; the right's is its negative).
        """
        cfg = self.config
        b, q = points.shape[:2]
        _, left, right = points.unbind(2)
        normal = left_normal(points)
        r = cfg.edge_refine_points
        base = torch.stack([resample_polyline(left, r), resample_polyline(right, r)], 2)  # (B, Q, 2, R, 3)
        outward = resample_polyline(normal, r)
        outward = torch.stack([outward, -outward], 2)
        profile = base[..., None, :] + self.steps[:, None] * outward[..., None, :]  # (B, Q, 2, R, S, 3)
        uv, valid = project_to_cameras(profile.reshape(b, q * 2 * r, EDGE_SAMPLES, 3), K, ego_SE3_cam, cfg.image_size)
        n = images.shape[1]
        pixels = F.grid_sample(images.flatten(0, 1), (2 * uv - 1).flatten(0, 1), align_corners=False)
        pixels = pixels.view(b, n, 3, q * 2 * r, EDGE_SAMPLES)  # (B, N, 3, Q·2R, S)
        seen = (valid & cam_mask[:, :, None, None]).to(pixels.dtype)[:, :, None]
        count = seen.sum(1)
        mean = (pixels * seen).sum(1) / count.clamp(min=1)
        features = torch.cat([mean, count / max(n, 1)], 1).view(b, 4, q, 2, r, EDGE_SAMPLES)
        return features.permute(0, 2, 3, 4, 5, 1), normal

    def refine(self, points: Tensor, logits: Tensor, cameras: tuple[Tensor, Tensor, Tensor, Tensor]) -> Tensor:
        """`(B, Q, 3, P, 3)` elements `points` with both boundaries shifted along their normals (see module doc);
        `logits` `(B, Q, C)` their class logits; `cameras` `(images, K, ego_SE3_cam, cam_mask)`."""
        features, normal = self.profiles(points, *cameras)  # (B, Q, 2, R, S, 4)
        b, q, _, r, s, _ = features.shape
        probs = logits.detach().sigmoid()[:, :, None, None, None].expand(-1, -1, 2, r, s, -1)  # (B, Q, 2, R, S, C)
        x = torch.cat([features, probs], -1).reshape(b * q * 2 * r, s, -1).transpose(1, 2)
        score = self.evidence(x).view(b, q, 2, r, s).sum(3)  # (B, Q, 2, S)
        return moved_apart(points, normal, (score.softmax(-1) * self.steps).sum(-1))

    def forward(
        self, output: dict[str, Tensor], images: Tensor, K: Tensor, ego_SE3_cam: Tensor, cam_mask: Tensor
    ) -> dict[str, Tensor]:
        """The last decoder layer's `output` with `points` refined and the unrefined ones as `coarse_points`; in
        training with `edge_refine_noise_m`, also `denoised_points`: every query refined from its unrefined
        geometry with each boundary moved along its normal by a uniform draw within ±`edge_refine_noise_m`.

        Args:
            output: one layer's outputs (`MapDecoder.forward`): `points (B, Q, 3, P, 3)`, `logits (B, Q, C)`.
            images: `(B, N, 3, H, W)` normalised images at `image_size`; K, ego_SE3_cam, cam_mask as
                `ModelInputs`.
        """
        points, logits = output["points"], output["logits"]
        cameras = (images, K, ego_SE3_cam, cam_mask)
        q0 = self.first_query()
        refined = self.refine(points[:, q0:].detach(), logits[:, q0:], cameras)
        # The refined output trains only the shift; `coarse_points` trains the decoder, as without refinement.
        out = output | {"points": torch.cat([points[:, :q0].detach(), refined], 1), "coarse_points": points}
        noise = self.config.edge_refine_noise_m
        if self.training and noise:
            coarse = points.detach()
            draw = noise * (2 * torch.rand(*coarse.shape[:2], 2, device=coarse.device) - 1)
            out["denoised_points"] = self.refine(moved_apart(coarse, left_normal(coarse), draw), logits, cameras)
        return out
