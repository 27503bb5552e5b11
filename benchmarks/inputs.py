"""Inputs several targets share: Corridor's images, a timing model, a decoded batch.

Datasets come from the project's registry (``mrnetvlad.data.registry.load_dataset``), so they
are found under ``$MRNETVLAD_DATA`` and a missing folder is the registry's one-line error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from mrnetvlad.data.images import load_tensor
from mrnetvlad.data.registry import load_dataset
from mrnetvlad.factory import load_model
from mrnetvlad.models.model import MRNetVLAD


def corridor_paths(limit: int = 0) -> tuple[list[Path], list[Path]]:
    """(queries, database) image paths of Corridor, ``limit`` of each when > 0."""
    corridor = load_dataset("corridor")
    q, db = corridor.queries, corridor.database
    return (q[:limit], db[:limit]) if limit else (q, db)


def timing_model(resize: tuple[int, int] | None, device: torch.device, weights: str = "random") -> MRNetVLAD:
    """A model with an initialised (random) vocabulary: timing does not depend on the weights."""
    torch.manual_seed(0)
    model = load_model(weights=weights, config={"resize": list(resize) if resize else None}, device=device)
    k, d = model.pool.num_clusters, model.pool.dim
    gen = np.random.default_rng(0)
    feats = gen.standard_normal((2048, d)).astype(np.float32)
    feats /= np.linalg.norm(feats, axis=1, keepdims=True)
    model.pool.init_from_clusters(feats[:k], feats)
    return model.eval()


def load_batch(paths: list[Path], resize: tuple[int, int] | None) -> torch.Tensor:
    """The images decoded (and resized) into one (B, 3, H, W) batch."""
    return torch.stack([load_tensor(p, resize) for p in paths])
