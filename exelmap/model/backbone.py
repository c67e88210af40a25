"""Image backbone + FPN: multi-level camera features for the spatial cross-attention.

`resnet50` is torchvision's ResNet-50 with stage 1 (stem and layer1) frozen and every BatchNorm frozen (eval mode,
no gradient), as LaneSegNet; an FPN maps C3–C5 to `fpn_channels` and one extra stride-2 conv on the top output
adds a fourth level. Pretrained weights are a torchvision ResNet-50 state dict loaded from a user-given path;
nothing is downloaded. `tiny` is a small 3-stage conv net with the same interface (C3–C4, 2 levels), for tests and
the demo. With `fpn_start_level` 2 the FPN also takes the stride-4 stage C2 (ResNet's layer1, tiny's first
stage) as its finest level, as mmdetection's `start_level=0` does.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import torch
import torchvision
from torch import Tensor, nn
from torchvision.ops import FeaturePyramidNetwork
from torchvision.ops.feature_pyramid_network import ExtraFPNBlock

from exelmap.errors import UsageError, first_line
from exelmap.model.config import ModelConfig


class _ExtraConv(ExtraFPNBlock):
    """One more FPN level: a stride-2 3 × 3 conv on the top FPN output."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, stride=2, padding=1)

    def forward(self, results: list[Tensor], x: list[Tensor], names: list[str]) -> tuple[list[Tensor], list[str]]:
        return [*results, self.conv(results[-1])], [*names, "extra"]


class _TinyNet(nn.Module):
    """Three conv stages at strides 4, 8, 16 (channels 16, 32, 64): C2, C3, C4."""

    channels = (16, 32, 64)

    def __init__(self) -> None:
        super().__init__()

        def stage(cin: int, cout: int, stride: int) -> nn.Sequential:
            return nn.Sequential(
                nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
                nn.BatchNorm2d(cout),
                nn.ReLU(inplace=True),
                nn.Conv2d(cout, cout, 3, padding=1, bias=False),
                nn.BatchNorm2d(cout),
                nn.ReLU(inplace=True),
            )

        self.stem = stage(3, 16, 4)
        self.layer2 = stage(16, 32, 2)
        self.layer3 = stage(32, 64, 2)

    def forward(self, x: Tensor) -> list[Tensor]:
        c2 = self.stem(x)
        c3 = self.layer2(c2)
        return [c2, c3, self.layer3(c3)]


class Backbone(nn.Module):
    """Camera images `(B·N, 3, H, W)` → `fpn_levels` feature maps `(B·N, C, H_l, W_l)`, finest first."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.kind = config.backbone
        if config.backbone == "tiny":
            self.body: nn.Module = _TinyNet()
            in_channels = list(_TinyNet.channels)  # C2, C3, C4
        else:
            net = getattr(torchvision.models, config.backbone)(weights=None)
            self.body = nn.ModuleDict(
                {
                    name: getattr(net, name)
                    for name in ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4")
                }
            )
            in_channels = [_out_channels(net.layer1)] + [_out_channels(getattr(net, f"layer{i}")) for i in (2, 3, 4)]
            for name in ("conv1", "bn1", "layer1"):  # frozen stage 1
                for p in self.body[name].parameters():
                    p.requires_grad_(False)
        for m in self.body.modules():
            if isinstance(m, nn.BatchNorm2d):
                for p in m.parameters():
                    p.requires_grad_(False)
        self.first = config.fpn_start_level - 2  # index of the first stage the FPN takes (C2 is index 0)
        in_channels = in_channels[self.first :]
        if config.fpn_levels not in (len(in_channels), len(in_channels) + 1):
            raise ValueError(
                f"{config.backbone} from C{config.fpn_start_level} gives {len(in_channels)} or "
                f"{len(in_channels) + 1} FPN levels, not {config.fpn_levels}"
            )
        extra = _ExtraConv(config.fpn_channels) if config.fpn_levels > len(in_channels) else None
        self.fpn = FeaturePyramidNetwork(in_channels, config.fpn_channels, extra_blocks=extra)

    def train(self, mode: bool = True) -> Backbone:
        super().train(mode)
        for m in self.body.modules():  # frozen BatchNorm statistics
            if isinstance(m, nn.BatchNorm2d):
                m.eval()
        return self

    def forward(self, images: Tensor) -> list[Tensor]:
        if self.kind == "tiny":
            feats = self.body(images)
        else:
            b = self.body
            x = b["maxpool"](b["relu"](b["bn1"](b["conv1"](images))))
            c2 = b["layer1"](x)
            c3 = b["layer2"](c2)
            c4 = b["layer3"](c3)
            feats = [c2, c3, c4, b["layer4"](c4)]
        feats = feats[self.first :]
        return list(self.fpn(OrderedDict((str(i), f) for i, f in enumerate(feats))).values())

    def load_resnet_weights(self, path: Path) -> None:
        """Load a torchvision ResNet state dict (e.g. `resnet50-*.pth`) into the backbone; `fc.*` is ignored."""
        if self.kind == "tiny":
            raise UsageError("--backbone-weights: the tiny backbone has no torchvision weights (use a resnet preset)")
        try:
            state = torch.load(Path(path), map_location="cpu", weights_only=True)
        except Exception as e:  # missing, corrupt, or holding more than tensors (refused by weights_only)
            raise UsageError(f"{path}: not a readable torchvision state dict: {first_line(e)[:160]}") from None
        if not isinstance(state, dict):
            raise UsageError(f"{path}: not a torchvision state dict (a {type(state).__name__})")
        try:
            self.body.load_state_dict({k: v for k, v in state.items() if not k.startswith("fc.")}, strict=True)
        except (RuntimeError, TypeError, AttributeError) as e:
            raise UsageError(f"{path}: not a torchvision {self.kind} state dict: {first_line(e)}") from None


def _out_channels(layer: nn.Sequential) -> int:
    block = layer[-1]
    return (block.conv3 if hasattr(block, "conv3") else block.conv2).out_channels
