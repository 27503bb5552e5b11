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
network (ResNet-101, GeM, learnt whitening FC) when its weights file is given
(:mod:`mrnetvlad.baselines.apgem`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mrnetvlad.baselines.base import BaselineMethod, check_images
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
        encoder: a loaded mrnetvlad model (its encoder, in its precision, and its own input
            normalisation and feature dim are used: ``get_method("gem", encoder=load_model())``),
            or an ``nn.Module`` mapping normalised ``(B, 3, H, W)`` to ``(B, feature_dim, h, w)``
            (then ``normalize`` or ``conf.mean``/``std`` say how its input is normalised).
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
        if hasattr(encoder, "encoder_at_precision") and hasattr(encoder, "normalize_input"):
            # a whole model: the encoder alone was pooled after torchvision's normalisation, also
            # for Caffe-style weights (R@1 51.4 -> 48.6 on Corridor)
            if normalize is None:
                normalize = encoder.normalize_input
            conf = {"feature_dim": encoder.encoder.out_dim, **(conf or {})} if not isinstance(conf, GeMConfig) else conf
            encoder = encoder.encoder_at_precision()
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
