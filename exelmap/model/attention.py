"""Deformable attention in pure PyTorch (no custom CUDA op): bilinear `grid_sample` on `2 · loc − 1`.

Each query attends to a few sampling points around its reference points, on one or several feature levels; the
sampling offsets and the attention weights are predicted from the query (Deformable DETR, BEVFormer, LaneSegNet).
`grid_sample` with `align_corners=False` and zero padding samples exactly what the CUDA kernels sample.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def deformable_sample(values: list[Tensor], locations: Tensor, weights: Tensor) -> Tensor:
    """Weighted sum of bilinear samples over levels and points.

    Args:
        values: per level, `(B, heads, C_h, H_l, W_l)` value maps.
        locations: `(B, Q, heads, L, P, 2)` sampling locations, normalised `[0, 1]` (x across width, y down).
        weights: `(B, Q, heads, L, P)` attention weights.

    Returns:
        `(B, Q, heads · C_h)`.
    """
    b, q, h, _, p, _ = locations.shape
    out = 0
    for level, value in enumerate(values):
        c = value.shape[2]
        grid = 2 * locations[:, :, :, level] - 1  # (B, Q, h, P, 2)
        grid = grid.permute(0, 2, 1, 3, 4).reshape(b * h, q, p, 2)
        sampled = F.grid_sample(
            value.reshape(b * h, c, *value.shape[-2:]), grid, mode="bilinear", padding_mode="zeros", align_corners=False
        )  # (B·h, C_h, Q, P)
        w = weights[:, :, :, level].permute(0, 2, 1, 3).reshape(b * h, 1, q, p)
        out = out + (sampled * w).sum(-1)  # (B·h, C_h, Q)
    return out.reshape(b, h, -1, q).permute(0, 3, 1, 2).reshape(b, q, -1)


class DeformableAttention(nn.Module):
    """Multi-level deformable attention of queries to value maps around given reference points.

    Args:
        dim: query / value width.
        heads: attention heads.
        levels: feature levels.
        points: sampling points per reference point, level and head.
        refs: reference points per query (their offsets are predicted separately).
    """

    def __init__(self, dim: int, heads: int, levels: int, points: int, refs: int = 1, dropout: float = 0.0) -> None:
        super().__init__()
        self.heads, self.levels, self.points, self.refs = heads, levels, points, refs
        self.offsets = nn.Linear(dim, heads * levels * refs * points * 2)
        self.weights = nn.Linear(dim, heads * levels * refs * points)
        self.value = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)
        self.dropout = nn.Dropout(dropout)
        self._reset()

    def _reset(self) -> None:
        nn.init.zeros_(self.offsets.weight)
        # Initial offsets point in evenly spread directions, growing with the point index (Deformable DETR).
        angles = torch.arange(self.heads) * (2 * torch.pi / self.heads)
        grid = torch.stack([angles.cos(), angles.sin()], -1)
        grid = grid / grid.abs().max(-1, keepdim=True).values
        grid = grid[:, None, None, None, :].repeat(1, self.levels, self.refs, self.points, 1)
        grid = grid * torch.arange(1, self.points + 1)[None, None, None, :, None]
        with torch.no_grad():
            self.offsets.bias.copy_(grid.reshape(-1) * 0.5)
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)
        nn.init.xavier_uniform_(self.value.weight)
        nn.init.zeros_(self.value.bias)
        nn.init.xavier_uniform_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(
        self,
        query: Tensor,
        values: list[Tensor],
        reference: Tensor,
        offset_scale: Tensor,
        ref_mask: Tensor | None = None,
    ) -> Tensor:
        """Attend.

        Args:
            query: `(B, Q, D)`.
            values: per level `(B, D, H_l, W_l)` feature maps.
            reference: `(B, Q, R, 2)` reference points, normalised `[0, 1]`.
            offset_scale: `(L, 2)` size of one offset unit per level, normalised (e.g. one feature cell).
            ref_mask: `(B, Q, R)` valid reference points (invalid ones get no weight).

        Returns:
            `(B, Q, D)` (before the residual connection).
        """
        b, q, _ = query.shape
        h, lv, r, p = self.heads, self.levels, self.refs, self.points
        vals = [
            self.value(v.flatten(2).transpose(1, 2)).transpose(1, 2).reshape(b, h, -1, *v.shape[-2:]) for v in values
        ]
        offsets = self.offsets(query).view(b, q, h, lv, r, p, 2)
        logits = self.weights(query).view(b, q, h, lv, r, p)
        if ref_mask is not None:
            logits = logits.masked_fill(~ref_mask[:, :, None, None, :, None], float("-inf"))
        weights = torch.softmax(logits.reshape(b, q, h, -1), -1).view(b, q, h, lv, r, p)
        weights = torch.nan_to_num(weights)  # a query with no valid reference point attends to nothing
        locations = reference[:, :, None, None, :, None, :] + offsets * offset_scale[None, None, None, :, None, None]
        out = deformable_sample(vals, locations.reshape(b, q, h, lv, r * p, 2), weights.reshape(b, q, h, lv, r * p))
        return self.dropout(self.out(out))
