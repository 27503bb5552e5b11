"""PCA-whitening fitted on the *training* database (the paper's code fitted it on the test
database; this never does), appended to a checkpoint."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

from mrnetvlad.config import check_variant
from mrnetvlad.describe import describe_paths
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.checkpoint import read_checkpoint, save_checkpoint
from mrnetvlad.models.model import MRNetVLAD, whitening_key
from mrnetvlad.models.pyramid import parse_scales
from mrnetvlad.models.whitening import PCAWhitening
from mrnetvlad.training.feature_cache import PrefixCache

log = logging.getLogger(__name__)


def fit_pca(
    model: MRNetVLAD,
    train_database: Sequence[Path],
    variants: Sequence[str] = ("BR", "BR+MLR"),
    dim: int = 4096,
    scales: str | None = None,
    prefix: PrefixCache | None = None,
    batch_size: int = 8,
    progress: bool = True,
) -> dict[str, int]:
    """Fit and attach one PCA-whitening layer per variant on ``train_database`` descriptors.

    Any PCA already attached to those variants is removed first (fitted on raw descriptors).
    Returns ``{variant: output dim}``.
    """
    if len(train_database) < 2:
        raise MRNetVLADError("fit-pca: need at least 2 training database images")
    for v in variants:
        check_variant(v)
        if whitening_key(v) in model.whitening:
            del model.whitening[whitening_key(v)]
    paths = list(train_database)
    with model.scales_set_to(scales):
        encoded = prefix.view(model, paths) if prefix is not None else None
        desc = describe_paths(model, paths, variants, batch_size, encoded=encoded, progress=progress, desc="pca descriptors")
    dims = {}
    for v in variants:
        layer = PCAWhitening.fit(desc[v], dim)
        model.set_whitening(v, layer)
        dims[v] = layer.out_dim
        log.info("pca %s: %d -> %d dims on %d training database images", v, layer.in_dim, layer.out_dim, len(train_database))
    if "BR+MLR" in variants and scales is not None and parse_scales(scales) != parse_scales(model.config.scales):
        # BR+MLR's whitening belongs to the pyramid it was fitted on: the model keeps that pyramid, so
        # that extract / evaluate of the checkpoint describe BR+MLR as the run's test did (they used the
        # training pyramid: another R@1 than the run's results.json, without a word)
        log.info("pca: the model's pyramid is now %s (its BR+MLR whitening was fitted on it; it was %s)",
                 scales, model.config.scales)
        model.set_scales(scales)
    return dims


def append_pca(checkpoint: str | Path, model: MRNetVLAD, out: str | Path | None = None) -> Path:
    """Write ``checkpoint`` (every extra entry kept) with ``model``'s PCA layers added."""
    data = read_checkpoint(checkpoint)
    extras = {k: v for k, v in data.items() if k not in ("format", "version", "config", "state_dict", "whitening")}
    return save_checkpoint(model, out or checkpoint, **extras)  # in place: it keeps its own mode
