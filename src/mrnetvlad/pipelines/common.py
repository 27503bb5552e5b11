"""Shared steps of the pipelines: building the model a run asks for."""

from __future__ import annotations

import logging
import random
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from mrnetvlad.config import ModelConfig, parse_resize
from mrnetvlad.data.images import load_tensor
from mrnetvlad.models.model import MRNetVLAD, load_model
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
) -> MRNetVLAD:
    """The model of a run: a checkpoint (vocabulary included) or encoder weights alone."""
    size = parse_resize(resize)
    over: dict = {"resize": list(size) if size else None, "skip_small_levels": skip_small_levels}
    if scales is not None:
        over["scales"] = str(scales)
    if checkpoint is not None:
        return load_model(checkpoint=checkpoint, config=over)
    conf = ModelConfig(num_clusters=num_clusters, **over)
    return load_model(weights=weights, config=conf, fold_preprocessing=fold_preprocessing)


def ensure_vocabulary(
    model: MRNetVLAD,
    images: Sequence[Path],
    cache_file: Path | None = None,
    conf: ClusterConfig | None = None,
    keep_levels: bool = False,
    progress: bool = True,
) -> dict[int, list[torch.Tensor]]:
    """Fit a k-means vocabulary on ``images`` unless the model already has one."""
    if bool(model.pool.initialised):
        return {}
    log.info("no trained vocabulary: k-means on %d database images", len(images))
    _, kept = build_vocabulary(model, images, conf, cache_file=cache_file, keep_levels=keep_levels, progress=progress)
    return kept


@torch.inference_mode()
def describe_images(
    model: MRNetVLAD,
    paths: Sequence[Path],
    variants: Sequence[str],
    batch_size: int = 8,
    encoded: dict[int, list[torch.Tensor]] | None = None,
    progress: bool = True,
    desc: str = "describe",
) -> dict[str, np.ndarray]:
    """Descriptors of ``paths`` for ``variants``; images in ``encoded`` (their pyramid maps,
    kept from vocabulary fitting) are aggregated without running the encoder again."""
    encoded = encoded or {}
    model.eval()
    todo = [i for i in range(len(paths)) if i not in encoded]
    out = {v: np.zeros((len(paths), model.descriptor_dim(v)), dtype=np.float32) for v in variants}
    if todo:
        fresh = model.describe_many([paths[i] for i in todo], variants, batch_size=batch_size, progress=progress, desc=desc)
        for v in variants:
            out[v][todo] = fresh[v]
    kept = sorted(encoded)
    base_idx = model.base_level_index()
    for s in range(0, len(kept), batch_size):
        idx = kept[s : s + batch_size]
        levels = [torch.cat([encoded[i][lv] for i in idx]).float().to(model.device) for lv in range(len(encoded[idx[0]]))]
        base = levels[base_idx] if base_idx >= 0 else None
        if base is None and any(v != "BR+MLR" for v in variants):  # pyramid without l=1
            batch = torch.stack([load_tensor(paths[i], model.config.resize) for i in idx])
            base = model.encode_levels(batch, multires=False)[0]
        for v in variants:
            out[v][idx] = model.aggregate(levels, v, base).float().cpu().numpy()
    return out

