"""GeM: generalised-mean pooling of CNN features (Radenovic, Tolias, Chum, TPAMI 2018), the
pooling of AP-GeM (Revaud, Almazan, Rezende, de Souza, ICCV 2019).

``GeM(x)_c = (mean_{h,w} max(x_chw, eps)^p)^(1/p)`` per channel, then L2 normalisation; ``p = 3``
and learnable (an ``nn.Parameter``), ``p = 1`` is average pooling and ``p -> inf`` max pooling.
The clamp at ``eps`` also acts as the ReLU that the mrnetvlad encoder (cut at conv5_3, before
its ReLU) leaves out.

In this project the ``gem`` method pools the same VGG-16 conv5_3 features as MR-NetVLAD (the
encoder is given by the caller: any ``nn.Module`` mapping normalised ``(B, 3, H, W)`` tensors to
``(B, D, h, w)``). **AP-GeM's own ResNet-101 weights are not reachable here**, so by default the
row is "GeM pooling of ImageNet VGG-16", not AP-GeM; :func:`load_apgem` builds the real AP-GeM
network (ResNet-101, GeM, learnt whitening FC) when its weights file is given.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mrnetvlad.baselines.base import BaselineMethod, build_config, check_images
from mrnetvlad.errors import MRNetVLADError

APGEM_NOTE = (
    "AP-GeM's own ResNet-101 weights are not reachable here: this is GeM pooling (p=3) of the "
    "given encoder's features (ImageNet VGG-16 conv5_3), not AP-GeM; pass an AP-GeM weights file "
    "to load_apgem() for the real network"
)


class GeM(nn.Module):
    """Generalised-mean pooling over the spatial dimensions, with a learnable exponent ``p``."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6, learn_p: bool = True) -> None:
        super().__init__()
        if not p > 0:
            raise MRNetVLADError(f"gem config: p expected > 0, got {p!r}")
        self.p = nn.Parameter(torch.tensor(float(p)), requires_grad=learn_p)
        self.eps = float(eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, C, H, W)`` -> ``(B, C)``."""
        p = self.p
        return x.clamp(min=self.eps).pow(p).mean(dim=(-2, -1)).pow(1.0 / p)

    def extra_repr(self) -> str:
        return f"p={float(self.p.detach()):.4f}, eps={self.eps}"


class GeMNet(nn.Module):
    """Encoder -> GeM -> L2 (-> whitening FC -> L2): differentiable, so it can be trained."""

    def __init__(self, encoder: nn.Module, pool: GeM, whitening: nn.Linear | None = None) -> None:
        super().__init__()
        self.encoder = encoder
        self.pool = pool
        self.whitening = whitening

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised images ``(B, 3, H, W)`` -> L2-normalised descriptors ``(B, D)``."""
        feats = self.encoder(x)
        if feats.dim() != 4:
            raise MRNetVLADError(
                f"gem: the encoder returned a tensor of shape {tuple(feats.shape)}, expected (B, D, h, w)"
            )
        desc = F.normalize(self.pool(feats), dim=1)
        if self.whitening is not None:
            desc = F.normalize(self.whitening(desc), dim=1)
        return desc


@dataclass
class GeMConfig:
    """Settings of the GeM baseline.

    Attributes:
        p: initial GeM exponent (3 in the paper; learnt in training).
        eps: clamp applied before the power.
        learn_p: whether ``p`` is a trainable parameter.
        feature_dim: channels of the encoder output (512 for VGG-16 conv5_3).
        batch_size: images per forward pass when describing.
        mean, std: input normalisation of RGB in [0, 1] (torchvision ImageNet statistics),
            used unless a ``normalize`` callable is given to :class:`GeMMethod`.
        device: torch device for describing.
    """

    p: float = 3.0
    eps: float = 1e-6
    learn_p: bool = True
    feature_dim: int = 512
    batch_size: int = 16
    mean: list[float] = field(default_factory=lambda: [0.485, 0.456, 0.406])
    std: list[float] = field(default_factory=lambda: [0.229, 0.224, 0.225])
    device: str = "cpu"

    def validate(self) -> None:
        if not float(self.p) > 0:
            raise MRNetVLADError(f"gem config: p expected > 0, got {self.p!r}")
        for name in ("feature_dim", "batch_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise MRNetVLADError(f"gem config: {name} expected a positive integer, got {value!r}")
        if len(self.mean) != 3 or len(self.std) != 3 or any(s <= 0 for s in self.std):
            raise MRNetVLADError("gem config: mean and std need 3 values each, std > 0")


class GeMMethod(BaselineMethod):
    """GeM pooling (p=3, learnable) of an encoder's feature map, L2-normalised.

    Args:
        encoder: ``nn.Module`` mapping normalised ``(B, 3, H, W)`` to ``(B, feature_dim, h, w)``
            (the lead's VGG-16 conv5_3 encoder in the pipeline).
        conf: :class:`GeMConfig` or a dict of overrides.
        normalize: optional callable applied to RGB ``(B, 3, H, W)`` tensors in [0, 1] instead of
            ``(x - mean) / std`` (e.g. the model's own ``Normalize`` for Caffe weights).
        whitening: optional learnt whitening ``nn.Linear`` applied after GeM (AP-GeM).
    """

    name = "gem"
    config_class = GeMConfig

    def __init__(
        self,
        encoder: nn.Module,
        conf: GeMConfig | dict | None = None,
        normalize: Callable[[torch.Tensor], torch.Tensor] | None = None,
        whitening: nn.Linear | None = None,
    ) -> None:
        super().__init__(conf)
        if not isinstance(encoder, nn.Module):
            raise MRNetVLADError(
                f"gem: encoder expected a torch nn.Module, got {type(encoder).__name__}"
            )
        c = self.conf
        if whitening is not None and whitening.in_features != c.feature_dim:
            raise MRNetVLADError(
                f"gem: whitening expects {whitening.in_features} inputs, feature_dim is {c.feature_dim}"
            )
        self.net = GeMNet(encoder, GeM(c.p, c.eps, c.learn_p), whitening)
        self.normalize = normalize
        self.note = APGEM_NOTE

    @property
    def pool(self) -> GeM:
        """The GeM layer (its ``p`` is the learnable exponent)."""
        return self.net.pool

    @property
    def dim(self) -> int:
        if self.net.whitening is not None:
            return int(self.net.whitening.out_features)
        return int(self.conf.feature_dim)

    def preprocess(self, images: Sequence[np.ndarray]) -> torch.Tensor:
        """Same-size ``uint8`` RGB images -> normalised float tensor ``(B, 3, H, W)``."""
        x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float().div_(255.0)
        if self.normalize is not None:
            return self.normalize(x)
        mean = torch.tensor(self.conf.mean, dtype=x.dtype).view(1, 3, 1, 1)
        std = torch.tensor(self.conf.std, dtype=x.dtype).view(1, 3, 1, 1)
        return (x - mean) / std

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        images = check_images(images, self.name)
        out = np.zeros((len(images), self.dim), dtype=np.float32)
        if not images:
            return out
        device = torch.device(self.conf.device)
        self.net.to(device)
        was_training = self.net.training
        self.net.eval()
        # Images of one size are batched together; sizes may differ between batches.
        by_shape: dict[tuple[int, ...], list[int]] = {}
        for i, img in enumerate(images):
            by_shape.setdefault(img.shape, []).append(i)
        try:
            with torch.inference_mode():
                for idx in by_shape.values():
                    for s in range(0, len(idx), self.conf.batch_size):
                        part = idx[s : s + self.conf.batch_size]
                        x = self.preprocess([images[i] for i in part]).to(device)
                        feats = self.net.encoder(x)
                        if feats.dim() != 4 or feats.shape[1] != self.conf.feature_dim:
                            raise MRNetVLADError(
                                f"gem: the encoder returned shape {tuple(feats.shape)}, expected "
                                f"(B, feature_dim={self.conf.feature_dim}, h, w)"
                            )
                        desc = F.normalize(self.net.pool(feats), dim=1)
                        if self.net.whitening is not None:
                            desc = F.normalize(self.net.whitening(desc), dim=1)
                        out[part] = desc.float().cpu().numpy()
        finally:
            self.net.train(was_training)
        return out


# --- AP-GeM weights ---------------------------------------------------------------------------


class _Bottleneck(nn.Module):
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
            self.downsample = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), nn.BatchNorm2d(out_ch)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        return self.relu(self.bn3(self.conv3(y)) + identity)


class ResNetTrunk(nn.Module):
    """ResNet convolutional trunk (no pooling / FC): ``(B, 3, H, W)`` -> ``(B, 2048, H/32, W/32)``.

    Parameter names follow torchvision (``conv1``, ``bn1``, ``layer1.0.conv1`` ...), the names
    AP-GeM checkpoints use. ``blocks=(3, 4, 23, 3)`` is ResNet-101.
    """

    def __init__(self, blocks: Sequence[int] = (3, 4, 23, 3)) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        in_ch = 64
        for i, (n, width) in enumerate(zip(blocks, (64, 128, 256, 512), strict=True)):
            layer = []
            for j in range(n):
                layer.append(_Bottleneck(in_ch, width, stride=2 if (j == 0 and i > 0) else 1))
                in_ch = width * _Bottleneck.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*layer))
        self.out_dim = in_ch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise MRNetVLADError(f"{path}: AP-GeM weights file not found")
    try:
        obj: Any = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any unreadable file is the user's to fix
        raise MRNetVLADError(
            f"{path}: not a readable PyTorch state dict ({type(exc).__name__}: {exc})"
        ) from None
    if isinstance(obj, dict):
        for key in ("state_dict", "model_state_dict", "net", "model"):
            if isinstance(obj.get(key), dict):
                obj = obj[key]
                break
    if not isinstance(obj, dict) or not obj or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items()
    ):
        raise MRNetVLADError(
            f"{path}: expected a state dict (parameter name -> tensor), or a checkpoint with one "
            "under 'state_dict'"
        )
    prefix = "module."
    return {(k[len(prefix):] if k.startswith(prefix) else k): v for k, v in obj.items()}


def load_apgem(
    path: str | Path, conf: GeMConfig | dict | None = None
) -> GeMMethod:
    """The AP-GeM network (ResNet-101 -> GeM -> L2 -> whitening FC -> L2) from a state dict file.

    The file must hold a ResNet-101 trunk under torchvision's parameter names (an optional
    ``module.`` prefix is removed; a checkpoint dict with the weights under ``state_dict`` is
    accepted). A learnt whitening ``fc.weight`` / ``fc.bias`` and a GeM exponent (a scalar whose
    name ends in ``.p``) are used when present. Anything that does not fit raises
    :class:`MRNetVLADError` naming the file and the first offending parameter.
    """
    path = Path(path)
    state = _read_state_dict(path)
    with torch.device("meta"):  # shapes only; the real trunk is built once the file fits
        expected = ResNetTrunk().state_dict()
    for k, v in expected.items():
        if k in state and tuple(state[k].shape) != tuple(v.shape):
            raise MRNetVLADError(
                f"{path}: parameter {k!r} has shape {tuple(state[k].shape)}, expected {tuple(v.shape)}"
            )
    missing = [k for k in expected if k not in state and not k.endswith("num_batches_tracked")]
    if missing:
        raise MRNetVLADError(
            f"{path}: not a ResNet-101 AP-GeM state dict: {len(missing)} trunk parameters are "
            f"missing, the first is {missing[0]!r}"
        )
    trunk = ResNetTrunk()
    trunk.load_state_dict({k: state[k] for k in expected if k in state}, strict=False)

    c: GeMConfig = build_config(GeMConfig, conf, "gem")
    p_keys = [k for k, v in state.items() if k.split(".")[-1] == "p" and v.numel() == 1]
    overrides: dict[str, Any] = {"feature_dim": trunk.out_dim}
    if p_keys:
        overrides["p"] = float(state[p_keys[0]].reshape(()))
    whitening = None
    if "fc.weight" in state:
        w = state["fc.weight"]
        if w.dim() != 2 or w.shape[1] != trunk.out_dim:
            raise MRNetVLADError(
                f"{path}: parameter 'fc.weight' has shape {tuple(w.shape)}, expected (D, {trunk.out_dim})"
            )
        whitening = nn.Linear(trunk.out_dim, w.shape[0], bias="fc.bias" in state)
        whitening.weight.data.copy_(w)
        if "fc.bias" in state:
            whitening.bias.data.copy_(state["fc.bias"].reshape(-1))
    conf_dict = {**{k: getattr(c, k) for k in GeMConfig.__dataclass_fields__}, **overrides}
    method = GeMMethod(trunk, conf_dict, whitening=whitening)
    method.note = f"AP-GeM (ResNet-101 + GeM p={overrides.get('p', c.p):.3g}" + (
        f" + whitening to {whitening.out_features}" if whitening is not None else ""
    ) + f") loaded from {path}"
    method.fit_info = {"weights": str(path), "whitening": whitening is not None}
    return method
