"""The MR-NetVLAD model: preprocessing -> pyramid -> backbone -> MR-NetVLAD [-> PCA].

The model works on image *tensors*; files become tensors in :mod:`mrnetvlad.data.images` and
descriptors through :func:`mrnetvlad.describe.describe_paths`. ``describe_batch`` is the one
batched describe (every variant from one encoder pass); ``encode_levels`` is the one
multi-resolution feature extraction (the union that clustering samples from, training
aggregates and the frozen-prefix cache stores).
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
from collections.abc import Iterator, Sequence
from pathlib import Path

import torch
from torch import nn

from mrnetvlad.config import check_variant, from_dict
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.backbones import build_backbone
from mrnetvlad.models.config import ModelConfig
from mrnetvlad.models.fingerprint import model_fingerprint
from mrnetvlad.models.int8 import Int8Graphs
from mrnetvlad.models.netvlad import (
    SPC_SCALE_SPECIFIC,
    MultiResNetVLAD,
    ScaleSpecificNetVLAD,
    spc_num_regions,
)
from mrnetvlad.models.precision import check_feature_precision, encoder_precision, resolve_precision
from mrnetvlad.models.preprocessing import Normalize
from mrnetvlad.models.pyramid import (
    BASE,
    PyramidSpec,
    build_pyramid,
    check_image_size,
    level_size,
    parse_scales,
)
from mrnetvlad.models.whitening import PCAWhitening

log = logging.getLogger(__name__)


def run_encoder(encoder: nn.Module, x: torch.Tensor, precision: str) -> torch.Tensor:
    """``encoder`` on a normalised (B, 3, H, W) batch in ``precision``; the map comes back fp32, NCHW.

    The input (often a strided pyramid view) is copied once into the channels-last layout that the
    CPU (oneDNN) and cuDNN convolutions use natively, instead of each conv reordering its input. In
    bf16 the map is returned as fp32: what aggregates it stays fp32.
    """
    with encoder_precision(precision, x.device):
        out = encoder(x.contiguous(memory_format=torch.channels_last))
    return out.contiguous() if out.dtype == torch.float32 else out.float().contiguous()


def check_image_batch(images, source: str = "image") -> torch.Tensor:
    """A (B, 3, H, W) float RGB batch in [0, 1], as a float32 tensor (float64/16 are converted);
    refused: a numpy array, a uint8 batch or a float one in 0..255 (normalised as if it were 0..1:
    cosine 0.76 to the right descriptor), NaN or inf (an all-NaN descriptor)."""
    if not isinstance(images, torch.Tensor):
        raise MRNetVLADError(f"{source}: expected a torch tensor (B, 3, H, W), got {type(images).__name__}")
    if images.dim() != 4 or images.shape[1] != 3:
        raise MRNetVLADError(f"{source}: expected a (B, 3, H, W) image batch, got {tuple(images.shape)}")
    if not images.is_floating_point():
        raise MRNetVLADError(f"{source}: expected float RGB values in [0, 1], got {str(images.dtype).replace('torch.', '')} "
                             "(a uint8 batch: divide it by 255)")
    if images.numel():
        # a margin for resampling's overshoot; one pass over the batch, small beside the encoder
        lo, hi = (float(v) for v in torch.aminmax(images.detach()))
        if not (lo >= -0.5 and hi <= 1.5):  # False for NaN too
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise MRNetVLADError(f"{source}: expected RGB values in [0, 1], got NaN or inf values")
            # below -0.5: a batch normalised already ((x - mean) / std); dividing it by 255 "passed"
            hint = ("normalised already? the model normalises itself: give the image in [0, 1]" if lo < -0.5
                    else "a 0..255 batch: divide it by 255")
            raise MRNetVLADError(f"{source}: expected RGB values in [0, 1], got values in [{lo:.4g}, {hi:.4g}] ({hint})")
    return images if images.dtype == torch.float32 else images.float()


class EncoderAtPrecision(nn.Module):
    """An encoder that runs in a given precision (:func:`run_encoder`)."""

    def __init__(self, encoder: nn.Module, precision: str) -> None:
        super().__init__()
        self.encoder, self.precision = encoder, precision

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return run_encoder(self.encoder, x, self.precision)


def _level_name(spec: PyramidSpec, level: int) -> str:
    """A level as users name it: its stride factor, or its scale in a Gaussian pyramid."""
    return str(spec.factors[level]) if spec.mode == "stride" else f"1/{1 / spec.relative_scales()[level]:.3g}"


def _span(names: list[str]) -> str:
    """``["1", "2", "3"]`` -> ``"1-3"`` (consecutive factors), else the names joined."""
    if len(names) > 2 and all(n.isdigit() for n in names) and [int(n) for n in names] == list(
            range(int(names[0]), int(names[0]) + len(names))):
        return f"{names[0]}-{names[-1]}"
    return ", ".join(names)


def whitening_key(variant: str) -> str:
    """The ``model.whitening`` entry of a variant (``BR+MLR`` -> ``BR_MLR``: module names)."""
    return variant.replace("+", "_")


class MRNetVLAD(nn.Module):
    """MultiRes-NetVLAD: a backbone and a shared-vocabulary multi-resolution VLAD layer
    (or, with ``config.scale_clusters``, one vocabulary per pyramid level: the ablation)."""

    def __init__(self, config: ModelConfig | dict | None = None, empty: bool = False) -> None:
        """``empty``: encoder and vocabulary parameters on the meta device (no memory, no random
        init) for a checkpoint to fill with ``load_state_dict(assign=True)``
        (:func:`mrnetvlad.factory.model_from_checkpoint_dict`)."""
        super().__init__()
        # a copy: the caller's config stays theirs (two models of one config shared a pyramid)
        config = from_dict(ModelConfig, config) if not isinstance(config, ModelConfig) else copy.deepcopy(config)
        config.validate()
        self.config = config
        # non-persistent buffers (computed from the config, never loaded): always built for real
        self.normalize_input = Normalize(config.preprocessing)
        self.pyramid: PyramidSpec = parse_scales(config.scales)
        self.pool: MultiResNetVLAD | ScaleSpecificNetVLAD
        with torch.device("meta") if empty else contextlib.nullcontext():
            self.encoder = build_backbone(config.backbone)
            dim = self.encoder.out_dim
            if config.scale_clusters is not None:
                # one vocabulary per level (supplementary ablation); BR uses the base level's block
                self.pool = ScaleSpecificNetVLAD(config.scale_clusters, dim, self.pyramid.factors.index(1),
                                                 bias=config.vlad_bias)
            else:
                self.pool = MultiResNetVLAD(config.num_clusters, dim, bias=config.vlad_bias)
        self.encoder.set_trainable(config.trainable)
        self.whitening = nn.ModuleDict()
        # Run-time, not part of the model's identity: the encoder's numeric precision (and, for
        # int8, the exported graphs that replace the whole forward).
        self.precision = "fp32"
        self.int8: Int8Graphs | None = None
        #: Pyramid levels left out per image size (``{"160x120": ["8", "9", "10"]}``), for results.
        self.skipped_levels: dict[str, list[str]] = {}

    # -- configuration --------------------------------------------------------------------
    def set_scales(self, scales: str | PyramidSpec) -> None:
        """Change the pyramid used by BR+MLR (and by training)."""
        spec = parse_scales(scales)
        if self.scale_specific and spec != self.pyramid:
            raise MRNetVLADError(
                f"scales: a scale-specific vocabulary is tied to its pyramid {self.pyramid}; cannot switch to {spec}"
            )
        self.pyramid = spec
        self.config.scales = str(self.pyramid) if self.pyramid.mode == "gaussian" else ",".join(map(str, self.pyramid.factors))

    def set_precision(self, precision: str | None, checkpoint: str | Path | None = None) -> str:
        """Run the encoder in ``fp32``, ``bf16`` or ``auto`` (bf16 where native), or the whole
        forward as the int8 graphs exported beside ``checkpoint``; returns the choice."""
        if precision == "int8":
            if checkpoint is None:
                raise MRNetVLADError("precision int8: runs graphs exported from a checkpoint; give --checkpoint")
            self.precision, self.int8 = "int8", Int8Graphs(checkpoint, lambda variant: model_fingerprint(self, variant))
            return self.precision
        self.precision, self.int8 = resolve_precision(precision, self.device), None
        return self.precision

    @contextlib.contextmanager
    def scales_set_to(self, scales: str | PyramidSpec | None) -> Iterator[MRNetVLAD]:
        """Use the pyramid ``scales`` inside the block (None: keep the model's), then restore it."""
        old = self.config.scales
        if scales is not None:
            self.set_scales(scales)
        try:
            yield self
        finally:
            self.set_scales(old)

    @property
    def scale_specific(self) -> bool:
        """True when each pyramid level has its own vocabulary (``config.scale_clusters``)."""
        return isinstance(self.pool, ScaleSpecificNetVLAD)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def descriptor_dim(self, variant: str, whiten: bool = True) -> int:
        """Length of the descriptor of ``variant`` (after PCA when fitted, unless ``whiten=False``)."""
        check_variant(variant)
        if variant == "BR+SPC" and self.scale_specific:
            raise MRNetVLADError(SPC_SCALE_SPECIFIC)
        key = whitening_key(variant)
        if whiten and key in self.whitening:
            return self.whitening[key].out_dim
        base = self.pool.output_dim
        return base * spc_num_regions() if variant == "BR+SPC" else base

    # -- features -------------------------------------------------------------------------
    def base_level_index(self) -> int:
        """Index of the full-resolution level in the pyramid (the BR and SPC input), -1 if none."""
        if self.pyramid.mode == "stride":
            return self.pyramid.factors.index(1) if 1 in self.pyramid.factors else -1
        return 0

    def usable_levels(self, height: int, width: int, source: str = "image", spec: PyramidSpec | None = None,
                      skip: bool | None = None) -> list[int]:
        """Indices of the pyramid levels that give a non-empty feature map at this size.

        Levels that do not fit are an error, or left out when ``skip`` (default: the config's
        ``skip_small_levels``): then one warning per image size names them, and
        :attr:`skipped_levels` records them for the results.
        """
        spec = spec or self.pyramid
        stride = self.encoder.stride
        levels = list(range(spec.num_levels))
        ok = [i for i in levels if min(level_size(height, width, spec, i)) >= stride]
        if not ok:
            check_image_size(height, width, BASE, stride, source)
        if len(ok) < len(levels):
            if not (self.config.skip_small_levels if skip is None else skip):
                check_image_size(height, width, spec, stride, source)
            self._note_skipped(height, width, spec, [i for i in levels if i not in ok])
        return ok

    def _note_skipped(self, height: int, width: int, spec: PyramidSpec, skipped: list[int]) -> None:
        """Record the left-out levels of this size; warn once per size (and say what BR+MLR
        needs when only the caller, e.g. the vocabulary, allowed it)."""
        names = [_level_name(spec, i) for i in skipped]
        size = f"{width}x{height}"
        if self.skipped_levels.get(size) == names:
            return
        self.skipped_levels[size] = names
        kept = [_level_name(spec, i) for i in range(spec.num_levels) if i not in skipped]
        scales = self.config.scales if spec == self.pyramid else str(spec)
        hint = "" if self.config.skip_small_levels else (
            "; BR+MLR descriptors at this size need --skip-small-levels, fewer --scales or a larger --resize")
        log.warning("scales %s: level%s %s left out at %s (empty conv5_3 map below %d px per side); using %s%s",
                    scales, "s" if len(names) > 1 else "", _span(names), size, self.encoder.stride, _span(kept), hint)

    def encode_levels(
        self,
        images: torch.Tensor,
        multires: bool = True,
        source: str = "image",
        spec: PyramidSpec | None = None,
        part: str = "all",
        skip_small: bool | None = None,
    ) -> list[torch.Tensor]:
        """Feature maps of each pyramid level of a (B, 3, H, W) RGB batch in [0, 1].

        ``multires=False`` returns only the base level (BR); ``spec`` replaces the model's
        pyramid (e.g. one subsampling factor for random-resize training). ``part="prefix"``
        stops at the backbone's ``prefix_split`` (what a frozen-prefix cache stores). The level
        order is the spec's; levels too small are an error or skipped (``skip_small``, default
        the config's ``skip_small_levels``; see :meth:`usable_levels`).
        """
        images = check_image_batch(images, source)
        if part not in ("all", "prefix"):
            raise ValueError(f"part: expected 'all' or 'prefix', got {part!r}")
        spec = (spec or self.pyramid) if multires else BASE
        h, w = images.shape[-2:]
        keep = self.usable_levels(h, w, source, spec, skip_small)
        x = self.normalize_input(images.to(self.device, non_blocking=True))
        levels = build_pyramid(x, spec)
        return [self._encode(levels[i], part) for i in keep]

    def _encode(self, level: torch.Tensor, part: str = "all") -> torch.Tensor:
        """The backbone (or its ``prefix``) on one normalised level (:func:`run_encoder`)."""
        return run_encoder(self.encoder if part == "all" else self.encoder.prefix, level, self.precision)

    def encoder_at_precision(self) -> nn.Module:
        """The encoder as this model runs it (channels-last, in its precision, fp32 maps out), for
        methods that pool its map themselves (the GeM baseline); int8 graphs give no maps."""
        check_feature_precision(self.precision, "this method pools the encoder's feature map")
        return EncoderAtPrecision(self.encoder, self.precision)

    def check_vocabulary(self) -> None:
        """Refuse to describe before a vocabulary is fitted or loaded: the centres are random
        then, and two models of the same weights gave the same image descriptors 0.77 apart."""
        if not bool(self.pool.initialised):
            raise MRNetVLADError("vocabulary: this model has none yet (its centres are random); fit one "
                                 "(mrnetvlad.pipelines.common.ensure_vocabulary, `mrnetvlad cluster`) or load a checkpoint")

    def aggregate(self, levels: list[torch.Tensor], variant: str, base: torch.Tensor | None = None,
                  whiten: bool = True) -> torch.Tensor:
        """Descriptor of ``variant`` from encoded levels (``base``: the full-resolution map).

        ``whiten=False`` skips a fitted PCA (the raw descriptor, as training mines on).
        """
        check_variant(variant)
        if variant == "BR+MLR":
            desc = self.pool(levels)
        else:
            if base is None:
                base = levels[0]
            desc = self.pool(base) if variant == "BR" else self.pool.spc(base, regions=self.config.spc_regions)
        key = whitening_key(variant)
        if whiten and key in self.whitening:
            desc = self.whitening[key](desc)
        return desc

    def aggregate_variants(self, levels: list[torch.Tensor], variants: Sequence[str], multires: bool,
                           base: torch.Tensor | None = None, whiten: bool = True) -> dict[str, torch.Tensor]:
        """Every variant from one set of encoded levels.

        ``multires``: ``levels`` hold the whole pyramid (else only the base level). The base
        level is taken from them where the pyramid has one; otherwise ``base`` must be given.
        """
        if base is None and any(v != "BR+MLR" for v in variants):
            idx = self.base_level_index() if multires else 0
            if idx < 0:
                raise MRNetVLADError(f"scales: the pyramid {self.pyramid} has no base level (factor 1) for BR or BR+SPC")
            base = levels[idx]
        return {v: self.aggregate(levels, v, base, whiten) for v in variants}

    def describe_batch(self, images: torch.Tensor, variants: Sequence[str], source: str = "image",
                       whiten: bool = True) -> dict[str, torch.Tensor]:
        """Every asked variant of a (B, 3, H, W) RGB batch in [0, 1], from one encoder pass."""
        for v in variants:
            check_variant(v)
        if self.scale_specific and "BR+SPC" in variants:
            raise MRNetVLADError(SPC_SCALE_SPECIFIC)
        self.check_vocabulary()
        if self.int8 is not None:
            return self.int8.describe(check_image_batch(images, source), variants)
        multires = "BR+MLR" in variants
        levels = self.encode_levels(images, multires=multires, source=source)
        base = None
        if multires and self.base_level_index() < 0 and any(v != "BR+MLR" for v in variants):
            base = self.encode_levels(images, multires=False, source=source)[0]  # pyramid without l=1
        return self.aggregate_variants(levels, variants, multires, base, whiten)

    def forward(self, images: torch.Tensor, variant: str = "BR") -> torch.Tensor:
        """Descriptors (B, dim) of a (B, 3, H, W) RGB batch in [0, 1]."""
        return self.describe_batch(images, (variant,))[variant]

    # -- PCA ----------------------------------------------------------------------------------
    def set_whitening(self, variant: str, layer: PCAWhitening) -> None:
        """Attach a fitted PCA-whitening layer to ``variant``'s descriptors."""
        check_variant(variant)
        self.whitening[whitening_key(variant)] = layer.to(self.device)

    def whitening_shapes(self) -> dict[str, list[int]]:
        """Each fitted PCA-whitening layer's ``[in_dim, out_dim]``, by variant key (``BR_MLR``)."""
        return {k: [m.in_dim, m.out_dim] for k, m in self.whitening.items()}
