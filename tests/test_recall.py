"""Recall@N: exact reproduction of the paper's released numbers, panorama de-dup, policies."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mrnetvlad.data.common import positives_within_radius
from mrnetvlad.data.patchnetvlad import read_patchnetvlad_npz
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.reader import load_results
from mrnetvlad.evaluation.recall import (
    dedup_predictions,
    first_correct_rank,
    recall_at_n,
    recall_from_ranks,
)


def _paper_files(reference_dir):
    files = sorted((reference_dir / "paper-results").glob("**/*_recall.json"))
    with_preds = []
    for f in files:
        doc = json.loads(json.loads(f.read_text()))
        if "predictions" in doc:
            with_preds.append((f, doc))
    return files, with_preds


def test_hand_example():
    preds = np.array([[3, 1, 2], [0, 5, 4], [7, 8, 9]])
    pos = [np.array([2]), np.array([0, 1]), np.array([], dtype=np.int64)]
    r = recall_at_n(preds, pos, ns=(1, 2, 3))
    assert r == {"1": 1 / 3, "2": 1 / 3, "3": 2 / 3}
    assert list(first_correct_rank(preds, pos)) == [2, 0, -1]


def test_no_positive_policies():
    preds = np.array([[0, 1], [2, 3]])
    pos = [np.array([0]), np.array([], dtype=np.int64)]
    assert recall_at_n(preds, pos, ns=(1,))["1"] == 0.5  # default: counted as a miss
    assert recall_at_n(preds, pos, ns=(1,), no_positives="exclude")["1"] == 1.0
    with pytest.raises(MRNetVLADError, match="1 queries have no positives"):
        recall_at_n(preds, pos, ns=(1,), no_positives="error")


def test_errors_and_padding():
    preds = np.array([[-1, 4, 2], [1, -1, -1]])
    pos = [np.array([2]), np.array([1])]
    assert recall_at_n(preds, pos, ns=(1, 2, 3)) == {"1": 0.5, "2": 1.0, "3": 1.0}
    with pytest.raises(MRNetVLADError, match="cannot compute Recall@5"):
        recall_at_n(preds, pos, ns=(1, 5))
    with pytest.raises(MRNetVLADError, match="3 queries but the ground truth has 2"):
        recall_at_n(np.zeros((3, 3), dtype=np.int64), pos, ns=(1,))
    with pytest.raises(MRNetVLADError, match="integer"):
        recall_at_n(np.zeros((2, 3)), pos, ns=(1,))


def test_panorama_dedup_counts_places():
    # crops 0..11 = panorama 0, 12..23 = panorama 1, ...; positive: panorama 3 (crops 36..47)
    preds = np.array([[0, 1, 13, 2, 14, 40, 5]])
    pos = [np.arange(36, 48)]
    # by crops the positive is at rank 5; by panoramas: places 0, 1, 3 -> rank 2
    assert first_correct_rank(preds, pos, db_group_size=1)[0] == 5
    assert first_correct_rank(preds, pos, db_group_size=12)[0] == 2
    assert recall_at_n(preds, pos, ns=(3,), db_group_size=12)["3"] == 1.0
    assert recall_at_n(preds, pos, ns=(3,), db_group_size=1)["3"] == 0.0
    # a positive listed only as one crop still makes its whole panorama correct
    assert first_correct_rank(preds, [np.array([47])], db_group_size=12)[0] == 2
    idx, sims = dedup_predictions(preds, np.linspace(1, 0, 7)[None], db_group_size=12, k=4)
    assert idx.tolist() == [[0, 13, 40, -1]]
    assert sims[0, 3] == -np.inf and sims[0, 1] == pytest.approx(np.linspace(1, 0, 7)[2])
    # 7 crops are 3 places: R@5 would be a lower bound shown as a value
    with pytest.raises(MRNetVLADError, match=r"hold 3 distinct places \(of 12 entries each\) per query; cannot compute Recall@5"):
        recall_at_n(preds, pos, ns=(5,), db_group_size=12)


def test_evaluate_keeps_top_k_places_of_grouped_crops():
    """100 crops of 12 per place were scored as R@20..R@100 although they held about 13 places."""
    from types import SimpleNamespace

    from mrnetvlad.data.dataset import Dataset
    from mrnetvlad.pipelines.score import score_variant

    rng = np.random.default_rng(0)
    places, group, nq = 60, 12, 40
    base = rng.normal(size=(places, 16))
    db = np.repeat(base, group, 0) + 0.05 * rng.normal(size=(places * group, 16))
    truth = rng.integers(0, places, nq)
    q = base[truth] + 3 * rng.normal(size=(nq, 16))
    db, q = (x / np.linalg.norm(x, axis=1, keepdims=True) for x in (db, q))
    ds = Dataset("grouped", [f"q{i}" for i in range(nq)], [f"d{i}" for i in range(places * group)],
                 [np.arange(t * group, (t + 1) * group) for t in truth], db_group_size=group)
    run = score_variant(ds, "BR", q.astype(np.float32), db.astype(np.float32),
                        SimpleNamespace(top_k=20, index="flat", index_params={}, bootstrap=0, seed=0))
    order = np.argsort(-(q @ db.T).reshape(nq, places, group).max(2), 1)  # places by their best crop
    assert run.predictions.shape[1] == 20 * group and list(run.recalls) == ["1", "5", "10", "20"]
    for n, r in run.recalls.items():
        assert r == np.mean([truth[i] in order[i, :int(n)] for i in range(nq)]), n


def test_recall_from_ranks_monotone():
    rng = np.random.default_rng(0)
    ranks = rng.integers(-1, 30, size=500)
    r = recall_from_ranks(ranks, ns=range(1, 31))
    vals = [r[str(n)] for n in range(1, 31)]
    assert all(a <= b for a, b in zip(vals, vals[1:], strict=False))
    assert vals[-1] == np.mean(ranks >= 0)


@pytest.mark.realdata
def test_reproduces_every_released_recall_exactly(reference_dir):
    files, with_preds = _paper_files(reference_dir)
    assert len(with_preds) == 10  # 5 methods x {tokyo247, berlinKudamm}
    for f, doc in with_preds:
        n = len(doc["recalls"])
        groups = (1, 12) if f.name.startswith("tokyo247") else (1,)
        for g in groups:
            ours = recall_at_n(doc["predictions"], doc["gt"], ns=range(1, n + 1), db_group_size=g)
            assert [ours[str(i)] for i in range(1, n + 1)] == doc["recalls"], (f, g)  # exact
        run = load_results(f)
        assert run.num_queries == (315 if "tokyo" in f.name else 280)


@pytest.mark.realdata
def test_known_paper_numbers(reference_dir):
    run = load_results(reference_dir / "paper-results" / "10L_MR-NetVLAD" / "BR" / "tokyo247_recall.json")
    r = recall_at_n(run.predictions, run.positives, ns=(1, 5, 10), db_group_size=12)
    assert (round(100 * r["1"], 2), round(100 * r["5"], 2), round(100 * r["10"], 2)) == (61.59, 78.41, 81.59)
    assert r["1"] == 194 / 315


@pytest.mark.realdata
def test_tokyo_positives_from_npz_equal_paper_gt(reference_dir):
    utm_q, utm_db, thr = read_patchnetvlad_npz(reference_dir / "patchnetvlad-gt" / "tokyo247.npz")
    assert (len(utm_q), len(utm_db), thr) == (315, 75984, 25.0)
    ours = positives_within_radius(utm_q, utm_db, 25.0)
    run = load_results(reference_dir / "paper-results" / "10L_MR-NetVLAD" / "BR" / "tokyo247_recall.json")
    same = sum(np.array_equal(np.sort(a), np.sort(b)) for a, b in zip(ours, run.positives, strict=True))
    assert same == 315
    # the released predictions are one crop per panorama: 100 distinct panoramas per query
    assert all(np.unique(np.asarray(p) // 12).size == 100 for p in run.predictions)
