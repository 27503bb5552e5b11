"""ResNet trunks with torchvision's parameter names, and ResNet-50 cut at ``layer3``.

``layer3`` (1024 channels, stride 16) is the output the NetVLAD literature aggregates on
ResNet-50 (as the Deep Visual Geo-localization Benchmark does); the same trunk, whole, is what
AP-GeM pools (``baselines/gem.py``). A torchvision ``resnet50-*.pth`` state dict loads unchanged
(``conv1.weight``, ``layer3.5.bn3.running_var``, ...; ``layer4`` and ``fc`` are ignored).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence

import torch
from torch import nn

from mrnetvlad.models.backbones.base import Backbone, register_backbone


class Bottleneck(nn.Module):
    """ResNet bottleneck block (1x1, 3x3 with the stride, 1x1), torchvision's parameter names."""

    expansion = 4

    def __init__(self, in_ch: int, width: int, stride: int) -> None:
        super().__init__()
        out_ch = width * self.expansion
        self.conv1 = nn.Conv2d(in_ch, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out_ch, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), nn.BatchNorm2d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        return self.relu(self.bn3(self.conv3(y)) + identity)


def resnet_stages(blocks: Sequence[int], num_layers: int = 4) -> OrderedDict[str, nn.Module]:
    """``conv1, bn1, relu, maxpool, layer1 .. layer{num_layers}`` of a bottleneck ResNet."""
    stages: OrderedDict[str, nn.Module] = OrderedDict(
        conv1=nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False),
        bn1=nn.BatchNorm2d(64),
        relu=nn.ReLU(inplace=True),
        maxpool=nn.MaxPool2d(3, stride=2, padding=1),
    )
    in_ch = 64
    for i, (n, width) in enumerate(zip(blocks[:num_layers], (64, 128, 256, 512), strict=False)):
        layer = []
        for j in range(n):
            layer.append(Bottleneck(in_ch, width, stride=2 if (j == 0 and i > 0) else 1))
            in_ch = width * Bottleneck.expansion
        stages[f"layer{i + 1}"] = nn.Sequential(*layer)
    return stages


class ResNetTrunk(nn.Module):
    """A whole ResNet trunk (no pooling / FC), parameters named as torchvision names them:
    ``(B, 3, H, W)`` -> ``(B, 2048, H/32, W/32)``. ``blocks=(3, 4, 23, 3)`` is ResNet-101."""

    def __init__(self, blocks: Sequence[int] = (3, 4, 23, 3)) -> None:
        super().__init__()
        for name, module in resnet_stages(blocks).items():
            self.add_module(name, module)
        self.out_dim = 512 * Bottleneck.expansion

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for module in self.children():
            x = module(x)
        return x


RESNET50_BLOCKS = (3, 4, 6, 3)


@register_backbone("resnet50")
class ResNet50(Backbone):
    """ResNet-50 to ``layer3``: D = 1024, stride 16 (torchvision layout)."""

    out_dim = 1024
    stride = 16
    trainable_groups = {
        "none": (),
        "layer3": ("layer3",),
        "layer2+layer3": ("layer2", "layer3"),
        "all": ("conv1", "bn1", "layer1", "layer2", "layer3"),
    }
    default_trainable = "layer3"
    prefix_split = 6  # conv1, bn1, relu, maxpool, layer1, layer2 | layer3
    weights_file = "resnet50-0676ba61.pth"
    weights_url = "https://download.pytorch.org/models/resnet50-0676ba61.pth"

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(resnet_stages(RESNET50_BLOCKS, num_layers=3))
        self.finish()

    @classmethod
    def source_key(cls, key: str) -> str:
        return key  # torchvision names the stages at the top level: conv1.weight, layer3.0...
