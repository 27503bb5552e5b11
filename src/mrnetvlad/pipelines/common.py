"""Shared steps of the pipelines: building the model a run asks for."""

from __future__ import annotations

import logging
import random
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mrnetvlad.config import ScalesText, changed, check_at_least, parse_resize
from mrnetvlad.describe import KeptLevels
from mrnetvlad.errors import UnusedSetting
from mrnetvlad.factory import load_model
from mrnetvlad.io.features import FeatureFile, load_features
from mrnetvlad.models.config import ModelConfig
from mrnetvlad.models.fingerprint import check_same_model
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.models.precision import say_mixed_precision
from mrnetvlad.models.pyramid import check_image_size
from mrnetvlad.training.clustering import ClusterConfig, build_vocabulary

log = logging.getLogger(__name__)


def seed_everything(seed: int) -> None:
    """Seed Python, numpy and torch (CPU runs are then deterministic; see README)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - third-party code may use the legacy global RNG
    torch.manual_seed(seed)


def make_model(
    weights: str | None = "auto",
    checkpoint: str | Path | None = None,
    scales: str | None = None,
    resize: str | Sequence[int] | None = "640x480",
    num_clusters: int = 64,
    fold_preprocessing: bool = False,
    skip_small_levels: bool = False,
    backbone: str | None = None,
    precision: str | None = None,
) -> MRNetVLAD:
    """The model of a run: a checkpoint (vocabulary included) or encoder weights alone.

    ``backbone`` None: the checkpoint's, or VGG-16 for weights alone. ``precision``: the
    encoder's (``fp32``, ``bf16``, ``auto``; None is fp32), see :mod:`mrnetvlad.models.precision`.
    """
    size = parse_resize(resize)
    over: dict = {"resize": list(size) if size else None, "skip_small_levels": skip_small_levels}
    if scales is not None:
        over["scales"] = str(scales)
    if backbone is not None:
        over["backbone"] = backbone
    if checkpoint is not None:
        model = load_model(checkpoint=checkpoint, config=over)
    else:
        model = load_model(weights=weights, config=ModelConfig(num_clusters=num_clusters, **over),
                           fold_preprocessing=fold_preprocessing)
    model.set_precision(precision, checkpoint)
    return model


@dataclass
class ModelSettings:
    """The model a command that describes images runs: the fields each such command's config shares.

    ``weights`` are used only without a ``checkpoint`` (which holds its own vocabulary, backbone
    and scales); ``precision`` is the encoder's (``fp32``, ``bf16``, ``auto``, ``int8``; None is
    fp32). A config whose command has other defaults (the demo's 320x240) declares the field again.
    """

    weights: str = "auto"
    checkpoint: str | None = None
    backbone: str | None = None
    scales: ScalesText | None = None
    resize: str | None = "640x480"
    skip_small_levels: bool = False
    precision: str | None = "fp32"
    batch_size: int = 8
    seed: int = 0

    def validate(self) -> None:
        """Refuse counts out of range (a batch of 0 images, a negative seed), the k-means
        settings' too, before any work. Subclasses add their own fields' checks."""
        check_at_least(self, batch_size=1, seed=0)
        if isinstance(getattr(self, "cluster", None), ClusterConfig):
            self.cluster.validate()

    def build_model(self, **overrides: object) -> MRNetVLAD:
        """:func:`make_model` of these settings (checked first: :meth:`validate`); ``overrides``
        replace its arguments (e.g. the ``scales`` a run resolved, or ``num_clusters`` for a
        fitted vocabulary)."""
        self.validate()
        args = {"weights": self.weights, "checkpoint": self.checkpoint, "scales": self.scales, "resize": self.resize,
                "skip_small_levels": self.skip_small_levels, "backbone": self.backbone, "precision": self.precision}
        model = make_model(**(args | overrides))
        self.check_unused_settings(model)
        return model

    def check_unused_settings(self, model: MRNetVLAD | None = None) -> None:
        """Refuse what a checkpoint or an existing vocabulary file makes unused. A checkpoint's
        encoder replaces ``weights``; its vocabulary (when fitted: known from the loaded
        ``model``) replaces ``vocabulary``, the k-means settings and ``num_clusters``. A
        ``vocabulary`` file that exists is used as it is, so no k-means settings apply."""
        defaults = type(self)()

        def refuse(held: dict[str, str], source: str) -> None:
            for name, what in held.items():
                shown = changed(name, getattr(self, name), getattr(defaults, name)) if hasattr(self, name) else None
                if shown is not None:
                    raise UnusedSetting(name, f"{source} {what}", shown)

        if self.checkpoint is not None:
            held = {"weights": "its encoder"}
            if model is not None and bool(model.pool.initialised):
                held |= {"vocabulary": "its vocabulary", "cluster": "its vocabulary (no k-means runs)",
                         "num_clusters": f"its vocabulary of {model.pool.num_clusters} centres"}
            refuse(held, f"checkpoint {self.checkpoint} holds")
        elif getattr(self, "vocabulary", None) and Path(self.vocabulary).is_file():
            refuse({"cluster": "(no k-means runs; name a new file to fit one)"}, f"vocabulary {self.vocabulary} "
                   "exists and is used as it is")


def check_pyramid_fits(model: MRNetVLAD, variants: Sequence[str]) -> None:
    """Refuse, before k-means or any image, a BR+MLR pyramid too deep for the fixed ``--resize``
    (the error every image would give): the vocabulary was fitted and cached first (its levels
    that do not fit are skipped), then the first image failed. Native sizes are checked per image."""
    size = model.config.resize
    if "BR+MLR" in variants and size and not model.config.skip_small_levels:
        check_image_size(int(size[1]), int(size[0]), model.pyramid, model.encoder.stride, "resize")


def ensure_vocabulary(
    model: MRNetVLAD,
    images: Sequence[Path],
    cache_file: Path | None = None,
    conf: ClusterConfig | None = None,
    keep_levels: bool = False,
    progress: bool = True,
    cache_key: str | None = None,
) -> KeptLevels | None:
    """Fit a k-means vocabulary on ``images`` unless the model already has one.

    ``keep_levels``: return the images' feature maps from that pass, for :func:`describe_paths`
    to aggregate without encoding them again (None when nothing was kept). ``cache_key``: the
    cache's key when the caller has made it already (:func:`mrnetvlad.training.vocabulary_key.cache_key`).
    """
    if bool(model.pool.initialised):
        return None
    _, kept = build_vocabulary(model, images, conf, cache_file=cache_file, keep_levels=keep_levels, progress=progress,
                               cache_key=cache_key)
    return KeptLevels(kept, model, images) if kept else None


def load_feature_pair(queries: str | Path, database: str | Path) -> tuple[FeatureFile, FeatureFile]:
    """The query and database feature files of one run, refused unless one model made both; made
    in two precisions is allowed (descriptors differ slightly) and said once."""
    qf, dbf = load_features(queries), load_features(database)
    check_same_model(qf.fingerprint, dbf.fingerprint, f"feature file {qf.path}", f"feature file {dbf.path}")
    say_mixed_precision(f"feature files: queries {qf.path}", qf.precision, f"database {dbf.path}", dbf.precision)
    return qf, dbf
