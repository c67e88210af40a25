"""BEV encoder (BEVFormer-style, single frame) with prior cross-attention after each spatial cross-attention.

BEV queries over the field of view (`bev_h × bev_w` cells) with a learned positional encoding. Each layer:

1. deformable self-attention on the BEV (BEVFormer's temporal self-attention without history);
2. spatial cross-attention: each cell's pillar reference points (at `pillar_heights`) are projected into every
   camera with the frame's K and `ego_SE3_cam`; deformable sampling around them on every FPN level, averaged over
   the cameras that see the cell. Only the cells a camera sees are computed for it (BEVFormer's rebatching);
3. cross-attention to the encoded stale map (ExelMap / SMERF), unless the model has no prior there;
4. feed-forward.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from exelmap.model.attention import DeformableAttention
from exelmap.model.config import ModelConfig
from exelmap.model.geometry import bev_cell_centers, bev_location, project_to_cameras


class FeedForward(nn.Sequential):
    def __init__(self, dim: int, hidden: int, dropout: float) -> None:
        super().__init__(
            nn.Linear(dim, hidden),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(hidden, dim),
            nn.Dropout(dropout),
        )


class PriorCrossAttention(nn.Module):
    """Queries attend to the stale-map tokens (residual + norm)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(config.dim, config.prior_heads, dropout=config.dropout, batch_first=True)
        self.norm = nn.LayerNorm(config.dim)

    def forward(self, x: Tensor, pos: Tensor, prior: Tensor, prior_valid: Tensor) -> Tensor:
        out, _ = self.attn(x + pos, prior, prior, key_padding_mask=~prior_valid, need_weights=False)
        return self.norm(x + out)


class CameraAttention(DeformableAttention):
    """Deformable attention of queries to the camera features around their reference points' projections,
    averaged over the cameras that see the query (BEVFormer's spatial cross-attention). Computed only for the
    (camera, query) pairs where one of the query's points is seen (BEVFormer's rebatching)."""

    def cameras(self, query: Tensor, feats: list[Tensor], cam_ref: Tensor, cam_valid: Tensor) -> Tensor:
        """Attend.

        Args:
            query: `(B, Q, D)`.
            feats: per FPN level `(B·N, D, H_l, W_l)` camera features.
            cam_ref: `(B, N, Q, R, 2)` the reference points in every camera, normalised `[0, 1]`.
            cam_valid: `(B, N, Q, R)` the points a present camera sees.

        Returns:
            `(B, Q, D)` (before the residual connection; zero for a query no camera sees).
        """
        b, q, d = query.shape
        n = cam_ref.shape[1]
        seen = cam_valid.any(-1)  # (B, N, Q)
        count = seen.sum(-1)  # (B, N)
        q_max = max(int(count.max()), 1)
        order = torch.argsort((~seen).to(torch.int8), dim=-1, stable=True)[..., :q_max]  # seen queries first
        slot_ok = torch.arange(q_max, device=query.device) < count[..., None]  # (B, N, q_max)
        gathered = torch.gather(query[:, None].expand(b, n, q, d), 2, order[..., None].expand(-1, -1, -1, d))
        r = cam_ref.shape[3]
        ref = torch.gather(cam_ref, 2, order[..., None, None].expand(-1, -1, -1, r, 2))
        ref_ok = torch.gather(cam_valid, 2, order[..., None].expand(-1, -1, -1, r)) & slot_ok[..., None]
        levels = [f.shape[-2:] for f in feats]
        scale = query.new_tensor([[1.0 / lw, 1.0 / lh] for lh, lw in levels])
        out = self(
            gathered.reshape(b * n, q_max, d),
            feats,
            ref.reshape(b * n, q_max, r, 2),
            scale,
            ref_ok.reshape(b * n, q_max, r),
        )
        out = out.reshape(b, n, q_max, d) * slot_ok[..., None]
        total = query.new_zeros(b, n, q, d).scatter_add_(2, order[..., None].expand(-1, -1, -1, d), out).sum(1)
        return total / seen.sum(1).clamp(min=1)[..., None]


class BEVEncoderLayer(nn.Module):
    def __init__(self, config: ModelConfig, with_prior: bool) -> None:
        super().__init__()
        d = config.dim
        self.self_attn = DeformableAttention(d, config.heads, 1, config.bev_self_points, 1, config.dropout)
        self.sca = CameraAttention(
            d, config.heads, config.fpn_levels, config.sca_points, len(config.pillar_heights), config.dropout
        )
        self.prior = PriorCrossAttention(config) if with_prior else None
        self.ffn = FeedForward(d, config.ffn_dim, config.dropout)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)

    def forward(
        self,
        bev: Tensor,
        pos: Tensor,
        bev_ref: Tensor,
        shape: tuple[int, int],
        feats: list[Tensor] | None,
        cam_ref: Tensor | None,
        cam_valid: Tensor | None,
        prior: tuple[Tensor, Tensor] | None,
    ) -> Tensor:
        b, _, d = bev.shape
        h, w = shape
        bev_map = bev.transpose(1, 2).reshape(b, d, h, w)
        cell = bev.new_tensor([[1.0 / w, 1.0 / h]])
        bev = self.norm1(bev + self.self_attn(bev + pos, [bev_map], bev_ref.expand(b, -1, -1, -1), cell))
        if feats is not None:
            bev = self.norm2(bev + self.sca.cameras(bev + pos, feats, cam_ref, cam_valid))
        if self.prior is not None and prior is not None:
            bev = self.prior(bev, pos, *prior)
        return self.norm3(bev + self.ffn(bev))


class BEVEncoder(nn.Module):
    """Camera features + cameras + prior tokens → `(B, bev_h · bev_w, D)` BEV features."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        q = config.bev_h * config.bev_w
        self.queries = nn.Parameter(torch.randn(q, config.dim) * 0.02)
        self.pos = nn.Parameter(torch.randn(q, config.dim) * 0.02)
        with_prior = config.prior_mode == "cross_attention"
        self.layers = nn.ModuleList(BEVEncoderLayer(config, with_prior) for _ in range(config.encoder_layers))
        self.register_buffer("cells", bev_cell_centers(config), persistent=False)

    def camera_references(self, K: Tensor, ego_SE3_cam: Tensor, cam_mask: Tensor) -> tuple[Tensor, Tensor]:
        """Pillar reference points of every BEV cell in every camera: `(B, N, Q, Z, 2)` and validity."""
        heights = self.cells.new_tensor(self.config.pillar_heights)
        pillars = torch.cat(
            [
                self.cells[:, None, :].expand(-1, len(heights), -1),
                heights[None, :, None].expand(len(self.cells), -1, 1),
            ],
            -1,
        )
        ref, valid = project_to_cameras(pillars, K, ego_SE3_cam, self.config.image_size)
        return ref, valid & cam_mask[:, :, None, None]

    def forward(
        self,
        feats: list[Tensor] | None,
        K: Tensor,
        ego_SE3_cam: Tensor,
        cam_mask: Tensor,
        prior: tuple[Tensor, Tensor] | None,
    ) -> Tensor:
        """Encode.

        Args:
            feats: per FPN level `(B·N, D, H_l, W_l)` camera features; None for the no-image control.
            K: `(B, N, 3, 3)`; ego_SE3_cam: `(B, N, 4, 4)`; cam_mask: `(B, N)` cameras present.
            prior: `(tokens (B, M+1, D), valid (B, M+1))` or None.
        """
        b = K.shape[0]
        cam_ref, cam_valid = self.camera_references(K, ego_SE3_cam, cam_mask) if feats is not None else (None, None)
        bev = self.queries[None].expand(b, -1, -1)
        pos = self.pos[None].expand(b, -1, -1)
        bev_ref = bev_location(self.cells, self.config)[None, :, None, :]
        for layer in self.layers:
            bev = layer(bev, pos, bev_ref, (self.config.bev_h, self.config.bev_w), feats, cam_ref, cam_valid, prior)
        return bev
