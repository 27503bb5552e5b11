"""The encoder interface every backbone implements, and the registry that names them.

A backbone maps a normalised ``(B, 3, H, W)`` image batch to a ``(B, out_dim, H/stride,
W/stride)`` feature map. The model reads ``out_dim`` (D of the VLAD layer) and ``stride`` (the
smallest level a pyramid may hold) from it, the trainer its ``trainable_groups``, and the
frozen-prefix cache its ``prefix_split``. Adding one is one file in this package with one
``@register_backbone("name")`` line (recipe: ``docs/extend/backbone.md``).
"""

from __future__ import annotations

import functools
import importlib
import pkgutil
from collections.abc import Callable
from typing import ClassVar

import torch
from torch import nn

from mrnetvlad.errors import MRNetVLADError

_REGISTRY: dict[str, type[Backbone]] = {}

#: oneDNN's convolution with a fused ReLU (the op PyTorch's own CPU compiler emits); None when
#: this torch build has none. Measured on the 2-core AMX CPU: 64-channel 3x3 layer at 320x240,
#: batch 8, bf16: 0.113 s fused vs 0.129 s conv + ReLU (the separate ReLU is a full memory pass);
#: fp32: within 1%. The result is the same to the bit (``tests/test_backbones.py``).
_CONV_RELU = getattr(getattr(torch.ops, "mkldnn", None), "_convolution_pointwise", None)


@functools.cache
def onednn_computes(dtype: torch.dtype) -> bool:
    """Whether oneDNN's CPU convolutions take ``dtype`` here (asked once per dtype: it is the CPU's). Its bf16 kernels need AVX512-BW/VL/DQ
    or AVX-NE-CONVERT (an AVX2-only CPU, e.g. AMD Zen 1-3, has neither: the fused op raises, while
    ``F.conv2d`` falls back to ATen's slower reference kernels)."""
    if dtype == torch.float32:
        return True
    checks = {torch.bfloat16: "_is_mkldnn_bf16_supported", torch.float16: "_is_mkldnn_fp16_supported"}
    check = getattr(getattr(torch.ops, "mkldnn", None), checks.get(dtype, ""), None)
    return bool(check is not None and check())


def can_fuse(x: torch.Tensor) -> bool:
    """Whether :func:`fused_forward` applies: eager inference on a CPU tensor with oneDNN present
    and computing the autocast dtype (never while tracing or exporting: ONNX has no such op, the
    plain layers export)."""
    return (_CONV_RELU is not None and x.device.type == "cpu" and not torch.is_grad_enabled()
            and torch.backends.mkldnn.is_available() and not torch.jit.is_tracing()
            and not torch.onnx.is_in_onnx_export() and not torch.compiler.is_compiling()
            and onednn_computes(_autocast_dtype(x) or torch.float32))


def _is_pool_2x2(m: nn.Module) -> bool:
    """A plain 2x2 / stride-2 max pooling (VGG's), which :func:`max_pool_2x2` computes."""
    def pair(v):
        return tuple(v) if isinstance(v, (tuple, list)) else (v, v)

    return (isinstance(m, nn.MaxPool2d) and pair(m.kernel_size) == (2, 2) and pair(m.stride) == (2, 2)
            and pair(m.padding) == (0, 0) and pair(m.dilation) == (1, 1) and not m.ceil_mode
            and not m.return_indices)


def max_pool_2x2(x: torch.Tensor) -> torch.Tensor:
    """``F.max_pool2d(x, 2, 2)`` (odd sizes floored) as two elementwise maxima over the NHWC
    layout; the same values to the bit, NaN propagated, output channels-last. Measured on the
    2-core AMX CPU, batch 8 at 320x240, VGG-16's four pools: bf16 86 ms with ``max_pool2d`` on
    channels-last input against 26 ms (the first pool 63.5 vs 14.2 ms); fp32 112 vs 99 ms."""
    b, c, h, w = x.shape
    v = x[:, :, : h - h % 2, : w - w % 2].permute(0, 2, 3, 1).reshape(b, h // 2, 2, w // 2, 2, c)
    rows = torch.maximum(v[:, :, 0], v[:, :, 1])  # (b, h/2, w/2, 2, c)
    return torch.maximum(rows[:, :, :, 0], rows[:, :, :, 1]).permute(0, 3, 1, 2)


def _autocast_dtype(x: torch.Tensor) -> torch.dtype | None:
    kind = x.device.type
    return torch.get_autocast_dtype(kind) if torch.is_autocast_enabled(kind) else None


def plain_forward(features: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``features(x)``; under autocast the first layer, a convolution of the image itself, runs
    in fp32 (see :func:`fused_forward`)."""
    if _autocast_dtype(x) is None or not isinstance(features[0], nn.Conv2d):
        return features(x)
    with torch.autocast(x.device.type, enabled=False):
        x = features[0](x.float())
    return features[1:](x)


def _split_first_conv(x: torch.Tensor, w: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Input and kernel of one ``dtype`` conv equal to the fp32 conv ``w * x`` up to the
    ``lo * lo`` term (~2^-16 relative): ``[x_hi, x_lo, x_hi]`` and ``[w_hi, w_hi, w_lo]``
    stacked along the input channels."""
    x = x.float()
    x_hi = x.to(dtype)
    w_hi = w.to(dtype)
    x3 = torch.cat([x_hi, (x - x_hi.float()).to(dtype), x_hi], 1)
    w3 = torch.cat([w_hi, w_hi, (w - w_hi.float()).to(dtype)], 1)
    return x3, w3.contiguous(memory_format=torch.channels_last)


def fused_forward(features: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``features(x)`` with every ``Conv2d`` directly followed by a ``ReLU`` run as one fused
    oneDNN call, in the autocast dtype when autocast is on (as autocast would run the conv), and
    VGG's 2x2 max pooling as :func:`max_pool_2x2`.

    Under autocast the first layer, a convolution of the image itself, keeps fp32 accuracy: the
    image and the kernels are each split into a bf16 value and its bf16 remainder, and one conv
    of 3x the input channels, ``[hi, lo, hi] * [w_hi, w_hi, w_lo]``, sums the three products that
    matter (:func:`_split_first_conv`). Rounding the normalised image and the 3-channel kernels
    to bf16 was more than half of bf16's error (ImageNet VGG-16, Corridor at 320x240: conv5_3
    0.48% -> 0.26% from fp32; BR descriptors 1.50% -> 0.64%, the two changed top-1 matches ->
    one, of a 7e-6 margin); the wider conv costs nothing measurable (0.288 vs 0.291 s for 8
    images; the first layer in plain fp32 instead: 0.339 s)."""
    dtype = _autocast_dtype(x)
    mods = list(features)
    i = 0
    while i < len(mods):
        m = mods[i]
        fuse = (isinstance(m, nn.Conv2d) and i + 1 < len(mods) and isinstance(mods[i + 1], nn.ReLU)
                and m.padding_mode == "zeros" and not isinstance(m.padding, str))
        if _is_pool_2x2(m):
            x = max_pool_2x2(x)
            i += 1
            continue
        if not fuse:
            x = m(x)
            i += 1
            continue
        w, b = m.weight, m.bias
        if dtype is not None and i == 0 and m.groups == 1:
            x, w = _split_first_conv(x, w, dtype)
        elif dtype is not None:
            x, w = x.to(dtype), w.to(dtype)
        if dtype is not None:
            b = None if b is None else b.to(dtype)
        x = _CONV_RELU(x.contiguous(memory_format=torch.channels_last), w, b, list(m.padding), list(m.stride),
                       list(m.dilation), m.groups, "relu", [], "")
        i += 2
    return x


class Backbone(nn.Module):
    """Base class: subclasses fill ``features`` (an ``nn.Sequential``) and the class facts.

    Class attributes (checked when a subclass is registered):
        out_dim: channels of the output map (D).
        stride: total downsampling of the output map (a level needs >= stride px per side).
        trainable_groups: setting name -> names of ``features`` children that train; must
            include ``"none"`` and ``"all"``.
        default_trainable: the setting used when the configuration names none.
        prefix_split: index into ``features`` where the frozen prefix ends (``features[:split]``
            is cached by ``cache_frozen_prefix`` when nothing before it trains).
        weights_file / weights_url: torchvision's ImageNet weights (torch hub cache name, URL).
    """

    name: ClassVar[str] = ""
    out_dim: ClassVar[int]
    stride: ClassVar[int]
    trainable_groups: ClassVar[dict[str, tuple[str, ...]]]
    default_trainable: ClassVar[str]
    prefix_split: ClassVar[int]
    weights_file: ClassVar[str | None] = None
    weights_url: ClassVar[str | None] = None

    features: nn.Sequential

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = fused_forward(self.features, x) if can_fuse(x) else plain_forward(self.features, x)
        if out.dim() != 4 or out.shape[1] != self.out_dim:
            raise MRNetVLADError(
                f"backbone {self.name}: returned shape {tuple(out.shape)}, expected (B, {self.out_dim}, h, w)"
            )
        if not is_shipped(type(self)) and not torch.isfinite(out).all():
            # one's own backbone's NaN reached k-means (a faiss traceback) or the descriptors (silently)
            raise MRNetVLADError(f"backbone {self.name}: returned NaN or inf values")
        return out

    def prefix(self, x: torch.Tensor) -> torch.Tensor:
        """``features[:prefix_split]``: the part a frozen-prefix cache stores."""
        return self.features[: self.prefix_split](x)

    def suffix(self, x: torch.Tensor) -> torch.Tensor:
        """``features[prefix_split:]``: the rest, run on cached prefix maps."""
        return self.features[self.prefix_split :](x)

    # -- training ---------------------------------------------------------------------------
    def set_trainable(self, setting: str | None) -> None:
        """Freeze every parameter except those of the groups named by ``setting``."""
        setting = setting or self.default_trainable
        if setting not in self.trainable_groups:
            raise MRNetVLADError(
                f"trainable: unknown setting {setting!r} for backbone {self.name}, expected one of "
                f"{sorted(self.trainable_groups)}"
            )
        names = set(self.trainable_groups[setting])
        for child, module in self.features.named_children():
            for p in module.parameters():
                p.requires_grad_(child in names)

    def first_trainable_index(self) -> int | None:
        """Index in ``features`` of the first child with trainable parameters (None if frozen)."""
        for idx, module in enumerate(self.features):
            if any(p.requires_grad for p in module.parameters()):
                return idx
        return None

    # -- weights ----------------------------------------------------------------------------
    @classmethod
    def source_key(cls, key: str) -> str:
        """The name of our ``features`` parameter ``key`` in a torchvision state dict."""
        return f"features.{key}"

    def load_features_state_dict(self, state: dict[str, torch.Tensor], source: str) -> None:
        """Load torchvision-named tensors (extra keys, e.g. a classifier, are ignored)."""
        wanted = self.features.state_dict()
        picked = {}
        for key, have in wanted.items():
            full = self.source_key(key)
            if full not in state:
                if key.endswith("num_batches_tracked"):
                    picked[key] = have
                    continue
                raise MRNetVLADError(f"{source}: missing weight '{full}' of the {self.name} backbone")
            tensor = state[full]
            if tuple(tensor.shape) != tuple(have.shape):
                raise MRNetVLADError(f"{source}: '{full}' has shape {tuple(tensor.shape)}, expected {tuple(have.shape)}")
            if tensor.is_floating_point() and not torch.isfinite(tensor).all():
                raise MRNetVLADError(f"{source}: '{full}' contains NaN or inf")
            picked[key] = tensor.to(have.dtype)
        self.features.load_state_dict(picked)

    def finish(self) -> None:
        """Store the weights channels-last, the layout the model feeds them.

        Each conv call would otherwise reorder its NCHW kernel into its input's layout (59 MB per
        pass over VGG-16, paid once per pyramid level); ``load_state_dict`` keeps the layout. The
        declared groups and split are checked against ``features`` here (a group naming no layer
        trained nothing, silently).
        """
        layers = {name for name, _ in self.features.named_children()}
        for group, names in self.trainable_groups.items():
            missing = [n for n in names if n not in layers]
            if missing:
                raise TypeError(f"backbone {self.name}: trainable group {group!r} names {missing[0]!r}, which is not "
                                f"a layer of features ({', '.join(sorted(layers))})")
        if not 0 <= int(self.prefix_split) <= len(self.features):
            raise TypeError(f"backbone {self.name}: prefix_split {self.prefix_split} is past its {len(self.features)} "
                            "layers")
        self.to(memory_format=torch.channels_last)


def is_shipped(cls: type) -> bool:
    """Whether a backbone class is one of this package's (not one's own, registered from outside)."""
    return cls.__module__.startswith(f"{__package__}.")


def _check_class(cls: type[Backbone]) -> None:
    for attr in ("out_dim", "stride", "trainable_groups", "default_trainable", "prefix_split"):
        if not hasattr(cls, attr):
            raise TypeError(f"backbone {cls.__name__}: class attribute {attr!r} is missing")
    if not {"none", "all", cls.default_trainable} <= set(cls.trainable_groups):
        raise TypeError(f"backbone {cls.__name__}: trainable_groups needs 'none', 'all' and its default_trainable")
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in (cls.out_dim, cls.stride)):
        raise TypeError(f"backbone {cls.__name__}: out_dim and stride must be positive integers")


def register_backbone(name: str) -> Callable[[type[Backbone]], type[Backbone]]:
    """Class decorator: make a :class:`Backbone` subclass available as ``--backbone name``."""

    def wrap(cls: type[Backbone]) -> type[Backbone]:
        if not (isinstance(cls, type) and issubclass(cls, Backbone)):
            raise TypeError(f"register_backbone({name!r}): {cls!r} is not a Backbone subclass")
        _check_class(cls)
        if not is_shipped(cls):  # the shipped ones first: their names are taken
            _load_package_modules()
        have = _REGISTRY.get(name)
        if have is not None and (have.__module__, have.__qualname__) != (cls.__module__, cls.__qualname__):
            # replaced silently, with the same fingerprint: a checkpoint of one described with the other
            raise TypeError(f"register_backbone({name!r}): the name is {have.__module__}.{have.__qualname__}'s; "
                            "give this backbone another name")
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return wrap


def _load_package_modules() -> None:
    # One file per backbone: importing this package's modules runs their registration lines.
    package = importlib.import_module(__package__)
    for info in pkgutil.iter_modules(package.__path__):
        if info.name != "base":
            importlib.import_module(f"{__package__}.{info.name}")


def backbone_names() -> list[str]:
    """Every registered backbone name (the built-in ones are found in this package)."""
    _load_package_modules()
    return sorted(_REGISTRY)


def backbone_class(name: str) -> type[Backbone]:
    """The class registered as ``name``; an error listing the choices otherwise."""
    if name not in _REGISTRY:
        _load_package_modules()
    if name not in _REGISTRY:
        raise MRNetVLADError(f"backbone: unknown {name!r}, expected one of {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name]


def build_backbone(name: str) -> Backbone:
    """A freshly initialised (untrained) backbone."""
    return backbone_class(name)()
