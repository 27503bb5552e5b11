"""Bootstrap intervals (coverage), paired differences, exact McNemar vs scipy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import binomtest

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.intervals import (
    bootstrap_recall_intervals,
    mcnemar_exact,
    paired_bootstrap_difference,
)


def test_bootstrap_coverage_on_bernoulli():
    """95% percentile intervals cover the true p in about 95% of repeated experiments."""
    rng = np.random.default_rng(123)
    p_true, nq, trials = 0.7, 300, 300
    covered = 0
    for t in range(trials):
        ranks = np.where(rng.random(nq) < p_true, 0, -1)
        lo, hi = bootstrap_recall_intervals(ranks, ns=(1,), n_boot=400, seed=t)["1"]
        covered += lo <= p_true <= hi
    assert 0.91 <= covered / trials <= 0.985


def test_interval_contains_estimate_and_is_seeded():
    rng = np.random.default_rng(0)
    ranks = rng.integers(-1, 20, size=200)
    a = bootstrap_recall_intervals(ranks, ns=(1, 5, 10), n_boot=2000, seed=7)
    b = bootstrap_recall_intervals(ranks, ns=(1, 5, 10), n_boot=2000, seed=7, chunk=37)
    c = bootstrap_recall_intervals(ranks, ns=(1, 5, 10), n_boot=2000, seed=8)
    assert a == b  # chunking does not change the resamples
    assert a != c
    for n in (1, 5, 10):
        est = np.mean((ranks >= 0) & (ranks < n))
        assert a[str(n)][0] <= est <= a[str(n)][1]
        assert a[str(n)][1] - a[str(n)][0] > 0
    # half-width close to the normal approximation 1.96 * sqrt(p(1-p)/n)
    p = np.mean((ranks >= 0) & (ranks < 5))
    assert (a["5"][1] - a["5"][0]) / 2 == pytest.approx(1.96 * np.sqrt(p * (1 - p) / 200), rel=0.15)


def test_paired_difference():
    rng = np.random.default_rng(1)
    ranks = rng.integers(-1, 10, size=300)
    same = paired_bootstrap_difference(ranks, ranks, ns=(1, 5), n_boot=500)
    assert same["1"] == {"difference": 0.0, "low": 0.0, "high": 0.0}
    better = np.where(rng.random(300) < 0.3, 0, ranks)  # B improved on 30% of queries
    d = paired_bootstrap_difference(better, ranks, ns=(1,), n_boot=2000)["1"]
    assert d["difference"] == pytest.approx(np.mean(better == 0) - np.mean(ranks == 0))
    assert 0 < d["low"] < d["difference"] < d["high"]
    with pytest.raises(MRNetVLADError, match="same queries"):
        paired_bootstrap_difference(ranks, ranks[:10])


@pytest.mark.parametrize("b,c,concordant", [(3, 10, 50), (0, 0, 20), (5, 5, 1), (40, 61, 100),
                                            (0, 7, 3), (700, 800, 10), (12, 1, 0)])
def test_mcnemar_matches_scipy_binomtest(b, c, concordant):
    a = np.array([1] * b + [0] * c + [1] * concordant, dtype=bool)
    bb = np.array([0] * b + [1] * c + [1] * concordant, dtype=bool)
    res = mcnemar_exact(a, bb)
    assert (res["a_only"], res["b_only"], res["discordant"]) == (b, c, b + c)
    expected = binomtest(b, b + c, 0.5, alternative="two-sided").pvalue if b + c else 1.0
    assert res["p_value"] == pytest.approx(expected, rel=1e-9, abs=1e-300)


def test_mcnemar_shape_mismatch():
    with pytest.raises(MRNetVLADError, match="paired"):
        mcnemar_exact(np.ones(3, bool), np.ones(4, bool))
