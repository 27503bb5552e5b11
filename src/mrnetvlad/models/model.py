"""The MR-NetVLAD model: preprocessing -> pyramid -> VGG-16 conv5_3 -> MR-NetVLAD [-> PCA].

``MRNetVLAD.describe(images, variant)`` is the one way descriptors are made, for testing,
caching, clustering and PCA alike; ``encode_levels`` is the one multi-resolution feature
extraction (the union that clustering samples from and training aggregates).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from mrnetvlad.config import ModelConfig, check_variant, from_dict
from mrnetvlad.data.images import iter_batches, should_prefetch
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.encoder import VGG16Encoder
from mrnetvlad.models.netvlad import (
    SPC_SCALE_SPECIFIC,
    MultiResNetVLAD,
    ScaleSpecificNetVLAD,
    spc_num_regions,
)
from mrnetvlad.models.preprocessing import Normalize, PreprocessingConfig
from mrnetvlad.models.pyramid import (
    ENCODER_STRIDE,
    PyramidSpec,
    build_pyramid,
    check_image_size,
    level_size,
    parse_scales,
)
from mrnetvlad.models.whitening import PCAWhitening

log = logging.getLogger(__name__)

ImagesLike = Sequence[str | Path] | torch.Tensor


def _whitening_key(variant: str) -> str:
    return variant.replace("+", "_")


class MRNetVLAD(nn.Module):
    """MultiRes-NetVLAD: a VGG-16 encoder and a shared-vocabulary multi-resolution VLAD layer
    (or, with ``config.scale_clusters``, one vocabulary per pyramid level: the ablation)."""

    def __init__(self, config: ModelConfig | dict | None = None) -> None:
        super().__init__()
        config = from_dict(ModelConfig, config) if not isinstance(config, ModelConfig) else config
        config.validate()
        self.config = config
        self.normalize_input = Normalize(config.preprocessing)
        self.encoder = VGG16Encoder()
        self.encoder.set_trainable(config.trainable)
        self.pyramid: PyramidSpec = parse_scales(config.scales)
        self.pool: MultiResNetVLAD | ScaleSpecificNetVLAD
        if config.scale_clusters is not None:
            # one vocabulary per level (supplementary ablation); BR uses the base level's block
            self.pool = ScaleSpecificNetVLAD(config.scale_clusters, config.encoder_dim, self.pyramid.factors.index(1),
                                             bias=config.vlad_bias)
        else:
            self.pool = MultiResNetVLAD(config.num_clusters, config.encoder_dim, bias=config.vlad_bias)
        self.whitening = nn.ModuleDict()

    # -- configuration --------------------------------------------------------------------
    def set_preprocessing(self, conf: PreprocessingConfig) -> None:
        """Switch the input normalisation (it belongs to the weights loaded)."""
        self.config.preprocessing = conf
        self.normalize_input = Normalize(conf).to(self.device)

    def set_scales(self, scales: str | PyramidSpec) -> None:
        """Change the pyramid used by BR+MLR (and by training)."""
        spec = parse_scales(scales)
        if self.scale_specific and spec != self.pyramid:
            raise MRNetVLADError(
                f"scales: a scale-specific vocabulary is tied to its pyramid {self.pyramid}; cannot switch to {spec}"
            )
        self.pyramid = spec
        self.config.scales = str(self.pyramid) if self.pyramid.mode == "gaussian" else ",".join(map(str, self.pyramid.factors))

    @property
    def scale_specific(self) -> bool:
        """True when each pyramid level has its own vocabulary (``config.scale_clusters``)."""
        return isinstance(self.pool, ScaleSpecificNetVLAD)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def descriptor_dim(self, variant: str) -> int:
        """Length of the descriptor of ``variant`` (after PCA when fitted)."""
        check_variant(variant)
        if variant == "BR+SPC" and self.scale_specific:
            raise MRNetVLADError(SPC_SCALE_SPECIFIC)
        key = _whitening_key(variant)
        if key in self.whitening:
            return self.whitening[key].out_dim
        base = self.pool.output_dim
        return base * spc_num_regions() if variant == "BR+SPC" else base

    # -- features -------------------------------------------------------------------------
    def base_level_index(self) -> int:
        """Index of the full-resolution level in the pyramid (the BR and SPC input)."""
        if self.pyramid.mode == "stride":
            return self.pyramid.factors.index(1) if 1 in self.pyramid.factors else -1
        return 0

    def usable_levels(self, height: int, width: int, source: str = "image") -> list[int]:
        """Indices of the pyramid levels that give a non-empty conv5_3 map at this size."""
        levels = list(range(self.pyramid.num_levels))
        ok = [i for i in levels if min(level_size(height, width, self.pyramid, i)) >= ENCODER_STRIDE]
        if len(ok) < len(levels):
            if not self.config.skip_small_levels:
                check_image_size(height, width, self.pyramid, source)
            log.debug("%s: skipping %d pyramid levels too small at %dx%d", source, len(levels) - len(ok), width, height)
        if not ok:
            check_image_size(height, width, PyramidSpec("stride", (1,)), source)
        return ok

    def encode_levels(self, images: torch.Tensor, multires: bool = True, source: str = "image") -> list[torch.Tensor]:
        """conv5_3 maps of each pyramid level of a (B, 3, H, W) RGB batch in [0, 1].

        ``multires=False`` returns only the base level (BR). The level order is the spec's.
        """
        if images.dim() != 4 or images.shape[1] != 3:
            raise MRNetVLADError(f"{source}: expected a (B, 3, H, W) image batch, got {tuple(images.shape)}")
        h, w = images.shape[-2:]
        x = self.normalize_input(images.to(self.device, non_blocking=True))
        if not multires:
            check_image_size(h, w, PyramidSpec("stride", (1,)), source)
            return [self._encode(x)]
        levels = build_pyramid(x, self.pyramid)
        keep = self.usable_levels(h, w, source)
        return [self._encode(levels[i]) for i in keep]

    def _encode(self, level: torch.Tensor) -> torch.Tensor:
        """The encoder on one level, run channels-last; the map comes back contiguous (NCHW).

        The strided pyramid views are copied once into the channels-last layout the CPU (oneDNN)
        and cuDNN convolutions use natively, instead of each conv reordering its input.
        """
        out = self.encoder(level.contiguous(memory_format=torch.channels_last))
        return out.contiguous()

    def aggregate(self, levels: list[torch.Tensor], variant: str, base: torch.Tensor | None = None) -> torch.Tensor:
        """Descriptor of ``variant`` from encoded levels (``base``: the full-resolution map)."""
        check_variant(variant)
        if variant == "BR+MLR":
            desc = self.pool(levels)
        else:
            if base is None:
                base = levels[0]
            desc = self.pool(base) if variant == "BR" else self.pool.spc(base, regions=self.config.spc_regions)
        key = _whitening_key(variant)
        if key in self.whitening:
            desc = self.whitening[key](desc)
        return desc

    def forward(self, images: torch.Tensor, variant: str = "BR") -> torch.Tensor:
        """Descriptors (B, dim) of a (B, 3, H, W) RGB batch in [0, 1]."""
        return self.describe_batch(images, (variant,))[variant]

    def describe_batch(self, images: torch.Tensor, variants: Sequence[str], source: str = "image") -> dict[str, torch.Tensor]:
        """Every asked variant from one pass of the encoder over the pyramid."""
        for v in variants:
            check_variant(v)
        if self.scale_specific and "BR+SPC" in variants:
            raise MRNetVLADError(SPC_SCALE_SPECIFIC)
        multires = "BR+MLR" in variants
        levels = self.encode_levels(images, multires=multires, source=source)
        base = None
        if any(v != "BR+MLR" for v in variants):
            base_idx = self.base_level_index() if multires else 0
            base = levels[base_idx] if base_idx >= 0 else self.encode_levels(images, multires=False, source=source)[0]
        return {v: self.aggregate(levels, v, base) for v in variants}

    # -- whole image sets -------------------------------------------------------------------
    @torch.inference_mode()
    def describe_many(
        self,
        images: ImagesLike,
        variants: Sequence[str] = ("BR",),
        batch_size: int = 8,
        resize: Sequence[int] | None | str = "config",
        progress: bool = True,
        desc: str = "describe",
        dtype: np.dtype = np.float32,
    ) -> dict[str, np.ndarray]:
        """Descriptors of image paths (or a tensor batch) for several variants in one pass.

        Returns ``{variant: (N, dim) array}``; rows follow the input order.
        """
        was_training = self.training
        self.eval()
        try:
            if isinstance(images, torch.Tensor):
                out = self.describe_batch(images, variants)
                return {v: t.float().cpu().numpy().astype(dtype) for v, t in out.items()}
            paths = [Path(p) for p in images]
            if resize == "config":
                resize = self.config.resize
            result = {v: np.zeros((len(paths), self.descriptor_dim(v)), dtype=dtype) for v in variants}
            bar = tqdm(total=len(paths), desc=desc, unit="img", disable=not progress, leave=False)
            for idx, batch in iter_batches(paths, resize, batch_size, prefetch=should_prefetch(self.device)):
                out = self.describe_batch(batch, variants, source=f"image {paths[idx[0]]}")
                for v, t in out.items():
                    result[v][idx] = t.float().cpu().numpy()
                bar.update(len(idx))
            bar.close()
            return result
        finally:
            self.train(was_training)

    def describe(self, images: ImagesLike, variant: str = "BR", **kwargs) -> np.ndarray:
        """Descriptors (N, dim) float32 of image paths or a (B, 3, H, W) batch for ``variant``."""
        return self.describe_many(images, (variant,), **kwargs)[variant]

    # -- PCA ----------------------------------------------------------------------------------
    def set_whitening(self, variant: str, layer: PCAWhitening) -> None:
        """Attach a fitted PCA-whitening layer to ``variant``'s descriptors."""
        check_variant(variant)
        self.whitening[_whitening_key(variant)] = layer.to(self.device)

    def whitening_shapes(self) -> dict[str, list[int]]:
        return {k: [m.in_dim, m.out_dim] for k, m in self.whitening.items()}


def load_model(
    weights: str | Path | None = "auto",
    checkpoint: str | Path | None = None,
    config: ModelConfig | dict | None = None,
    fold_preprocessing: bool = False,
    device: str | torch.device = "cpu",
) -> MRNetVLAD:
    """Build a model from a mrnetvlad checkpoint, or from encoder weights (vocabulary to fit).

    Args:
        weights: encoder weights (see :func:`mrnetvlad.weights.resolve.resolve_weights`):
            a file, ``"auto"`` (search order) or ``"random"``.
        checkpoint: a mrnetvlad checkpoint (config, encoder, vocabulary, PCA); wins over weights.
        config: model settings (ignored for what a checkpoint fixes: K, D, preprocessing).
        fold_preprocessing: fold Caffe-style preprocessing of Keras weights into conv1_1.
        device: torch device.
    """
    from mrnetvlad.models.checkpoint import load_checkpoint
    from mrnetvlad.weights.resolve import resolve_weights

    if checkpoint is not None:
        model = load_checkpoint(checkpoint, overrides=config)
        return model.to(device)
    resolved = resolve_weights(weights, fold=fold_preprocessing)
    if resolved.checkpoint is not None:
        from mrnetvlad.models.checkpoint import model_from_checkpoint_dict

        return model_from_checkpoint_dict(resolved.checkpoint, resolved.path, overrides=config).to(device)
    conf = from_dict(ModelConfig, config) if not isinstance(config, ModelConfig) else config
    conf.preprocessing = resolved.preprocessing
    conf.weights = "random" if resolved.path is None else (str(weights) if weights not in (None, "") else "auto")
    conf.weights_resolved = resolved.describe()
    model = MRNetVLAD(conf)
    if resolved.state_dict is not None:
        model.encoder.load_features_state_dict(resolved.state_dict, str(resolved.path))
    log.info("encoder weights: %s", resolved.describe())
    return model.to(device)
