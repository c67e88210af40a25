"""Stale-map encoder: prior elements → tokens, as SMERF encodes its map, with ExelMap's 30 points and boundary types.

Per prior element, its 30 points (10 left, 10 right, 10 centerline) have x, y normalised to `[0, 2π]` over the field
of view, each coordinate encoded with `F` frequencies `1000^(2⌊i/2⌋/F)`: F/2 sines then F/2 cosines. With the
one-hot left and right boundary types (3 each) that is `30 · 2F + 6` values per element; a Linear maps them to the
model width and a Transformer encoder (with a padding mask) mixes the elements. A learned null token is always
present, so an empty prior is safe (attention never sees only masked keys). No element-order information enters,
so the encoding is permutation-equivariant and its use through cross-attention order-invariant.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from exelmap.model.config import ModelConfig


def sinusoidal(values: Tensor, frequencies: int) -> Tensor:
    """`(..., frequencies)` encoding of `(...)` values: sin(v / f_k) for k < F/2, then cos(v / f_k)."""
    k = torch.arange(frequencies // 2, device=values.device, dtype=values.dtype)
    scale = 1000.0 ** (2 * k / frequencies)
    arg = values[..., None] / scale
    return torch.cat([arg.sin(), arg.cos()], -1)


class PriorEncoder(nn.Module):
    """`(B, M, 3, P, 3)` prior polylines + `(B, M, 2)` boundary types + `(B, M)` mask → `(B, M + 1, D)` tokens."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        per_point = 2 * config.prior_frequencies
        self.input = nn.Linear(3 * config.num_points * per_point + 2 * config.num_boundary_types, config.dim)
        layer = nn.TransformerEncoderLayer(
            config.dim, config.prior_heads, config.ffn_dim, config.dropout, batch_first=True, norm_first=True
        )
        self.encoder = nn.TransformerEncoder(layer, config.prior_layers, enable_nested_tensor=False)
        self.null = nn.Parameter(torch.randn(1, 1, config.dim) * 0.02)

    def forward(self, points: Tensor, types: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """Encode.

        Args:
            points: `(B, M, 3, P, 3)` ego-frame polylines (centerline, left, right), metres.
            types: `(B, M, 2)` int left / right boundary types.
            mask: `(B, M)` bool, true for real elements.

        Returns:
            `(B, M + 1, D)` tokens (null token first) and `(B, M + 1)` validity.
        """
        cfg = self.config
        b = mask.shape[0]
        ordered = torch.cat([points[:, :, 1], points[:, :, 2], points[:, :, 0]], dim=2)  # 10 left, 10 right, 10 centre
        x = (ordered[..., 0] + cfg.fov_x) / (2 * cfg.fov_x) * 2 * math.pi
        y = (ordered[..., 1] + cfg.fov_y) / (2 * cfg.fov_y) * 2 * math.pi
        enc = torch.cat([sinusoidal(x, cfg.prior_frequencies), sinusoidal(y, cfg.prior_frequencies)], -1)
        # Types were range-checked when read (`exelmap.data.predictions`); one_hot refuses any other value.
        one_hot = nn.functional.one_hot(types.long(), cfg.num_boundary_types)
        feats = torch.cat([enc.flatten(2), one_hot.flatten(2).to(enc.dtype)], -1)
        tokens = torch.cat([self.null.expand(b, 1, -1), self.input(feats)], 1)
        valid = torch.cat([mask.new_ones(b, 1), mask], 1)
        return self.encoder(tokens, src_key_padding_mask=~valid), valid
