"""VGG-16 cut at conv5_3, with torchvision's module indices (the paper's encoder).

``features`` is an ``nn.Sequential`` whose indices match torchvision's ``vgg16().features``
(conv1_1 at 0, conv5_3 at 28), so a torchvision state dict (``features.N.weight``) loads
unchanged. Like NetVLAD, the encoder stops *at* conv5_3, before its ReLU and the last max-pool:
D = 512 channels, stride 16.
"""

from __future__ import annotations

from torch import nn

from mrnetvlad.models.backbones.base import Backbone, register_backbone

# Channels per conv layer, in order; "M" marks a 2x2 max-pool.
VGG16_LAYOUT: list = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512]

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


def _convs(*prefixes: str) -> tuple[str, ...]:
    return tuple(str(CONV_INDICES[n]) for n in CONV_NAMES if n.startswith(prefixes))


@register_backbone("vgg16")
class VGG16(Backbone):
    """VGG-16 ``features[:29]``: conv1_1 ... conv5_3 (no final ReLU or pool)."""

    out_dim = 512
    stride = 16  # four 2x2/stride-2 max-pools before conv5_3: the map is floor(size / 16)
    # The paper fine-tunes conv4 and conv5 ("vgg16-12" in its code: the features after index
    # 16 train); the NetVLAD reference trains conv5 only.
    trainable_groups = {
        "none": (),
        "conv5": _convs("conv5"),
        "conv4+conv5": _convs("conv4", "conv5"),
        "all": _convs("conv"),
    }
    default_trainable = "conv4+conv5"
    prefix_split = CONV_INDICES["conv5_1"]  # 24: features[:24] ends with pool4
    weights_file = "vgg16-397923af.pth"
    weights_url = "https://download.pytorch.org/models/vgg16-397923af.pth"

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
        self.finish()
