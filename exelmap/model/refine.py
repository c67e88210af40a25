"""Edge refinement from the camera pixels (`ModelConfig.edge_refine_points`).

The decoder places an element from the BEV, whose `tiny` cells are 2 m: a crossing's painted edges (its left and
right boundaries, which run across the road) come out half a metre to a metre off along the road, although the
pixels show them (docs/benchmarks.md, "Where the width is lost, probed"). This module reads the pixels themselves:

- the geometry is first set on the road (`on_ground`): each point's height becomes the stale map's ground there,
  interpolated from the prior elements' boundaries. On the demo world's val, the decoder's heights of the inserted
  crossings it detects are 0.10–0.35 m off (median of each element's mean), and a camera 1.6 m over the road sees
  a point 0.2 m above it at 15 m ahead where the road lies 2 m farther; the prior's ground under them is 0.01–0.02 m
  off (docs/benchmarks.md, "The profiles read on the road");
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
  and its length across the road, and its width and position along the road follow the paint; with
  `edge_refine_turn` the shift varies linearly along each boundary, its slope from the soft-argmaxes of the two
  halves' summed scores, so that a boundary can also turn onto the paint's direction;
- with `edge_refine_ends`, then the ends: at `edge_refine_points` points across each end (from the left boundary's
  end to the right's), profiles of `END_SAMPLES` points within ±`END_RANGE_M` along the element's direction
  (`direction`, outward at either end) are read the same way and scored by a head of their own
  (`end_evidence`); each end moves along the direction by its soft-argmax, weighed by the query's crossing
  probability (a lane's ends are connectivity breakpoints, not paint), the points between in proportion
  (`stretched`): the crossing's length across the road follows where its bars end. On the demo world's val,
  setting the found inserted crossings' ends to the truth puts as many under 0.5 m as setting their edges does
  (docs/benchmarks.md, "The crossings' ends").

Only queries that detect (after `ModelConfig.prior_slots`, the prior elements' slots, whose geometry is the stale
map's) are moved. The sampling positions are detached: the shift learns from the pixels, the decoder from its
own loss on the unrefined geometry (`coarse_points`, `exelmap.model.losses`). With `edge_refine_noise_m`, training
also refines every query from its unrefined geometry with its boundaries (and, with `edge_refine_ends`, the ends of
the queries scored as crossings) moved by noise (`denoised_points`), so that every matched element teaches the
shift.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from exelmap.data.elements import PED_CROSSING
from exelmap.model.config import ModelConfig
from exelmap.model.decoder import resample_polyline
from exelmap.model.geometry import project_to_cameras

EDGE_RANGE_M = 2.0  # a profile reaches this far either side of the boundary, and so does a shift
EDGE_SAMPLES = 17  # road points per profile (0.25 m apart)
END_RANGE_M = 4.0  # the same through a crossing's ends, whose detections lie farther off than their edges
END_SAMPLES = 33
HIDDEN = 32
GROUND_NEIGHBOURS = 4  # prior boundary points whose heights give the ground under a point
GROUND_RADIUS_M = 10.0  # a point with no prior boundary point this near keeps its own height


def left_normal(points: Tensor) -> Tensor:
    """`(B, Q, P, 3)` unit normals in the ground plane of elements `(B, Q, 3, P, 3)`: the left-hand normal of the
    centerline's tangent. The left boundary lies on that side (AV2's left, and the crossings' canonical
    orientation), and a zero width has a normal too."""
    c = points[:, :, 0, :, :2]
    tangent = torch.cat([c[:, :, 1:2] - c[:, :, :1], c[:, :, 2:] - c[:, :, :-2], c[:, :, -1:] - c[:, :, -2:-1]], 2)
    normal = torch.stack([-tangent[..., 1], tangent[..., 0], torch.zeros_like(tangent[..., 0])], -1)
    return normal / normal.norm(dim=-1, keepdim=True).clamp(min=1e-6)


def on_ground(points: Tensor, prior_points: Tensor, prior_mask: Tensor) -> Tensor:
    """Elements `points` `(B, Q, 3, P, 3)` (ego frame, metres) with every point's height set to the stale map's
    ground there: the inverse-distance-weighted height of the `GROUND_NEIGHBOURS` boundary points of the present
    prior elements (`prior_points` `(B, M, 3, P', 3)`, present where `prior_mask` `(B, M)`) nearest to it in the
    ground plane, of those within `GROUND_RADIUS_M`. A point with none keeps its own height."""
    b = points.shape[0]
    ref = prior_points[:, :, 1:].flatten(1, 3)  # (B, M·2·P', 3): the boundaries; each centerline lies between
    if ref.shape[1] == 0:
        return points
    present = prior_mask[:, :, None, None].expand(prior_points[:, :, 1:].shape[:4]).flatten(1)  # (B, M·2·P')
    query = points.reshape(b, -1, 3)  # (B, Q·3·P, 3)
    d = torch.cdist(query[..., :2], ref[..., :2]).masked_fill(~present[:, None], torch.inf)
    near, index = d.topk(min(GROUND_NEIGHBOURS, ref.shape[1]), -1, largest=False)  # (B, Q·3·P, k)
    weight = torch.where(near <= GROUND_RADIUS_M, 1 / near.clamp(min=0.05), torch.zeros_like(near))
    z = ref[..., 2].gather(1, index.flatten(1)).view_as(index)
    total = weight.sum(-1)
    height = torch.where(total > 0, (weight * z).sum(-1) / total.clamp(min=1e-9), query[..., 2])
    return torch.cat([query[..., :2], height[..., None]], -1).view_as(points)


def moved_apart(points: Tensor, normal: Tensor, shift: Tensor) -> Tensor:
    """Elements `(B, Q, 3, P, 3)` with the left boundary moved `shift[:, :, 0]` metres along `normal` `(B, Q, P, 3)`
    and the right `shift[:, :, 1]` against it (`shift` `(B, Q, 2)`, or `(B, Q, 2, P)` per point: outward), the
    centerline between them."""
    if shift.dim() == 3:
        shift = shift[..., None]
    left = points[:, :, 1] + shift[:, :, 0, :, None] * normal
    right = points[:, :, 2] - shift[:, :, 1, :, None] * normal
    return torch.stack([(left + right) / 2, left, right], 2)


def direction(points: Tensor) -> Tensor:
    """`(B, Q, 3)` unit directions in the ground plane of elements `(B, Q, 3, P, 3)`: from the centerline's first
    point to its last (across the road for a crossing)."""
    d = points[:, :, 0, -1] - points[:, :, 0, 0]
    d = torch.cat([d[..., :2], torch.zeros_like(d[..., 2:])], -1)
    return d / d.norm(dim=-1, keepdim=True).clamp(min=1e-6)


def stretched(points: Tensor, along: Tensor, shift: Tensor) -> Tensor:
    """Elements `(B, Q, 3, P, 3)` with their first points moved `shift[..., 0]` metres against `along` `(B, Q, 3)`
    and their last `shift[..., 1]` along it (`shift` `(B, Q, 2)`: outward), the points between in proportion to
    their index (the model's polylines are evenly spaced)."""
    t = torch.linspace(0, 1, points.shape[3], device=points.device, dtype=points.dtype)
    move = shift[..., 1, None] * t - shift[..., 0, None] * (1 - t)  # (B, Q, P)
    return points + move[:, :, None, :, None] * along[:, :, None, None, :]


def _evidence(config: ModelConfig) -> nn.Sequential:
    """`(N, 4 + C, S) -> (N, 1, S)`: a score per profile sample, from the 11 samples around it; zero at first."""
    layers = nn.Sequential(
        nn.Conv1d(4 + config.num_classes, HIDDEN, 5, padding=2),
        nn.ReLU(inplace=True),
        nn.Conv1d(HIDDEN, HIDDEN, 5, padding=2),
        nn.ReLU(inplace=True),
        nn.Conv1d(HIDDEN, 1, 3, padding=1),
    )
    nn.init.zeros_(layers[-1].weight)
    nn.init.zeros_(layers[-1].bias)
    return layers


class EdgeRefiner(nn.Module):
    """See module docstring."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.register_buffer("steps", torch.linspace(-EDGE_RANGE_M, EDGE_RANGE_M, EDGE_SAMPLES), persistent=False)
        self.register_buffer("end_steps", torch.linspace(-END_RANGE_M, END_RANGE_M, END_SAMPLES), persistent=False)
        self.evidence = _evidence(config)  # across the boundaries
        self.end_evidence = _evidence(config) if config.edge_refine_ends else None  # along them, at the ends

    def _sample(
        self,
        base: Tensor,
        outward: Tensor,
        steps: Tensor,
        images: Tensor,
        K: Tensor,
        ego_SE3_cam: Tensor,
        cam_mask: Tensor,
    ) -> Tensor:
        """`(B, Q, D, R, S, 4)` pixel profiles through road points `base` `(B, Q, D, R, 3)` (ego frame, metres; D
        sides) along unit directions `outward` `(B, Q, D, R, 3)` at offsets `steps` `(S,)`: per sample (from inside
        to outside) the mean normalised RGB of the cameras that see the profile point and the share of the present
        cameras that do (0 and 0 where none does)."""
        b, q, sides, r = base.shape[:4]
        s = len(steps)
        profile = base[..., None, :] + steps[:, None] * outward[..., None, :]  # (B, Q, D, R, S, 3)
        uv, valid = project_to_cameras(profile.reshape(b, q * sides * r, s, 3), K, ego_SE3_cam, self.config.image_size)
        n = images.shape[1]
        pixels = F.grid_sample(images.flatten(0, 1), (2 * uv - 1).flatten(0, 1), align_corners=False)
        pixels = pixels.view(b, n, 3, q * sides * r, s)  # (B, N, 3, Q·D·R, S)
        seen = (valid & cam_mask[:, :, None, None]).to(pixels.dtype)[:, :, None]
        count = seen.sum(1)
        mean = (pixels * seen).sum(1) / count.clamp(min=1)
        features = torch.cat([mean, count / max(n, 1)], 1).view(b, 4, q, sides, r, s)
        return features.permute(0, 2, 3, 4, 5, 1)

    def profiles(
        self, points: Tensor, images: Tensor, K: Tensor, ego_SE3_cam: Tensor, cam_mask: Tensor
    ) -> tuple[Tensor, Tensor]:
        """The pixel profiles across both boundaries of elements `points` `(B, Q, 3, P, 3)` (ego frame, metres).

        Returns:
            `(B, Q, 2, R, S, 4)` per side (left, right), point along the boundary and sample (`_sample`); and
            `(B, Q, P, 3)` the left boundary's outward normal (unit, in the ground plane, the centerline's
            left-hand normal; the right's is its negative).
        """
        _, left, right = points.unbind(2)
        normal = left_normal(points)
        r = self.config.edge_refine_points
        base = torch.stack([resample_polyline(left, r), resample_polyline(right, r)], 2)  # (B, Q, 2, R, 3)
        outward = resample_polyline(normal, r)
        outward = torch.stack([outward, -outward], 2)
        return self._sample(base, outward, self.steps, images, K, ego_SE3_cam, cam_mask), normal

    def end_profiles(
        self, points: Tensor, images: Tensor, K: Tensor, ego_SE3_cam: Tensor, cam_mask: Tensor
    ) -> tuple[Tensor, Tensor]:
        """The pixel profiles through both ends of elements `points` `(B, Q, 3, P, 3)` (`edge_refine_ends`).

        Returns:
            `(B, Q, 2, R, S, 4)` per end (first, last), point across the end (`edge_refine_points` evenly from the
            left boundary's end to the right's) and sample, along the end's outward direction (`_sample`); and
            `(B, Q, 3)` the elements' direction (`direction`).
        """
        _, left, right = points.unbind(2)
        along = direction(points)
        r = self.config.edge_refine_points
        t = torch.linspace(0, 1, r, device=points.device, dtype=points.dtype)[:, None]
        # (B, Q, 2, R, 3): per end, R points from the left boundary's end to the right's.
        base = torch.stack([left[:, :, i, None] * (1 - t) + right[:, :, i, None] * t for i in (0, -1)], 2)
        outward = torch.stack([-along, along], 2)[:, :, :, None].expand_as(base)
        return self._sample(base, outward, self.end_steps, images, K, ego_SE3_cam, cam_mask), along

    def _scores(self, evidence: nn.Module, features: Tensor, logits: Tensor) -> Tensor:
        """`(B, Q, 2, R, S)` `evidence`'s score of every sample of the profiles `features` `(B, Q, 2, R, S, 4)`,
        given the queries' class `logits` `(B, Q, C)`."""
        b, q, _, r, s, _ = features.shape
        probs = logits.detach().sigmoid()[:, :, None, None, None].expand(-1, -1, 2, r, s, -1)  # (B, Q, 2, R, S, C)
        x = torch.cat([features, probs], -1).reshape(b * q * 2 * r, s, -1).transpose(1, 2)
        return evidence(x).view(b, q, 2, r, s)

    @staticmethod
    def _soft_argmax(score: Tensor, steps: Tensor) -> Tensor:
        """`(...)` the soft-argmax over the offsets `steps` `(S,)` of scores `(..., R, S)` summed over R."""
        return (score.sum(-2).softmax(-1) * steps).sum(-1)

    def _boundary_shift(self, features: Tensor, logits: Tensor, num_points: int) -> Tensor:
        """The boundaries' outward shifts from their profiles `features` `(B, Q, 2, R, S, 4)`: `(B, Q, 2)` from
        all R points' scores; with `edge_refine_turn`, `(B, Q, 2, num_points)` along each boundary, that shift at
        its middle plus a slope, the difference of its halves' shifts over the distance between their centres."""
        score = self._scores(self.evidence, features, logits)
        shift = self._soft_argmax(score, self.steps)
        if not self.config.edge_refine_turn:
            return shift
        r = score.shape[3]
        half = r // 2
        first = self._soft_argmax(score[..., :half, :], self.steps)
        last = self._soft_argmax(score[..., half:, :], self.steps)
        t = torch.linspace(0, 1, r, device=score.device, dtype=score.dtype)  # the profiles' places along the boundary
        slope = (last - first) / (t[half:].mean() - t[:half].mean())  # (B, Q, 2): metres per boundary length
        along = torch.linspace(-0.5, 0.5, num_points, device=score.device, dtype=score.dtype)
        return shift[..., None] + slope[..., None] * along

    def refine(self, points: Tensor, logits: Tensor, cameras: tuple[Tensor, Tensor, Tensor, Tensor]) -> Tensor:
        """`(B, Q, 3, P, 3)` elements `points` with both boundaries shifted along their normals and, with
        `edge_refine_ends`, the crossings' ends along their direction (see module doc); `logits` `(B, Q, C)` their
        class logits; `cameras` `(images, K, ego_SE3_cam, cam_mask)`."""
        features, normal = self.profiles(points, *cameras)  # (B, Q, 2, R, S, 4)
        refined = moved_apart(points, normal, self._boundary_shift(features, logits, points.shape[3]))
        if self.end_evidence is None:
            return refined
        features, along = self.end_profiles(refined, *cameras)
        crossing = logits.detach().sigmoid()[..., PED_CROSSING, None]  # (B, Q, 1): a lane's ends are not paint
        shift = self._soft_argmax(self._scores(self.end_evidence, features, logits), self.end_steps)
        return stretched(refined, along, crossing * shift)

    def forward(
        self,
        output: dict[str, Tensor],
        images: Tensor,
        K: Tensor,
        ego_SE3_cam: Tensor,
        cam_mask: Tensor,
        prior_points: Tensor | None = None,
        prior_mask: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """The last decoder layer's `output` with `points` refined (`edge_refine_passes` times) and the unrefined
        ones as `coarse_points`; in training with `edge_refine_noise_m`, also `denoised_points`: every query
        refined once from its unrefined geometry with each boundary moved along its normal by a uniform draw within
        ±`edge_refine_noise_m`.
        With the prior map, the geometry is first set on its ground (`on_ground`) and the refined elements end on
        it: the profiles are read on the road itself, whatever height the decoder gave.

        Args:
            output: one layer's outputs (`MapDecoder.forward`): `points (B, Q, 3, P, 3)`, `logits (B, Q, C)`.
            images: `(B, N, 3, H, W)` normalised images at `image_size`; K, ego_SE3_cam, cam_mask, prior_points and
                prior_mask as `ModelInputs`.
        """
        points, logits = output["points"], output["logits"]
        cameras = (images, K, ego_SE3_cam, cam_mask)

        def grounded(x: Tensor) -> Tensor:
            return x if prior_points is None or prior_mask is None else on_ground(x, prior_points, prior_mask)

        q0 = self.config.prior_slots  # the prior's slots keep the stale map's geometry
        coarse = grounded(points.detach())
        refined = grounded(self.refine(coarse[:, q0:], logits[:, q0:], cameras))
        for _ in range(self.config.edge_refine_passes - 1):  # each pass reads the profiles at the last's geometry
            refined = grounded(self.refine(refined.detach(), logits[:, q0:], cameras))
        # The refined output trains only the shift; `coarse_points` trains the decoder, as without refinement.
        out = output | {"points": torch.cat([points[:, :q0].detach(), refined], 1), "coarse_points": points}
        noise = self.config.edge_refine_noise_m
        if self.training and noise:
            draw = noise * (2 * torch.rand(*coarse.shape[:2], 4, device=coarse.device) - 1)
            noisy = moved_apart(coarse, left_normal(coarse), draw[..., :2])
            if self.end_evidence is not None:
                crossing = (logits.detach().sigmoid()[..., PED_CROSSING, None] >= 0.5).to(draw)
                # The same share of their wider range: ends move up to twice as far as boundaries.
                noisy = stretched(noisy, direction(coarse), crossing * draw[..., 2:] * (END_RANGE_M / EDGE_RANGE_M))
            out["denoised_points"] = self.refine(noisy, logits, cameras)
        return out
