"""The model's configuration: architecture and input settings, stored in every checkpoint."""

from __future__ import annotations

from dataclasses import dataclass, field

from mrnetvlad.config import ScalesText, parse_resize
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.backbones import backbone_class
from mrnetvlad.models.preprocessing import PreprocessingConfig
from mrnetvlad.models.pyramid import parse_scales
from mrnetvlad.models.spc import SPC_REGION_RULES


@dataclass
class ModelConfig:
    """Architecture and input settings of a MR-NetVLAD model (stored in every checkpoint)."""

    num_clusters: int = 64
    # The encoder (models/backbones): its output channels are D, its stride bounds the pyramid.
    backbone: str = "vgg16"
    # D, read from the backbone (None until validated); a checkpoint records it.
    encoder_dim: int | None = None
    scales: ScalesText = "1-10"
    # [W, H] (or "WxH" / "none", made a list by validate); None: each image's own size
    resize: list[int] | str | None = field(default_factory=lambda: [640, 480])
    # Which backbone groups train (None: the backbone's default, conv4+conv5 for VGG-16).
    trainable: str | None = None
    vlad_bias: bool = False
    preprocessing: PreprocessingConfig = field(default_factory=PreprocessingConfig)
    # Levels too small for a conv5_3 map: error (default) or skip them, logged.
    skip_small_levels: bool = False
    # The weights asked for (a file, "auto" or "random": re-resolvable, e.g. on resume) and,
    # for the record, which source and file they resolved to.
    weights: str = "auto"
    weights_resolved: str | None = None
    # Scale-specific vocabulary (supplementary table "common_distrib_vocab"): K_l centres for
    # each pyramid level, in the order of ``scales`` (e.g. [34, 18, 12] for "1,2,4"). None: one
    # vocabulary of ``num_clusters`` shared by every level (the paper's method). Their sum must
    # equal ``num_clusters`` (the descriptor keeps K * D entries); stride pyramids with the base
    # level (factor 1) only, and no ``skip_small_levels`` (each level owns a block).
    scale_clusters: list[int] | None = None
    # BR+SPC regions: "cover" cuts each side so that every feature position is in one region per
    # grid; "paper" cuts int(size / g) positions per cell from 0 and drops the leftover rows and
    # columns, as the authors' spnetvlad does (mrnetvlad.models.spc.SPC_REGION_RULES).
    spc_regions: str = "cover"

    def validate(self) -> None:
        """Check every field and fill those the backbone decides (encoder_dim, trainable)."""
        if self.num_clusters < 1:
            raise MRNetVLADError(f"num_clusters: expected >= 1, got {self.num_clusters}")
        backbone = backbone_class(self.backbone)
        if self.encoder_dim is None:
            self.encoder_dim = backbone.out_dim
        elif self.encoder_dim != backbone.out_dim:
            raise MRNetVLADError(
                f"encoder_dim: backbone {self.backbone} gives {backbone.out_dim} channels, got {self.encoder_dim}"
            )
        if self.spc_regions not in SPC_REGION_RULES:
            raise MRNetVLADError(f"spc_regions: unknown {self.spc_regions!r}, expected one of {', '.join(SPC_REGION_RULES)}")
        if self.trainable is None:
            self.trainable = backbone.default_trainable
        elif self.trainable not in backbone.trainable_groups:
            raise MRNetVLADError(
                f"trainable: unknown setting {self.trainable!r} for backbone {self.backbone}, expected one of "
                f"{sorted(backbone.trainable_groups)}"
            )
        spec = parse_scales(self.scales)
        if self.scale_clusters is not None:
            self._validate_scale_clusters(spec)
        if self.resize is not None:
            size = parse_resize(self.resize)
            self.resize = list(size) if size else None
        self.preprocessing.validate()

    def _validate_scale_clusters(self, spec) -> None:
        ks = self.scale_clusters
        if not isinstance(ks, (list, tuple)) or not ks:
            raise MRNetVLADError(f"scale_clusters: expected a list of positive integers, got {ks!r}")
        if any(isinstance(k, bool) or not isinstance(k, int) or k < 1 for k in ks):
            raise MRNetVLADError(f"scale_clusters: expected positive integers, got {list(ks)}")
        if spec.mode != "stride":
            raise MRNetVLADError(f"scale_clusters: needs a stride pyramid (e.g. scales '1,2,4'), got scales {self.scales!r}")
        if len(ks) != spec.num_levels:
            raise MRNetVLADError(
                f"scale_clusters: expected one entry per pyramid level ({spec.num_levels} for scales "
                f"{self.scales!r}), got {len(ks)}"
            )
        if 1 not in spec.factors:
            raise MRNetVLADError(f"scale_clusters: the pyramid must hold the base level (factor 1), got scales {self.scales!r}")
        if sum(ks) != self.num_clusters:
            raise MRNetVLADError(
                f"scale_clusters: {list(ks)} sum to {sum(ks)}, but num_clusters is {self.num_clusters}; "
                f"set num_clusters: {sum(ks)}"
            )
        if self.skip_small_levels:
            raise MRNetVLADError("scale_clusters: cannot be combined with skip_small_levels (every level owns a block)")
        self.scale_clusters = [int(k) for k in ks]
