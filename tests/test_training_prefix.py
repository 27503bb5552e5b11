"""cache_frozen_prefix: conv5 on cached conv1-4 outputs equals the full forward."""

from __future__ import annotations

import pytest
import torch

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.training.feature_cache import PrefixCache, TrainEncoder, refresh_descriptors
from test_training_utils import make_tiny_set, tiny_model


def test_prefix_cache_equals_full_forward(tmp_path):
    ds = make_tiny_set(tmp_path / "img", n=3)
    paths = list(ds.queries)
    model = tiny_model(scales="1,2")
    full = TrainEncoder(model, paths)
    exact = PrefixCache(paths, model.config.resize, dtype="float32")
    exact.build(model, progress=False, file=tmp_path / "p.pt")
    cached = TrainEncoder(model, paths, exact)
    idx = [0, 2, 1]
    a = full.descriptors(idx)
    b = cached.descriptors(idx)
    assert torch.allclose(a, b, atol=1e-6)
    b.sum().backward()  # gradient reaches conv5
    assert model.encoder.features[28].weight.grad is not None
    assert model.encoder.features[21].weight.grad is None
    half = PrefixCache(paths, model.config.resize, dtype="float16")
    half.build(model, progress=False)
    assert torch.allclose(a, TrainEncoder(model, paths, half).descriptors(idx), atol=2e-3)
    # the mining cache built both ways agrees too
    r1 = refresh_descriptors(full, progress=False).astype("float32")
    r2 = refresh_descriptors(cached, progress=False).astype("float32")
    assert abs(r1 - r2).max() < 2e-3
    reloaded = PrefixCache(paths, model.config.resize, dtype="float32")
    reloaded.build(model, progress=False, file=tmp_path / "p.pt")  # from the file
    assert torch.equal(reloaded.levels["1"], exact.levels["1"])


def test_prefix_refuses_trainable_prefix(tmp_path):
    ds = make_tiny_set(tmp_path / "img", n=2)
    model = tiny_model(trainable="conv4+conv5")
    with pytest.raises(MRNetVLADError, match="trainable: conv5"):
        PrefixCache(list(ds.queries), model.config.resize).build(model, progress=False)
