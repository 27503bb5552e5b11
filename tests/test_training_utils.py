"""Helpers shared by the training tests (tiny random-weights models on tiny images)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from mrnetvlad.data.dataset import Dataset
from mrnetvlad.models.config import ModelConfig
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.pipelines.train import TrainConfig
from mrnetvlad.training.mining import MiningConfig


def make_tiny_set(root: Path, n: int = 10, size: tuple[int, int] = (32, 32), seed: int = 0) -> Dataset:
    """``n`` places along a line (1 m apart); query i and database i show the same noisy scene."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    q, d = [], []
    for i in range(n):
        scene = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
        noisy = np.clip(scene.astype(int) + rng.integers(-30, 30, scene.shape), 0, 255).astype(np.uint8)
        Image.fromarray(noisy).save(root / f"q{i:03d}.png")
        Image.fromarray(scene).save(root / f"d{i:03d}.png")
        q.append(root / f"q{i:03d}.png")
        d.append(root / f"d{i:03d}.png")
    pos = np.arange(n, dtype=np.float64)[:, None]
    return Dataset("tiny", q, d, [np.array([i]) for i in range(n)], pos, pos.copy(), radius=0.5)


def tiny_model_config(**kw) -> ModelConfig:
    base = dict(num_clusters=4, scales="1,2", resize=[32, 32], trainable="conv5", weights="random")
    base.update(kw)
    return ModelConfig(**base)


def tiny_model(seed: int = 0, **kw) -> MRNetVLAD:
    import torch

    torch.manual_seed(seed)
    model = MRNetVLAD(tiny_model_config(**kw))
    model.pool.initialised.fill_(True)
    return model


def tiny_train_config(**kw) -> TrainConfig:
    base = dict(
        model=tiny_model_config(), mining=MiningConfig(pos_radius=0.5, neg_radius=1.5, num_neg_samples=6, num_negatives=3),
        lr=0.01, epochs=2, batch_queries=2, cache_refresh=4, batch_size=8, seed=7, cache_frozen_prefix=True,
        prefix_dtype="float32", test_scales=None,
    )
    base.update(kw)
    return TrainConfig(**base)


def init_vocabulary(model: MRNetVLAD, prefix, paths) -> None:
    """k-means vocabulary of the tiny images (from the prefix cache)."""
    from mrnetvlad.pipelines.train import vocabulary_from_prefix
    from mrnetvlad.training.clustering import ClusterConfig

    vocabulary_from_prefix(model, prefix, list(paths), ClusterConfig(max_descriptors=1000, min_per_image=50, niter=10), False)
