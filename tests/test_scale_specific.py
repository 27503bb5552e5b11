"""Scale-specific vocabularies (supplementary table "common_distrib_vocab"): each pyramid level
has its own K_l centres; per-level VLADs are intra-normalised, concatenated, L2-normalised."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from conftest import write_random_images
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.factory import load_checkpoint
from mrnetvlad.models.checkpoint import save_checkpoint
from mrnetvlad.models.config import ModelConfig
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.models.netvlad import ScaleSpecificNetVLAD
from mrnetvlad.pipelines.train import prepare_prefix
from mrnetvlad.training.clustering import ClusterConfig, build_vocabulary
from mrnetvlad.training.feature_cache import TrainEncoder
from mrnetvlad.training.mining import MiningConfig
from mrnetvlad.training.trainer import Trainer
from test_training_utils import init_vocabulary, make_tiny_set, tiny_model_config, tiny_train_config


def _oracle(pool: ScaleSpecificNetVLAD, levels: list[torch.Tensor | None]) -> torch.Tensor:
    """Per level: explicit (B, K, D, N) residuals to that level's centres; zeros when absent."""
    batch = next(f for f in levels if f is not None).shape[0]
    blocks = []
    for sub, feat in zip(pool.pools, levels):
        k, d = sub.num_clusters, sub.dim
        if feat is None:
            blocks.append(torch.zeros(batch, k, d, dtype=torch.float64))
            continue
        x = F.normalize(feat.double().flatten(2), dim=1)  # (B, D, N)
        w = sub.conv.weight.double().view(k, d)
        a = torch.softmax(torch.einsum("kd,bdn->bkn", w, x), dim=1)
        resid = x.unsqueeze(1) - sub.centroids.double().view(1, k, d, 1)  # (B, K, D, N)
        vlad = (resid * a.unsqueeze(2)).sum(-1)
        blocks.append(F.normalize(vlad, dim=2))
    return F.normalize(torch.cat(blocks, dim=1).flatten(1), dim=1)


def _random_pool(ks=(3, 2, 4), dim=8, base_index=0, seed=0) -> ScaleSpecificNetVLAD:
    torch.manual_seed(seed)
    pool = ScaleSpecificNetVLAD(list(ks), dim, base_index)
    with torch.no_grad():
        for sub in pool.pools:
            sub.conv.weight.normal_()
            sub.centroids.normal_()
    return pool


def test_forward_equals_per_level_oracle():
    pool = _random_pool()
    levels = [torch.randn(2, 8, 5, 6), torch.randn(2, 8, 3, 3), torch.randn(2, 8, 2, 1)]
    out = pool(levels)
    assert out.shape == (2, 9 * 8)
    assert torch.allclose(out.double(), _oracle(pool, levels), atol=1e-5)
    assert torch.allclose(out.norm(dim=1), torch.ones(2), atol=1e-5)
    # the base map alone (BR): the other levels give zero blocks, the size stays the same
    base = pool(levels[0])
    assert base.shape == out.shape
    assert torch.allclose(base.double(), _oracle(pool, [levels[0], None, None]), atol=1e-5)
    assert torch.count_nonzero(base[:, 3 * 8 :]) == 0
    # chosen levels by index, and None entries
    sub = pool([levels[2], levels[1]], indices=[2, 1])
    assert torch.allclose(sub.double(), _oracle(pool, [None, levels[1], levels[2]]), atol=1e-5)
    assert torch.allclose(pool([None, levels[1], levels[2]]), sub, atol=1e-6)
    # each block is its level's own MultiResNetVLAD residual sum (reused, not re-implemented)
    sums = pool.residual_sums(levels)
    assert torch.allclose(sums[:, 3:5], pool.pools[1].residual_sums([levels[1]]), atol=1e-6)
    with pytest.raises(MRNetVLADError):
        pool(levels[:2])  # two maps of three levels, no indices: ambiguous


def test_gradient_reaches_every_level():
    pool = _random_pool()
    levels = [torch.randn(2, 8, 4, 4, requires_grad=True) for _ in range(3)]
    (pool(levels) * torch.randn(2, 72)).sum().backward()
    for sub, feat in zip(pool.pools, levels):
        assert sub.conv.weight.grad is not None and sub.conv.weight.grad.abs().sum() > 0
        assert sub.centroids.grad is not None and sub.centroids.grad.abs().sum() > 0
        assert feat.grad.abs().sum() > 0


def _model(**kw) -> MRNetVLAD:
    torch.manual_seed(0)
    base = dict(num_clusters=5, scales="1,2", scale_clusters=[3, 2], resize=[64, 48], weights="random")
    base.update(kw)
    return MRNetVLAD(ModelConfig(**base))


def _with_random_centres(model: MRNetVLAD) -> MRNetVLAD:
    """Random centres as test values (describing refuses an unfitted vocabulary)."""
    for pool in model.pool.pools:
        pool.initialised.fill_(True)
    return model


def test_model_descriptor_sizes_and_norm():
    model = _with_random_centres(_model()).eval()
    assert isinstance(model.pool, ScaleSpecificNetVLAD) and model.scale_specific
    x = torch.rand(2, 3, 48, 64)
    with torch.no_grad():
        out = model.describe_batch(x, ("BR", "BR+MLR"))
        alone = model(x, "BR")
    for v in ("BR", "BR+MLR"):
        assert out[v].shape == (2, 5 * 512) == (2, model.descriptor_dim(v))
        assert torch.allclose(out[v].norm(dim=1), torch.ones(2), atol=1e-5)
    assert torch.allclose(out["BR"], alone, atol=1e-5)  # BR from the pyramid's base == BR alone
    assert torch.count_nonzero(out["BR"][:, 3 * 512 :]) == 0  # the level-2 block is empty for BR
    with pytest.raises(MRNetVLADError, match="BR\\+SPC"):
        model.describe_batch(x, ("BR+SPC",))
    with pytest.raises(MRNetVLADError, match="BR\\+SPC"):
        model.descriptor_dim("BR+SPC")
    with pytest.raises(MRNetVLADError, match="scale-specific"):
        model.pool.spc(torch.rand(1, 512, 3, 4))
    with pytest.raises(MRNetVLADError, match="tied"):
        model.set_scales("1,3")
    model.set_scales("1,2")  # the same pyramid is fine


def _images(tmp_path, n=5):
    return write_random_images(tmp_path, n)


def test_build_vocabulary_per_level_and_cache(tmp_path):
    paths = _images(tmp_path)
    conf = ClusterConfig(max_descriptors=200, min_per_image=20, niter=5, batch_size=3)
    a = _model()
    assert not bool(a.pool.initialised)
    alphas, _ = build_vocabulary(a, paths, conf, cache_file=tmp_path / "v.npz", progress=False)
    assert len(alphas) == 2 and all(np.isfinite(al) and al > 0 for al in alphas)
    assert bool(a.pool.initialised) and all(bool(p.initialised) for p in a.pool.pools)
    with np.load(tmp_path / "v.npz") as data:
        assert data["centroids_0"].shape == (3, 512) and data["centroids_1"].shape == (2, 512)
    # two vocabularies, fitted on different features
    assert not torch.allclose(a.pool.pools[0].centroids[:2], a.pool.pools[1].centroids)
    b = _model()
    with torch.no_grad():
        for p in b.pool.pools:
            p.centroids.zero_()
    alphas_b, _ = build_vocabulary(b, paths, conf, cache_file=tmp_path / "v.npz", progress=False)
    assert alphas_b == pytest.approx(alphas)
    for pa, pb in zip(a.pool.pools, b.pool.pools):
        assert torch.equal(pa.centroids, pb.centroids)
        assert torch.allclose(pa.conv.weight, pb.conv.weight)
    # a shared-vocabulary model with the same K does not take the scale-specific cache (nor replace it)
    shared = MRNetVLAD({"num_clusters": 5, "scales": "1,2", "resize": [64, 48], "weights": "random"})
    with pytest.raises(MRNetVLADError, match="fitted on other (encoder, )?scale_clusters"):
        build_vocabulary(shared, paths, conf, cache_file=tmp_path / "v.npz", progress=False)
    assert not bool(shared.pool.initialised)
    build_vocabulary(shared, paths, conf, cache_file=tmp_path / "shared.npz", progress=False)
    assert bool(shared.pool.initialised)


def test_checkpoint_round_trip(tmp_path):
    model = _model().eval()
    with torch.no_grad():
        for p in model.pool.pools:
            p.conv.weight.normal_()
            p.centroids.normal_()
            p.initialised.fill_(True)
    save_checkpoint(model, tmp_path / "m.pth")
    back = load_checkpoint(tmp_path / "m.pth").eval()
    assert back.config.scale_clusters == [3, 2] and isinstance(back.pool, ScaleSpecificNetVLAD)
    assert "pool.pools.1.centroids" in back.state_dict()
    x = torch.rand(1, 3, 48, 64)
    with torch.no_grad():
        for v in ("BR", "BR+MLR"):
            assert torch.equal(model(x, v), back(x, v))
    with pytest.raises(MRNetVLADError, match="tied"):
        load_checkpoint(tmp_path / "m.pth", overrides={"scales": "1,3"})
    with pytest.raises(MRNetVLADError, match="scale_clusters"):
        load_checkpoint(tmp_path / "m.pth", overrides={"scale_clusters": [4, 1]})


def test_training_step_with_prefix_cache(tmp_path):
    ds = make_tiny_set(tmp_path / "img", n=6)
    # a wide margin: with random weights every negative violates it, so every batch steps
    mining = MiningConfig(pos_radius=0.5, neg_radius=1.5, num_neg_samples=6, num_negatives=3, margin=1.0)
    conf = tiny_train_config(model=tiny_model_config(scales="1,2", scale_clusters=[3, 1], num_clusters=4), epochs=1,
                             mining=mining)
    torch.manual_seed(0)
    model = MRNetVLAD(conf.model)
    prefix = prepare_prefix(conf, model, [ds], progress=False)
    init_vocabulary(model, prefix, ds.database)
    assert bool(model.pool.initialised)
    before = [p.centroids.detach().clone() for p in model.pool.pools]
    trainer = Trainer(conf, model, ds, tmp_path / "out", prefix=prefix, progress=False)
    history = trainer.fit()
    assert history[0]["steps"] > 0 and np.isfinite(history[0]["loss"])
    for old, p in zip(before, model.pool.pools):  # every level's vocabulary trains
        assert not torch.equal(old, p.centroids)
    # the full-forward training descriptor equals the prefix-cache one
    full = TrainEncoder(model, list(ds.queries)[:2]).descriptors([0, 1])
    cached = trainer.encoder.descriptors([0, 1])
    assert full.shape == (2, 4 * 512) and torch.allclose(full, cached, atol=1e-5)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        (dict(scale_clusters=[3]), "one entry per pyramid level"),
        (dict(scale_clusters=[5, 0]), "positive"),
        (dict(scale_clusters=[3, 3]), "sum"),
        (dict(scales="gaussian:2", scale_clusters=[1, 1, 1, 2]), "stride"),
        (dict(scales="2,4"), "base level"),
        (dict(skip_small_levels=True), "skip_small_levels"),
    ],
)
def test_bad_configs(kw, match):
    with pytest.raises(MRNetVLADError, match=match):
        _model(**kw)


def test_random_resize_is_refused():
    conf = tiny_train_config(model=tiny_model_config(scale_clusters=[3, 1]), cache_frozen_prefix=False,
                             random_resize=[1, 2])
    with pytest.raises(MRNetVLADError, match="random_resize"):
        conf.validate()
    conf = tiny_train_config(model=tiny_model_config(scale_clusters=[3, 1]), test_scales="1-3")
    with pytest.raises(MRNetVLADError, match="test_scales"):
        conf.validate()
