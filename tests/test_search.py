"""faiss search: exact results, chunking, float16, clamping, compressed index."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import mrnetvlad.retrieval.search as search_mod
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.retrieval.search import resolve_index_config, search, search_with_info


def _data(n_db=400, n_q=50, dim=32, seed=0):
    rng = np.random.default_rng(seed)
    db = rng.standard_normal((n_db, dim)).astype(np.float32)
    q = db[rng.integers(0, n_db, n_q)] + 0.05 * rng.standard_normal((n_q, dim)).astype(np.float32)
    return db, q


def _brute(db, q, k):
    dbn = db / np.linalg.norm(db, axis=1, keepdims=True)
    qn = q / np.linalg.norm(q, axis=1, keepdims=True)
    s = qn.astype(np.float64) @ dbn.astype(np.float64).T  # small test arrays only
    idx = np.argsort(-s, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(s, idx, axis=1), idx


def test_exact_matches_brute_force():
    db, q = _data()
    sims, idx = search(db, q, 10)
    assert sims.dtype == np.float32 and idx.dtype == np.int64 and idx.shape == (50, 10)
    ref_s, ref_i = _brute(db, q, 10)
    np.testing.assert_allclose(sims, ref_s, atol=1e-5)
    assert (idx[:, 0] == ref_i[:, 0]).all()
    assert np.all(np.diff(sims, axis=1) <= 1e-6)  # best first


def test_chunking_and_float16_never_expand_whole_database(monkeypatch):
    db, q = _data(n_db=300, n_q=40)
    calls = []
    real_blocks, real_norm = search_mod.database_blocks, search_mod.normalize_chunk

    def spy_blocks(database, inverses):
        for s, xb, inverse in real_blocks(database, inverses):
            calls.append(("database", len(xb), database.dtype, xb.dtype))
            yield s, xb, inverse

    def spy_norm(x, label="descriptors"):
        calls.append((label, x.shape[0], x.dtype, np.float32))
        return real_norm(x, label)

    monkeypatch.setattr(search_mod, "database_blocks", spy_blocks)
    monkeypatch.setattr(search_mod, "normalize_chunk", spy_norm)
    monkeypatch.setattr(search_mod, "BLOCK_ROWS", (8, 16384))
    monkeypatch.setattr(search_mod, "BLOCK_BYTES", 50 * 32 * 4)  # 50 rows of 32 float32
    s16, i16 = search(db.astype(np.float16), q.astype(np.float16), 5, chunk_size=16)
    assert max(n for lbl, n, *_ in calls if lbl == "database") == 50
    assert max(n for lbl, n, *_ in calls if lbl == "query") == 16
    assert sum(n for lbl, n, *_ in calls if lbl == "database") == 300 * 3  # once per query chunk
    assert all(src == np.float16 and dst == torch.float32 for lbl, _, src, dst in calls if lbl == "database")
    s32, i32 = search(db, q, 5, chunk_size=1000)
    assert (i16[:, 0] == i32[:, 0]).mean() > 0.95
    np.testing.assert_allclose(s16, s32, atol=5e-3)
    ref_s, ref_i = _brute(db, q, 5)
    np.testing.assert_allclose(s32, ref_s, atol=1e-5)
    assert (i32 == ref_i).mean() > 0.99


def test_exact_search_ties_huge_norms_and_zero_rows():
    db, q = _data(n_db=40, n_q=6, dim=16)
    db[7] = db[3]  # an exact duplicate: the lower index first
    db[11] = 0.0
    db[20] *= 1e18  # normalised before the product (no float32 overflow)
    q[0] = db[3]
    q[1] = db[20] / 1e18
    sims, idx = search_mod.exact_search(db, q, 40)
    assert idx[0, :2].tolist() == [3, 7] and sims[0, 0] == sims[0, 1]
    assert idx[1, 0] == 20 and abs(sims[1, 0] - 1.0) < 1e-5
    assert np.isfinite(sims).all() and set(idx[2].tolist()) == set(range(40))
    assert all(sims[r, list(idx[r]).index(11)] == 0.0 for r in range(6))


def test_k_is_clamped_to_database():
    db, q = _data(n_db=7, n_q=3)
    sims, idx = search(db, q, 100)
    assert idx.shape == (3, 7)
    assert sorted(idx[0].tolist()) == list(range(7))


def test_zero_vector_and_errors():
    db, q = _data(n_db=20, n_q=2, dim=8)
    db[3] = 0.0
    sims, _ = search(db, q, 20)
    assert np.isfinite(sims).all()
    with pytest.raises(MRNetVLADError, match="dimension"):
        search(db, q[:, :4], 5)
    bad = q.copy()
    bad[0, 0] = np.nan
    with pytest.raises(MRNetVLADError, match="non-finite"):
        search(db, bad, 5)
    with pytest.raises(MRNetVLADError, match="2-D"):
        search(db[0], q, 5)
    with pytest.raises(MRNetVLADError, match="k must be"):
        search(db, q, 0)


def test_compressed_index_records_params():
    db, q = _data(n_db=1200, n_q=30, dim=16)
    sims, idx, info = search_with_info(db, q, 5, index="IVF8,PQ4x4", index_params={"nprobe": 8})
    assert info["factory"] == "IVF8,PQ4x4" and info["nprobe"] == 8 and info["k"] == 5
    assert info["train_size"] == 1200 and info["metric"] == "inner_product"
    exact = search(db, q, 1)[1][:, 0]
    assert (idx[:, :5] == exact[:, None]).any(axis=1).mean() >= 0.8


def test_resolve_ivfpq_auto_config():
    cfg = resolve_index_config("ivfpq", 1_000_000, 4096)
    assert cfg["factory"] == "IVF4000,PQ64x8" and cfg["nprobe"] == 32
    small = resolve_index_config("ivfpq", 2000, 100)
    assert small["factory"].startswith("IVF51,") and small["factory"].endswith("x5")
    assert resolve_index_config("flat", 10, 4)["factory"] == "Flat"
    with pytest.raises(MRNetVLADError, match="unknown parameter"):
        resolve_index_config("ivfpq", 100, 8, {"bogus": 1})
    with pytest.raises(MRNetVLADError, match="must divide"):
        resolve_index_config("ivfpq", 100, 8, {"m": 3})
    # settings exact search would drop (it probes no lists, re-ranks and trains nothing) are refused
    with pytest.raises(MRNetVLADError, match=r"exact search takes no k_factor, nprobe, so --index-param k_factor=2 "
                                             r"--index-param nprobe=4 is not used"):
        resolve_index_config("flat", 100, 8, {"nprobe": 4, "k_factor": 2})
    db = np.random.default_rng(0).standard_normal((64, 8)).astype(np.float32)
    with pytest.raises(MRNetVLADError, match="nprobe applies only to an IVF index"):  # was set in a try/except: pass
        search_with_info(db, db[:2], 3, index="HNSW8", index_params={"nprobe": 4})


def test_resolve_ivfpq_refine_config():
    cfg = resolve_index_config("ivfpq-refine", 1_000_000, 4096)
    assert cfg["factory"] == "PCA256,IVF4000,PQ128x4fs,Refine(SQfp16)"
    assert cfg["nprobe"] == 64 and cfg["k_factor"] == 2.0
    small = resolve_index_config("ivfpq-refine", 2000, 64, {"refine": "SQ8", "k_factor": 4})
    assert small["factory"] == "IVF51,PQ32x4fs,Refine(SQ8)"  # no PCA sketch when dim <= 256
    assert small["nprobe"] == 51 and small["k_factor"] == 4.0
    assert resolve_index_config("ivfpq", 2000, 64)["k_factor"] is None
    with pytest.raises(MRNetVLADError, match="refine='PQ8'"):
        resolve_index_config("ivfpq-refine", 2000, 64, {"refine": "PQ8"})
    with pytest.raises(MRNetVLADError, match="sketch_dim=128 must be in 1..64"):
        resolve_index_config("ivfpq-refine", 2000, 64, {"sketch_dim": 128})
    with pytest.raises(MRNetVLADError, match="must divide the sketch dimension 32"):
        resolve_index_config("ivfpq-refine", 2000, 64, {"sketch_dim": 32, "m": 5})


def _clustered(n_db=6000, n_q=200, dim=320, seed=0):
    """Unit vectors around 300 centres (anisotropic, like PCA'd descriptors); queries near rows."""
    rng = np.random.default_rng(seed)
    scale = (1.0 / np.sqrt(1 + np.arange(dim))).astype(np.float32)
    centres = rng.standard_normal((300, dim)).astype(np.float32) * scale
    db = centres[rng.integers(0, 300, n_db)] + 0.3 * rng.standard_normal((n_db, dim)).astype(np.float32) * scale
    q = db[rng.integers(0, n_db, n_q)] + 0.1 * rng.standard_normal((n_q, dim)).astype(np.float32) * scale
    return db, q


def test_ivfpq_refine_keeps_the_exact_order():
    db, q = _clustered()
    exact_sims, exact = search(db, q, 10)
    sims, idx, info = search_with_info(db, q, 10, index="ivfpq-refine", index_params={"sketch_dim": 64})
    assert info["factory"] == "PCA64,IVF153,PQ32x4fs,Refine(SQfp16)" and info["k_factor"] == 2.0
    assert idx.shape == (len(q), 10)
    assert (idx[:, 0] == exact[:, 0]).mean() >= 0.97
    # re-ranked similarities are those of the float16 vectors: within 1e-2 of the exact ones
    same = idx[:, 0] == exact[:, 0]
    assert np.abs(sims[same, 0] - exact_sims[same, 0]).max() < 1e-2
    # without the re-ranking stage the same PQ codes rank worse: the refine stage does the work
    _, pq_only = search(db, q, 10, index="PCA64,IVF153,PQ32x4fs", index_params={"nprobe": 64})
    assert (pq_only[:, 0] == exact[:, 0]).mean() < (idx[:, 0] == exact[:, 0]).mean()


def test_k_factor_needs_a_refine_index():
    db, q = _data(n_db=1200, n_q=5, dim=16)
    with pytest.raises(MRNetVLADError, match="k_factor applies only"):
        search(db, q, 5, index="IVF8,PQ4x4", index_params={"k_factor": 2})


def test_evaluate_passes_index_params(tmp_path):
    from mrnetvlad.data.dataset import Dataset
    from mrnetvlad.pipelines.evaluate import EvaluateConfig
    from mrnetvlad.pipelines.score import score_variant

    db, q = _clustered(n_db=3000, n_q=40)
    positives = [np.array([i]) for i in search(db, q, 1)[1][:, 0]]  # exact top-1 as ground truth
    ds = Dataset("t", [tmp_path / f"q{i}" for i in range(len(q))], [tmp_path / f"d{i}" for i in range(len(db))],
                 positives)
    conf = EvaluateConfig(index="ivfpq-refine", index_params={"nprobe": 20, "sketch_dim": 64}, top_k=5, bootstrap=0)
    run = score_variant(ds, "BR", q, db, conf)
    assert run.index_info["nprobe"] == 20 and run.index_info["factory"].startswith("PCA64,IVF")
    assert run.recalls["1"] >= 0.95


def test_parse_index_spec():
    from mrnetvlad.retrieval.search import parse_index_spec

    assert parse_index_spec("ivfpq-refine") == ("ivfpq-refine", {})
    assert parse_index_spec("IVF1024,SQ8@nprobe=16; k_factor=1.5;refine=SQ8") == (
        "IVF1024,SQ8", {"nprobe": 16, "k_factor": 1.5, "refine": "SQ8"})
    with pytest.raises(MRNetVLADError, match="expected KEY=VALUE"):
        parse_index_spec("ivfpq@nprobe")
    with pytest.raises(MRNetVLADError, match="no index name"):
        parse_index_spec("@nprobe=3")
