"""Input normalisation, recorded with the weights it belongs to.

torchvision's VGG-16 expects RGB in [0, 1] normalised by the ImageNet mean/std; the Keras/Oxford
(Caffe) VGG-16 expects BGR in [0, 255] minus the BGR mean. The model keeps this as a setting of
the weights (stored in checkpoints) and applies it as its first operation.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from mrnetvlad.errors import MRNetVLADError


@dataclass
class PreprocessingConfig:
    """How an RGB image in [0, 1] becomes the encoder's input: ``(x[order] * scale - mean) / std``."""

    channel_order: str = "RGB"
    scale: float = 1.0
    mean: list[float] = field(default_factory=lambda: [0.485, 0.456, 0.406])
    std: list[float] = field(default_factory=lambda: [0.229, 0.224, 0.225])

    def validate(self) -> None:
        if self.channel_order not in ("RGB", "BGR"):
            raise MRNetVLADError(f"preprocessing.channel_order: expected RGB or BGR, got {self.channel_order!r}")
        if len(self.mean) != 3 or len(self.std) != 3 or any(s <= 0 for s in self.std):
            raise MRNetVLADError("preprocessing: mean and std need 3 values each, std > 0")
        # a scale of 0 or NaN made every input NaN, and every image the same descriptor
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise MRNetVLADError(f"preprocessing.scale: expected a finite number > 0, got {self.scale}")
        if not all(math.isfinite(v) for v in (*self.mean, *self.std)):
            raise MRNetVLADError(f"preprocessing: mean and std must be finite, got {self.mean} and {self.std}")

    def to_dict(self) -> dict:
        return asdict(self)


TORCHVISION = PreprocessingConfig()
# Keras' `preprocess_input(mode="caffe")`: RGB->BGR, 0..255, minus the BGR ImageNet mean.
CAFFE = PreprocessingConfig(
    channel_order="BGR", scale=255.0, mean=[103.939, 116.779, 123.68], std=[1.0, 1.0, 1.0]
)


class Normalize(nn.Module):
    """Applies a :class:`PreprocessingConfig` to (B, 3, H, W) RGB tensors in [0, 1]."""

    def __init__(self, conf: PreprocessingConfig) -> None:
        super().__init__()
        conf.validate()
        self.conf = conf
        scale = torch.tensor(conf.scale, dtype=torch.float32)
        self.register_buffer("mean", torch.tensor(conf.mean, dtype=torch.float32).view(1, 3, 1, 1) / scale, persistent=False)
        self.register_buffer("inv_std", scale / torch.tensor(conf.std, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.flip = conf.channel_order == "BGR"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.flip:
            x = x.flip(1)
        return (x - self.mean) * self.inv_std
