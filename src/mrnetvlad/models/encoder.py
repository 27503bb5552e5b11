"""VGG-16 encoder cut at conv5_3, with torchvision's module indices.

``VGG16Encoder.features`` is an ``nn.Sequential`` whose indices match torchvision's
``vgg16().features`` (conv1_1 at 0, conv5_3 at 28), so a torchvision state dict
(``features.N.weight``) loads unchanged. Like NetVLAD, the encoder stops *at* conv5_3, before
its ReLU and the last max-pool: the output has D = 512 channels and stride 16.
"""

from __future__ import annotations

import torch
from torch import nn

from mrnetvlad.errors import MRNetVLADError

# (block, conv) per conv layer, in order; "M" marks a 2x2 max-pool.
VGG16_LAYOUT: list = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512]
ENCODER_DIM = 512

# Index in torchvision's vgg16().features of each conv layer, named as in the paper.
CONV_INDICES: dict[str, int] = {}
_idx, _block, _conv = 0, 1, 1
for _item in VGG16_LAYOUT:
    if _item == "M":
        _idx += 1
        _block, _conv = _block + 1, 1
    else:
        CONV_INDICES[f"conv{_block}_{_conv}"] = _idx
        _idx += 2  # conv + ReLU
        _conv += 1
CONV_NAMES = list(CONV_INDICES)
# conv5_3 at index 28; its ReLU (29) and the final pool (30) are not part of the encoder.
LAST_INDEX = CONV_INDICES["conv5_3"]

# Which conv layers train for each setting. The paper fine-tunes conv4 and conv5 (13 - 6 = 7
# conv layers, "vgg16-12" in its code: the features after index 16 train); the NetVLAD
# reference trains conv5 only.
TRAINABLE_PRESETS = {
    "none": [],
    "conv5": [n for n in CONV_NAMES if n.startswith("conv5")],
    "conv4+conv5": [n for n in CONV_NAMES if n.startswith(("conv4", "conv5"))],
    "all": list(CONV_NAMES),
}


class VGG16Encoder(nn.Module):
    """VGG-16 ``features[:29]``: conv1_1 … conv5_3 (no final ReLU or pool)."""

    def __init__(self) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_ch = 3
        for item in VGG16_LAYOUT:
            if item == "M":
                layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
            else:
                layers += [nn.Conv2d(in_ch, item, kernel_size=3, padding=1), nn.ReLU(inplace=True)]
                in_ch = item
        self.features = nn.Sequential(*layers[: LAST_INDEX + 1])
        # the model runs the convs on channels-last input (MRNetVLADModel._encode); kernels in
        # the same layout spare each conv call a reordered copy of its weights (59 MB per pass
        # over the encoder, paid once per pyramid level: ~3% of a 320x240 L=10 extraction).
        # load_state_dict copies values into these tensors and keeps the layout.
        self.to(memory_format=torch.channels_last)

    @property
    def out_dim(self) -> int:
        return ENCODER_DIM

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)

    def set_trainable(self, setting: str) -> None:
        """Freeze every conv layer except those named by ``setting`` (see TRAINABLE_PRESETS)."""
        if setting not in TRAINABLE_PRESETS:
            raise MRNetVLADError(
                f"trainable: unknown setting {setting!r}, expected one of {sorted(TRAINABLE_PRESETS)}"
            )
        train_idx = {CONV_INDICES[n] for n in TRAINABLE_PRESETS[setting]}
        for idx, module in enumerate(self.features):
            for p in module.parameters():
                p.requires_grad_(idx in train_idx)

    def first_trainable_index(self) -> int | None:
        """Index of the first layer with trainable parameters (None if all frozen)."""
        for idx, module in enumerate(self.features):
            if any(p.requires_grad for p in module.parameters()):
                return idx
        return None

    def load_features_state_dict(self, state: dict[str, torch.Tensor], source: str) -> None:
        """Load ``features.N.weight/bias`` (torchvision indices); extra classifier keys ignored."""
        wanted = self.features.state_dict()
        picked = {}
        for key in wanted:
            full = f"features.{key}"
            if full not in state:
                raise MRNetVLADError(f"{source}: missing weight '{full}' of VGG-16 conv layers")
            tensor = state[full]
            if tuple(tensor.shape) != tuple(wanted[key].shape):
                raise MRNetVLADError(
                    f"{source}: '{full}' has shape {tuple(tensor.shape)}, expected {tuple(wanted[key].shape)}"
                )
            if not torch.isfinite(tensor).all():
                raise MRNetVLADError(f"{source}: '{full}' contains NaN or inf")
            picked[key] = tensor.float()
        self.features.load_state_dict(picked)
