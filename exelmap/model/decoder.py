"""LaneSegNet-style map decoder with prior cross-attention ("double cross-attention") and the output heads.

`num_queries` learnable lane-segment queries. Each layer: self-attention; lane attention (deformable attention on the
BEV around reference points on the current left and right boundaries, `lane_ref_points` each); with
`decoder_image_points`, image attention (the same reference points, at their heights, projected into the cameras
and sampled there on every FPN level); cross-attention to the stale map (with `double_cross_attention`);
feed-forward. After each layer the heads read the queries:

- class logits (lane, ped_crossing);
- geometry by iterative refinement: the centerline (10 points × xyz, normalised, refined in inverse-sigmoid space
  from the previous layer's) and an offset o (metres, refined additively from zero): left = c + o, right = c − o;
- left / right boundary type (3-way each);
- lane-segment topology (successor logits between queries);
- the change heads: one per detected change (insertion, deletion, marking), each Linear-ReLU-Dropout layers to one
  logit, stacked as `change (B, Q, len(DETECTED))`;
- with `w_mask`, LaneSegNet's instance mask: an MLP embedding of the query, multiplied with every BEV cell's
  feature, one logit per cell.

With `selected_queries` (two-stage query selection), a per-cell class head scores the BEV; the last queries start
at the top cells of each class (the learned reference shape moved there) and add the cell's feature to their
content; with `cell_geometry` they start instead from the element that a per-cell head regresses for their
class at their cell (its outputs are `cell_points`), and with `cell_nms_m` the cells of a class are taken so that
their elements' centres lie apart (non-maximum suppression). With `prior_mode = "queries"` the prior elements instead
initialise the first decoder queries (content from their tokens, reference centerline and offset from their
geometry), as Mind-the-Map / M3TR do; the first
`max_prior_elements` slots without a prior element are padding (masked in self-attention, class logits −10⁴).
With `aux_repeat`, training also decodes the one-to-many group of selected queries (`ModelConfig.aux_repeat`),
apart from the main queries; its outputs are the `aux_*` keys (class, geometry and types only).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from exelmap.data.change import DETECTED
from exelmap.model.attention import DeformableAttention
from exelmap.model.bev_encoder import CameraAttention, FeedForward, PriorCrossAttention
from exelmap.model.config import ModelConfig
from exelmap.model.geometry import (
    bev_cell_centers,
    bev_location,
    cells_covered,
    denormalize,
    normalize,
    project_to_cameras,
)


def inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    x = x.clamp(eps, 1 - eps)
    return torch.log(x / (1 - x))


def resample_polyline(points: Tensor, n: int) -> Tensor:
    """`(..., P, C)` polylines → `(..., n, C)` by linear interpolation at evenly spaced point indices."""
    p = points.shape[-2]
    t = torch.linspace(0, p - 1, n, device=points.device)
    lo = t.floor().long().clamp(max=p - 2)
    frac = (t - lo)[:, None]
    return points[..., lo, :] * (1 - frac) + points[..., lo + 1, :] * frac


def distinct_top(score: Tensor, centres: Tensor, k: int, radius: float) -> Tensor:
    """`(B, k, C)` indices of `k` cells per class, greedily the best-scoring `score` `(B, HW, C)` whose element
    centre `centres` `(B, HW, C, 2)` (metres) lies at least `radius` from every one taken before (non-maximum
    suppression); once none is left so far away, the best of the rest. Cells scored -inf come last."""
    b, hw, c = score.shape
    flat = score.transpose(1, 2).reshape(b * c, hw).clamp(min=-1e9)  # -inf cells last, yet before taken ones
    xy = centres.transpose(1, 2).reshape(b * c, hw, 2)
    rows = torch.arange(b * c, device=score.device)
    near = torch.zeros_like(flat, dtype=torch.bool)
    taken = torch.zeros_like(near)
    picks = []
    for _ in range(k):
        # Below every cell not near a taken one, above the -inf ones; taken cells never again.
        ranked = torch.where(near, flat - 1e6, flat).masked_fill(taken, float("-inf"))
        pick = ranked.argmax(1)
        picks.append(pick)
        taken[rows, pick] = True
        near |= (xy - xy[rows, pick][:, None]).norm(dim=-1) < radius
    return torch.stack(picks, 1).view(b, c, k).transpose(1, 2)


class ChangeHead(nn.Sequential):
    """Linear-ReLU-Dropout, Linear-ReLU-Dropout, Linear → one logit."""

    def __init__(self, dim: int, hidden: int, dropout: float) -> None:
        super().__init__(
            nn.Linear(dim, hidden),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(hidden, hidden),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(hidden, 1),
        )


class Heads(nn.Module):
    """Per-layer output heads (one set per decoder layer, as DETR-style auxiliary outputs)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d, p = config.dim, config.num_points
        self.cls = nn.Linear(d, config.num_classes)
        self.reg = nn.Sequential(
            nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, 2 * p * 3)
        )
        self.types = nn.Linear(d, 2 * config.num_boundary_types)
        self.topo_src = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, d))
        self.topo_dst = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, d))
        self.change = nn.ModuleDict({c.noun: ChangeHead(d, config.change_hidden, config.dropout) for c in DETECTED})
        # LaneSegNet's instance masks: a query embedding whose product with each BEV cell's feature is its logit.
        self.mask = (
            nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, d)) if config.w_mask > 0 else None
        )
        nn.init.constant_(self.cls.bias, -4.6)  # prior probability 0.01 (focal-loss initialisation)
        nn.init.zeros_(self.reg[-1].weight)
        nn.init.zeros_(self.reg[-1].bias)


class DecoderLayer(nn.Module):
    def __init__(self, config: ModelConfig, with_prior: bool) -> None:
        super().__init__()
        d = config.dim
        self.self_attn = nn.MultiheadAttention(d, config.heads, dropout=config.dropout, batch_first=True)
        self.lane_attn = DeformableAttention(
            d, config.heads, 1, config.lane_points_per_ref, 2 * config.lane_ref_points, config.dropout
        )
        self.prior = PriorCrossAttention(config) if with_prior else None
        self.ffn = FeedForward(d, config.ffn_dim, config.dropout)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.image_attn = self.norm_image = None
        if config.decoder_image_points:
            self.image_attn = CameraAttention(
                d,
                config.heads,
                config.fpn_levels,
                config.decoder_image_points,
                2 * config.lane_ref_points,
                config.dropout,
            )
            self.norm_image = nn.LayerNorm(d)

    def forward(
        self,
        x: Tensor,
        pos: Tensor,
        bev_map: Tensor,
        ref: Tensor,
        prior: tuple[Tensor, Tensor] | None,
        cell: Tensor,
        padding: Tensor | None = None,
        image: tuple[list[Tensor], Tensor, Tensor] | None = None,
    ) -> Tensor:
        """One layer; `image` is `(feats, cam_ref (B, N, Q, 2R, 2), cam_valid (B, N, Q, 2R))` for the image
        attention (`ModelConfig.decoder_image_points`), the lane reference points in every camera."""
        q = x + pos
        x = self.norm1(x + self.self_attn(q, q, x, key_padding_mask=padding, need_weights=False)[0])
        x = self.norm2(x + self.lane_attn(x + pos, [bev_map], ref, cell))
        if self.image_attn is not None and image is not None:
            x = self.norm_image(x + self.image_attn.cameras(x + pos, *image))
        if self.prior is not None and prior is not None:
            x = self.prior(x, pos, *prior)
        return self.norm3(x + self.ffn(x))


class MapDecoder(nn.Module):
    """BEV features (+ prior tokens) → per-layer outputs (see module docstring)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        d, p = config.dim, config.num_points
        self.query = nn.Embedding(config.num_queries, 2 * d)
        self.init_ref = nn.Linear(d, p * 3)
        with_prior = config.prior_mode == "cross_attention" and config.double_cross_attention
        self.layers = nn.ModuleList(DecoderLayer(config, with_prior) for _ in range(config.decoder_layers))
        self.heads = nn.ModuleList(Heads(config) for _ in range(config.decoder_layers))
        if config.prior_mode == "queries":
            self.prior_query = nn.Linear(d, 2 * d)
        if config.selected_queries:
            self.cell_cls = nn.Linear(d, config.num_classes)
            self.cell_content = nn.Linear(d, d)
            nn.init.constant_(self.cell_cls.bias, -4.6)
        if config.cell_geometry:
            self.cell_reg = nn.Sequential(
                nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, config.num_classes * 2 * p * 3)
            )

    def forward(
        self,
        bev: Tensor,
        prior: tuple[Tensor, Tensor] | None,
        prior_points: Tensor | None = None,
        prior_mask: Tensor | None = None,
        prior_kind: Tensor | None = None,
        cameras: tuple[list[Tensor], Tensor, Tensor, Tensor] | None = None,
    ) -> list[dict[str, Tensor]]:
        """Decode.

        Args:
            bev: `(B, bev_h · bev_w, D)` BEV features.
            prior: `(tokens (B, M+1, D), valid (B, M+1))` for the prior cross-attention, or None.
            prior_points, prior_mask, prior_kind: `(B, M, 3, P, 3)`, `(B, M)` and `(B, M)`: for
                `prior_mode = "queries"` only.
            cameras: `(feats, K, ego_SE3_cam, cam_mask)` as the BEV encoder takes them, for the decoder's image
                attention (`decoder_image_points`); None without it.

        Returns:
            One dict per layer: `logits (B, Q, C)`, `points (B, Q, 3, P, 3)` (centerline, left, right; metres),
            `types (B, Q, 2, T)`, `topology (B, Q, Q)`, `change (B, Q, len(DETECTED))`, `valid (B, Q)` (false for
            the padding slots, which are never matched to a target); with `w_mask` the instance-mask logits
            `masks (B, Q, bev_h · bev_w)`; with
            `selected_queries` the first also holds the BEV cell logits `cells (B, bev_h · bev_w, C)`, and with
            `cell_geometry` the elements regressed at the cells, `cell_points (B, bev_h · bev_w, C, 3, P, 3)`
            (centerline, left, right; metres).
        """
        cfg = self.config
        b = bev.shape[0]
        bev_map = bev.transpose(1, 2).reshape(b, cfg.dim, cfg.bev_h, cfg.bev_w)
        embed = self.query.weight[None].expand(b, -1, -1)
        x, pos = embed.split(cfg.dim, -1)
        center = self.init_ref(pos).sigmoid().view(b, -1, cfg.num_points, 3)  # normalised centerline
        offset = torch.zeros_like(center)
        cells = aux = cell_points = None
        cross = prior if cfg.prior_mode == "cross_attention" and cfg.double_cross_attention else None
        if cfg.selected_queries:
            cells = self.cell_cls(bev)
            if cfg.cell_geometry:
                cell_points = self._cell_points(bev)
            s = cfg.selected_queries
            if self.training and cfg.aux_repeat:
                # The one-to-many group: the selected queries, `aux_repeat` times, at the top cells of each class
                # with no cell left out for the prior; decoded on their own (they see neither the main queries
                # nor, with prior_mode "queries", the prior), and not made at inference.
                def repeated(t: Tensor) -> Tensor:  # (B, S, ...): each class's S / C, `aux_repeat` times
                    reps = (1, cfg.aux_repeat) + (1,) * (t.dim() - 2)
                    return torch.cat([part.repeat(reps) for part in t[:, -s:].chunk(cfg.num_classes, 1)], 1)

                aux_x, aux_center, aux_offset = self._selected_queries(
                    bev, cells, cell_points, None, repeated(x), repeated(center)
                )
                aux = self._decode(aux_x, repeated(pos), aux_center, aux_offset, bev_map, cross, None, True, cameras)
            covered = None
            if cfg.prior_mode == "queries" and prior_points is not None and prior_points.shape[1]:
                covered = torch.stack(
                    [cells_covered(prior_points, prior_mask & (prior_kind == k), cfg) for k in range(cfg.num_classes)],
                    -1,
                )
            xs, centers, offsets = self._selected_queries(bev, cells, cell_points, covered, x[:, -s:], center[:, -s:])
            x, center = torch.cat([x[:, :-s], xs], 1), torch.cat([center[:, :-s], centers], 1)
            offset = torch.cat([offset[:, :-s], offsets], 1)
        if cfg.prior_mode == "queries" and prior is not None:
            x, pos, center, offset = self._prior_queries(prior, prior_points, prior_mask, x, pos, center, offset)
        padding = None  # prior slots without a prior element: not queries (no attention, never a detection)
        if cfg.prior_mode == "queries" and prior_mask is not None:
            padding = torch.zeros(b, cfg.num_queries, dtype=torch.bool, device=bev.device)
            padding[:, : cfg.prior_slots] = True
            padding[:, : prior_mask.shape[1]] = ~prior_mask
        outputs = self._decode(x, pos, center, offset, bev_map, cross, padding, False, cameras)
        if cells is not None:
            outputs[0]["cells"] = cells
        if cell_points is not None:
            outputs[0]["cell_points"] = cell_points
        for out, aux_out in zip(outputs, aux or [], strict=False):
            out |= {f"aux_{k}": v for k, v in aux_out.items()}
        return outputs

    def _decode(
        self,
        x: Tensor,
        pos: Tensor,
        center: Tensor,
        offset: Tensor,
        bev_map: Tensor,
        cross: tuple[Tensor, Tensor] | None,
        padding: Tensor | None,
        detection_only: bool,
        cameras: tuple[list[Tensor], Tensor, Tensor, Tensor] | None,
    ) -> list[dict[str, Tensor]]:
        """Run the layers on queries `x`, `pos` `(B, Q, D)` with reference `center` `(B, Q, P, 3)` (normalised) and
        `offset` (metres); per layer the heads' outputs (only class, geometry and types if `detection_only`)."""
        cfg = self.config
        b = x.shape[0]
        cell = x.new_tensor([[1.0 / cfg.bev_w, 1.0 / cfg.bev_h]])
        valid = torch.ones(b, x.shape[1], dtype=torch.bool, device=x.device) if padding is None else ~padding
        outputs = []
        for layer, heads in zip(self.layers, self.heads, strict=True):
            points = self._boundary_points(center, offset)  # (B, Q, 2R, 3) metres, ego frame
            image = None
            if cameras is not None and layer.image_attn is not None:
                feats, K, ego_SE3_cam, cam_mask = cameras
                cam_ref, cam_valid = project_to_cameras(points.detach(), K, ego_SE3_cam, cfg.image_size)
                image = (feats, cam_ref, cam_valid & cam_mask[:, :, None, None])
            ref = bev_location(points[..., :2], cfg).clamp(0, 1)
            x = layer(x, pos, bev_map, ref, cross, cell, padding, image)
            reg = heads.reg(x).view(b, -1, 2, cfg.num_points, 3)
            center = (inverse_sigmoid(center.detach()) + reg[:, :, 0]).sigmoid()
            offset = offset + reg[:, :, 1]  # metres
            c = denormalize(center, cfg)
            out = {
                "logits": heads.cls(x) if padding is None else heads.cls(x).masked_fill(padding[..., None], -1e4),
                "points": torch.stack([c, c + offset, c - offset], 2),
                "types": heads.types(x).view(b, -1, 2, cfg.num_boundary_types),
            }
            if not detection_only:
                out["topology"] = heads.topo_src(x) @ heads.topo_dst(x).transpose(1, 2) / cfg.dim**0.5
                out["change"] = torch.stack([heads.change[c.noun](x)[..., 0] for c in DETECTED], -1)
                out["valid"] = valid
                if heads.mask is not None:
                    out["masks"] = torch.einsum("bqd,bdn->bqn", heads.mask(x), bev_map.flatten(2))
            outputs.append(out)
            offset = offset.detach()
        return outputs

    def _cell_points(self, bev: Tensor) -> Tensor:
        """`(B, HW, C, 3, P, 3)` the element regressed at each cell for each class (centerline, left, right)."""
        cfg = self.config
        b, hw = bev.shape[:2]
        # A readout of the BEV: its loss does not reach the features the change heads share (letting it reach them
        # was measured on two seeds and did not help: docs/benchmarks.md).
        reg = self.cell_reg(bev.detach()).view(b, hw, cfg.num_classes, 2, cfg.num_points, 3)
        xy = bev_cell_centers(cfg, bev.device)
        origin = torch.cat([xy, torch.zeros_like(xy[:, :1])], -1)[None, :, None, None]  # (1, HW, 1, 1, 3)
        c, o = origin + reg[:, :, :, 0], reg[:, :, :, 1]
        return torch.stack([c, c + o, c - o], 3)

    def _selected_queries(
        self,
        bev: Tensor,
        cells: Tensor,
        cell_points: Tensor | None,
        covered: Tensor | None,
        x: Tensor,
        center: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Selected queries `x` `(B, S, D)` (S / C per class, class 0's first) at the top-scoring cells of each
        class, and their references: `center` `(B, S, P, 3)` (normalised) and offset (metres), either the learned
        reference shapes `center` moved to the cells, offset 0, or with `cell_points` the elements regressed there
        (see module doc); cells `covered` `(B, HW, C)` by a prior element of the class (which has its own query)
        are not chosen."""
        cfg = self.config
        s = x.shape[1]
        score = cells.detach()
        if covered is not None:
            score = score.masked_fill(covered, float("-inf"))
        if cell_points is not None and cfg.cell_nms_m > 0:
            centres = cell_points.detach()[:, :, :, 0, :, :2].mean(3)  # (B, HW, C, 2) regressed centres
            top = distinct_top(score, centres, s // cfg.num_classes, cfg.cell_nms_m)
        else:
            top = score.topk(s // cfg.num_classes, dim=1).indices  # (B, S / C, C)
        index = top.transpose(1, 2).flatten(1)  # (B, S): class 0's cells, then class 1's, ...
        feature = torch.gather(bev, 1, index[..., None].expand(-1, -1, bev.shape[-1]))
        x = x + self.cell_content(feature)
        if cell_points is not None:
            k = torch.arange(cfg.num_classes, device=bev.device).repeat_interleave(s // cfg.num_classes)
            chosen = cell_points.detach()[torch.arange(len(index), device=bev.device)[:, None], index, k]
            return x, normalize(chosen[:, :, 0], cfg).clamp(0, 1), (chosen[:, :, 1] - chosen[:, :, 2]) / 2
        xy = bev_cell_centers(cfg, bev.device)[index]  # (B, S, 2) metres
        cell = normalize(torch.cat([xy, torch.zeros_like(xy[..., :1])], -1), cfg)[..., :2]
        xy_moved = center[..., :2] - center[..., :2].mean(2, keepdim=True) + cell[:, :, None]
        moved = torch.cat([xy_moved, center[..., 2:]], -1)
        return x, moved.clamp(0, 1), torch.zeros_like(moved)

    def _boundary_points(self, center: Tensor, offset: Tensor) -> Tensor:
        """`(B, Q, 2R, 3)` the lane attention's reference points on the left and right boundaries (metres)."""
        c = denormalize(center, self.config)
        left = resample_polyline(c + offset, self.config.lane_ref_points)
        right = resample_polyline(c - offset, self.config.lane_ref_points)
        return torch.cat([left, right], 2)

    def _prior_queries(
        self,
        prior: tuple[Tensor, Tensor],
        points: Tensor,
        mask: Tensor,
        x: Tensor,
        pos: Tensor,
        center: Tensor,
        offset: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The first M queries (where `mask` holds) take the prior elements' content, centerline and offset."""
        tokens = prior[0][:, 1:]  # without the null token
        m = tokens.shape[1]
        px, ppos = self.prior_query(tokens).split(self.config.dim, -1)

        def put(prior_value: Tensor, value: Tensor) -> Tensor:
            keep = mask.view(*mask.shape, *([1] * (value.dim() - 2)))
            return torch.cat([torch.where(keep, prior_value, value[:, :m]), value[:, m:]], 1)

        prior_center = normalize(points[:, :, 0], self.config).clamp(0, 1)
        prior_offset = (points[:, :, 1] - points[:, :, 2]) / 2  # metres: left = c + o, right = c - o
        return put(px, x), put(ppos, pos), put(prior_center, center), put(prior_offset, offset)
