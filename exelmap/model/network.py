"""The ExelMap network (the paper's Fig. 2): camera BEV encoder + stale-map encoder + map decoder + change heads.

    images ─ Backbone+FPN ─┐
    K, ego_SE3_cam ────────┼─ BEVEncoder (spatial cross-attn → prior cross-attn) ─ MapDecoder (lane attn →
    prior ─ PriorEncoder ──┘                                                        prior cross-attn) ─ heads

With `edge_refine_points`, an `EdgeRefiner` then moves the last layer's detected boundaries onto the paint that the
pixels show (`exelmap.model.refine`).

`build_model(config)` is the one builder; `save_model` / `load_model` write and read checkpoints of weights and
config only (loaded with `torch.load(weights_only=True)`: nothing is unpickled).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from exelmap import __version__
from exelmap.data.change import DETECTED
from exelmap.data.outputs import temporary_path
from exelmap.data.predictions import FrameElements
from exelmap.errors import UsageError, first_line
from exelmap.model.backbone import Backbone
from exelmap.model.bev_encoder import BEVEncoder
from exelmap.model.config import ModelConfig
from exelmap.model.decoder import MapDecoder
from exelmap.model.prior_encoder import PriorEncoder
from exelmap.model.refine import EdgeRefiner


@dataclass
class ModelInputs:
    """A batch of B frames with N cameras and up to M prior elements.

    Args:
        images: `(B, N, 3, H, W)` normalised images at the config's `image_size`.
        K: `(B, N, 3, 3)` intrinsics for those image sizes.
        ego_SE3_cam: `(B, N, 4, 4)` camera poses in the ego frame.
        cam_mask: `(B, N)` bool, cameras present.
        prior_points: `(B, M, 3, P, 3)` stale-map elements (centerline, left, right), ego frame, metres.
        prior_types: `(B, M, 2)` long left / right boundary types.
        prior_mask: `(B, M)` bool, real prior elements.
        prior_kind: `(B, M)` long element class (0 lane, 1 ped_crossing); the stale-map encoding does not use it
            (ExelMap's tokens are points and boundary types), only the query selection of `selected_queries`.
    """

    images: Tensor
    K: Tensor
    ego_SE3_cam: Tensor
    cam_mask: Tensor
    prior_points: Tensor
    prior_types: Tensor
    prior_mask: Tensor
    prior_kind: Tensor

    def to(self, device: torch.device | str) -> ModelInputs:
        return ModelInputs(**{k: v.to(device) for k, v in self.__dict__.items()})


class ExelMap(nn.Module):
    """See module docstring; `forward` returns one output dict per decoder layer (the last is the prediction)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        self.backbone = Backbone(config) if config.images else None
        self.bev_encoder = BEVEncoder(config)
        self.prior_encoder = PriorEncoder(config) if config.prior_mode != "none" else None
        self.decoder = MapDecoder(config)
        self.refiner = EdgeRefiner(config) if config.edge_refine_points else None
        self.perspective = None
        if config.w_perspective:  # the finest FPN level → class logits at half its stride (training only)
            self.perspective = nn.Sequential(
                nn.Conv2d(config.dim, config.dim, 3, padding=1),
                nn.ReLU(inplace=True),
                nn.ConvTranspose2d(config.dim, config.num_classes, 2, stride=2),
            )

    def forward(self, inputs: ModelInputs) -> list[dict[str, Tensor]]:
        feats = self.backbone(inputs.images.flatten(0, 1)) if self.backbone is not None else None
        prior = None
        if self.prior_encoder is not None:
            prior = self.prior_encoder(inputs.prior_points, inputs.prior_types, inputs.prior_mask)
        bev_prior = prior if self.config.prior_mode == "cross_attention" else None
        bev = self.bev_encoder(feats, inputs.K, inputs.ego_SE3_cam, inputs.cam_mask, bev_prior)
        cameras = None
        if self.config.decoder_image_points and feats is not None:
            cameras = (feats, inputs.K, inputs.ego_SE3_cam, inputs.cam_mask)
        outputs = self.decoder(bev, prior, inputs.prior_points, inputs.prior_mask, inputs.prior_kind, cameras)
        if self.refiner is not None:
            outputs[-1] = self.refiner(
                outputs[-1],
                inputs.images,
                inputs.K,
                inputs.ego_SE3_cam,
                inputs.cam_mask,
                inputs.prior_points,
                inputs.prior_mask,
            )
        if self.perspective is not None and self.training and feats is not None:
            logits = self.perspective(feats[0])  # (B·N, C, h, w)
            outputs[0]["perspective"] = logits.view(*inputs.images.shape[:2], *logits.shape[1:])
        return outputs


def build_model(config: ModelConfig, backbone_weights: Path | None = None) -> ExelMap:
    """The network for `config`, with a torchvision ResNet state dict loaded into the backbone if given."""
    model = ExelMap(config)
    if backbone_weights is not None:
        if model.backbone is None:
            raise UsageError("--backbone-weights: the no-image control (images = false) has no backbone")
        model.backbone.load_resnet_weights(backbone_weights)
    return model


def reconfigured(model: ExelMap, config: ModelConfig) -> ExelMap:
    """`model`'s weights in a network built for `config`, on the model's device: for the choices made at prediction
    without retraining (flag thresholds, `edge_refine_passes`). The configs must build the same parameters.

    Raises:
        RuntimeError: `config` builds other parameters than `model`'s.
    """
    out = ExelMap(config)
    out.load_state_dict(model.state_dict())
    return out.to(next(model.parameters()).device).train(model.training)


def full_precision(output: dict[str, Tensor]) -> dict[str, Tensor]:
    """One layer's outputs with every floating tensor in float32 (after bf16 autocast); masks stay bool."""
    return {k: v.float() if v.is_floating_point() else v for k, v in output.items()}


def outputs_to_elements(
    output: dict[str, Tensor], config: ModelConfig, prior_kind: Tensor | None = None, prior_mask: Tensor | None = None
) -> FrameElements:
    """The last layer's outputs → predicted elements of the B frames (the evaluate interchange format).

    Every query is an element: kind = the most likely class, score = its probability, p_change = the
    change heads' probabilities with each change's odds divided by those of its `ModelConfig.flag_threshold`
    (so that the format's flag, ≥ 0.5, falls at that threshold), boundary types = the most likely types. With the
    batch's `prior_kind` and `prior_mask` `(B, M)` (`ModelInputs`), a slot that holds a present prior element
    (`ModelConfig.prior_slots`) keeps that element's kind, and its score is that class's probability: the network
    judges the stale map's elements, it does not class them again (a lane of the stale map never comes out as a
    crossing).
    """
    probs = output["logits"].detach().float().sigmoid()
    thresholds = torch.tensor([config.flag_threshold(c) for c in DETECTED], device=probs.device)
    p_change = (output["change"].detach().float() - torch.logit(thresholds)).sigmoid()
    score, kind = probs.max(-1)
    if config.prior_slots and prior_kind is not None and prior_mask is not None:
        m = min(config.prior_slots, prior_kind.shape[1])
        own = prior_kind[:, :m].to(kind)
        present = prior_mask[:, :m]
        kind[:, :m] = torch.where(present, own, kind[:, :m])
        score[:, :m] = torch.where(present, probs[:, :m].gather(-1, own[..., None])[..., 0], score[:, :m])
    b, q = score.shape
    types = output["types"].detach().argmax(-1)
    return FrameElements(
        frame_offsets=np.arange(b + 1, dtype=np.int64) * q,
        kind=kind.reshape(-1).cpu().numpy().astype(np.int8),
        points=output["points"].detach().float().reshape(b * q, 3, -1, 3).cpu().numpy().astype(np.float64),
        left_type=types[..., 0].reshape(-1).cpu().numpy().astype(np.int8),
        right_type=types[..., 1].reshape(-1).cpu().numpy().astype(np.int8),
        score=score.reshape(-1).cpu().numpy().astype(np.float32),
        p_change=p_change.reshape(b * q, -1).cpu().numpy().astype(np.float32),
        changed_sides=np.zeros(b * q, np.int8),
    )


def save_model(path: Path, model: ExelMap, extra: dict[str, Any] | None = None) -> None:
    """Write weights and config (plain types only) atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    try:
        torch.save(
            {
                "exelmap_version": __version__,
                "config": model.config.to_dict(),
                "model": model.state_dict(),
                **(extra or {}),
            },
            tmp,
        )
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def torch_load_problem(error: Exception) -> str:
    """One line for a failed `torch.load(weights_only=True)`: a pickle payload refused, or an unreadable file."""
    message = str(error)
    detail = message.split("WeightsUnpickler error:", 1)[-1].strip().splitlines() if message else []
    detail_line = (detail[0] if detail else type(error).__name__)[:160]
    if "unsupported global" in message.lower():
        return f"holds more than weights (refused by weights-only loading): {detail_line}"
    return f"not a readable checkpoint: {detail_line}"


def read_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint dict, loaded with `weights_only=True`.

    Raises:
        UsageError: missing, unreadable, or not an exelmap checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{path}: no such checkpoint")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for corrupt, empty or unsafe files
        raise UsageError(f"{path}: {torch_load_problem(e)}") from None
    if (
        not isinstance(checkpoint, dict)
        or not isinstance(checkpoint.get("config"), dict)
        or not isinstance(checkpoint.get("model"), dict)
    ):
        raise UsageError(f"{path}: not an exelmap checkpoint (no model config and weights)")
    return checkpoint


def load_model(path: Path, map_location: str | torch.device = "cpu") -> tuple[ExelMap, dict[str, Any]]:
    """Read a checkpoint with `weights_only=True`; returns the model and the whole checkpoint dict.

    Raises:
        UsageError: a missing, unreadable or unsafe file, an invalid config, or weights that do not fit it.
    """
    checkpoint = read_checkpoint(path)
    try:
        config = ModelConfig.from_dict(checkpoint["config"])
        config.validate()
    except (TypeError, ValueError, KeyError) as e:
        raise UsageError(f"{path}: invalid model config in the checkpoint: {first_line(e)}") from None
    model = ExelMap(config)
    try:
        model.load_state_dict(checkpoint["model"])
    except (RuntimeError, TypeError, KeyError) as e:
        raise UsageError(f"{path}: weights do not match the checkpoint's model config: {first_line(e)}") from None
    if map_location != "cpu":
        model.to(map_location)
    return model, checkpoint
