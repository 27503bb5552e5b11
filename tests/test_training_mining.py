"""Triplet mining: radii, best positive, the 10-hardest rule, and the persistent negative cache."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mrnetvlad.training.mining import (
    HardNegativeCache,
    HardNegativeSelector,
    MiningConfig,
    TripletMiner,
    radius_neighbours,
)
from mrnetvlad.training.trainer import Trainer
from test_training_utils import init_vocabulary, make_tiny_set, tiny_model, tiny_train_config


def test_radii_respected_on_synthetic_positions():
    rng = np.random.default_rng(0)
    q = rng.uniform(0, 200, (50, 2))
    d = rng.uniform(0, 200, (400, 2))
    miner = TripletMiner(q, d, MiningConfig(pos_radius=10, neg_radius=25))
    dist = np.linalg.norm(q[:, None] - d[None], axis=2)
    for i in range(len(q)):
        assert set(miner.positives[i]) == set(np.flatnonzero(dist[i] <= 10))
        assert set(miner.negatives[i]) == set(np.flatnonzero(dist[i] > 25))
        assert np.all(dist[i, miner.negatives[i]] > 25)
    pos, near = radius_neighbours(q, d, 10, 25)
    assert all(set(p) <= set(n) for p, n in zip(pos, near))


def _line_miner(num_db=40, **kw):
    q = np.zeros((1, 1))
    d = np.arange(num_db, dtype=float)[:, None]
    conf = MiningConfig(pos_radius=1.5, neg_radius=5, **kw)
    return TripletMiner(q, d, conf)


def test_best_positive_and_ten_hardest_violating():
    miner = _line_miner(num_neg_samples=1000)
    dim = 8
    qf = np.zeros((1, dim), np.float32)
    qf[0, 0] = 1
    db = np.zeros((40, dim), np.float32)
    db[0] = [0.9, 0.44, 0, 0, 0, 0, 0, 0]  # positive, d ~ 0.45
    db[1] = [0.0, 1.0, 0, 0, 0, 0, 0, 0]  # positive, farther
    # negatives 6..39 at increasing distance: d_k = 0.3 + 0.03 k; the margin rule is d < d_pos + sqrt(0.1)
    for j in range(6, 40):
        db[j, 0] = 1.0
        db[j, 2 + (j % 6)] = 0.3 + 0.03 * (j - 6)
    t = miner.mine(0, qf, db, np.random.default_rng(0))
    d_pos = np.linalg.norm(qf[0] - db[0])
    assert t.positive == 0
    dneg = np.linalg.norm(db[6:] - qf[0], axis=1)
    violating = np.arange(6, 40)[dneg < d_pos + np.sqrt(0.1)]
    assert len(violating) > 10
    assert list(t.negatives) == list(violating[np.argsort(dneg[violating - 6], kind="stable")][:10])
    assert list(miner.cache.get(0)) == list(t.negatives)


def test_no_violation_skips_query():
    miner = _line_miner()
    qf = np.zeros((1, 4), np.float32)
    qf[0, 0] = 1
    db = np.zeros((40, 4), np.float32)
    db[:, 1] = 1.0  # every negative at distance sqrt(2)
    db[0] = qf[0]  # positive at 0: sqrt(2) > 0 + sqrt(0.1)
    assert miner.mine(0, qf, db, np.random.default_rng(0)) is None


def test_cached_negatives_join_candidates():
    miner = _line_miner(num_neg_samples=2)
    miner.cache.set(0, np.array([30, 31]))
    cand = miner.candidates(0, np.random.default_rng(0))
    assert {30, 31} <= set(cand) and len(cand) <= 4
    sel = HardNegativeSelector(k=10, margin=0.5)
    assert sel(np.zeros(2), np.ones((40, 2)), np.array([], dtype=np.int64), 0.0).size == 0


def test_cache_state_dict_roundtrip():
    cache = HardNegativeCache()
    cache.set(3, np.array([5, 1, 9]))
    cache.set(0, np.array([2]))
    other = HardNegativeCache()
    other.load_state_dict(cache.state_dict())
    assert list(other.get(3)) == [5, 1, 9] and list(other.get(0)) == [2] and len(other) == 2
    assert all(torch.is_tensor(v) for v in cache.state_dict().values())


def test_cache_persists_across_refreshes_and_epochs(tmp_path):
    ds = make_tiny_set(tmp_path / "img", n=8)
    conf = tiny_train_config(epochs=2, cache_refresh=2, batch_queries=2, lr=1e-4)
    model = tiny_model()
    from mrnetvlad.pipelines.train import prepare_prefix

    prefix = prepare_prefix(conf, model, [ds], progress=False)
    init_vocabulary(model, prefix, ds.database)
    seen: list[dict] = []
    refreshes = []
    trainer = Trainer(conf, model, ds, tmp_path / "out", prefix=prefix, progress=False,
                      step_callback=lambda tr, s: seen.append({k: list(tr.neg_cache.get(k)) for k in range(8) if k in tr.neg_cache}))
    orig = trainer.refresh

    def counting_refresh():
        refreshes.append(len(trainer.neg_cache))
        return orig()

    trainer.refresh = counting_refresh
    cache_obj = trainer.neg_cache
    trainer.fit()
    assert len(refreshes) == 8  # 8 queries / 2 per refresh x 2 epochs
    assert refreshes == sorted(refreshes) and refreshes[-1] > 0  # never emptied by a refresh
    assert refreshes[4] > 0  # epoch 2 starts with epoch 1's negatives
    assert trainer.neg_cache is cache_obj and trainer.miner.cache is cache_obj
    # every entry of one step survives until it is re-mined
    for before, after in zip(seen, seen[1:]):
        assert set(before) <= set(after)
    from mrnetvlad.models.checkpoint import read_checkpoint

    saved = HardNegativeCache()
    saved.load_state_dict(read_checkpoint(tmp_path / "out" / "last.pth")["negative_cache"])
    assert {k: list(saved.get(k)) for k in range(8) if k in saved} == {
        k: list(cache_obj.get(k)) for k in range(8) if k in cache_obj}


def test_bad_radii_refused():
    from mrnetvlad.errors import MRNetVLADError

    with pytest.raises(MRNetVLADError, match="pos_radius"):
        MiningConfig(pos_radius=30, neg_radius=25).validate()
