"""Uncertainty of Recall@N: bootstrap intervals, paired differences, exact McNemar test.

All bootstraps resample *queries* with replacement (the query set is the sample), use a seeded
:class:`numpy.random.Generator` and are vectorised: resamples are drawn ``chunk`` at a time as
an index matrix and scored with one ``take``/``sum``. Intervals are percentile intervals.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.recall import DEFAULT_NS, correct_at_n

DEFAULT_N_BOOT = 10_000
DEFAULT_CONFIDENCE = 0.95
# Bound on resamples x queries drawn at once (the index matrix and its gather).
_MAX_CHUNK_ELEMENTS = 4_000_000


def _correct_matrix(ranks: np.ndarray, ns: Sequence[int]) -> np.ndarray:
    ranks = np.asarray(ranks, dtype=np.int64).reshape(-1)
    if ranks.size == 0:
        raise MRNetVLADError("no queries to bootstrap")
    return np.stack([correct_at_n(ranks, n) for n in ns], axis=1).astype(np.int8)


def _check(n_boot: int, confidence: float, chunk: int) -> None:
    if n_boot < 1:
        raise MRNetVLADError(f"n_boot must be >= 1, got {n_boot}")
    if not 0.0 < confidence < 1.0:
        raise MRNetVLADError(f"confidence must be in (0, 1), got {confidence}")
    if chunk < 1:
        raise MRNetVLADError(f"chunk must be >= 1, got {chunk}")


def _bootstrap_means(
    matrices: Sequence[np.ndarray], n_boot: int, seed: int, chunk: int
) -> list[np.ndarray]:
    """Per matrix (Nq, m): (n_boot, m) column means over resampled rows (shared resamples)."""
    nq = matrices[0].shape[0]
    chunk = max(1, min(chunk, _MAX_CHUNK_ELEMENTS // nq))
    rng = np.random.default_rng(seed)
    outs = [np.empty((n_boot, m.shape[1]), dtype=np.float64) for m in matrices]
    for start in range(0, n_boot, chunk):
        b = min(chunk, n_boot - start)
        idx = rng.integers(0, nq, size=(b, nq))
        for mat, out in zip(matrices, outs, strict=True):
            out[start : start + b] = mat[idx].sum(axis=1, dtype=np.int64) / nq
    return outs


def bootstrap_recall_intervals(
    ranks: np.ndarray,
    ns: Sequence[int] = DEFAULT_NS,
    n_boot: int = DEFAULT_N_BOOT,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
    chunk: int = 500,
) -> dict[str, list[float]]:
    """Percentile bootstrap interval of each Recall@N.

    Args:
        ranks: first-correct rank per query (:func:`~mrnetvlad.evaluation.recall.first_correct_rank`,
            ``-1`` = never correct).
        ns: the N values.
        n_boot: bootstrap resamples.
        confidence: interval coverage (0.95 for 95%).
        seed: RNG seed (results are reproducible).
        chunk: resamples drawn at once (memory ~ chunk x num_queries x 8 bytes).

    Returns:
        ``{"1": [low, high], "5": [...], ...}`` as fractions.
    """
    _check(n_boot, confidence, chunk)
    (means,) = _bootstrap_means([_correct_matrix(ranks, ns)], n_boot, seed, chunk)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha], axis=0)
    return {str(int(n)): [float(lo[j]), float(hi[j])] for j, n in enumerate(ns)}


def paired_bootstrap_difference(
    ranks_a: np.ndarray,
    ranks_b: np.ndarray,
    ns: Sequence[int] = DEFAULT_NS,
    n_boot: int = DEFAULT_N_BOOT,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
    chunk: int = 500,
) -> dict[str, dict[str, float]]:
    """Recall@N of A minus B with a paired bootstrap interval (same resampled queries for both).

    Returns:
        ``{"1": {"difference": d, "low": lo, "high": hi}, ...}`` as fractions.
    """
    _check(n_boot, confidence, chunk)
    ca, cb = _correct_matrix(ranks_a, ns), _correct_matrix(ranks_b, ns)
    if ca.shape != cb.shape:
        raise MRNetVLADError(
            f"paired comparison needs the same queries: {ca.shape[0]} vs {cb.shape[0]} queries"
        )
    (diff_boot,) = _bootstrap_means([ca - cb], n_boot, seed, chunk)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(diff_boot, [alpha, 1.0 - alpha], axis=0)
    observed = (ca - cb).sum(axis=0) / ca.shape[0]
    return {
        str(int(n)): {"difference": float(observed[j]), "low": float(lo[j]), "high": float(hi[j])}
        for j, n in enumerate(ns)
    }


def mcnemar_exact(correct_a: np.ndarray, correct_b: np.ndarray) -> dict[str, float | int]:
    """Exact McNemar test of paired binary outcomes (e.g. correct at R@1 per query).

    Two-sided binomial test of the discordant pairs: ``b`` = A right and B wrong, ``c`` = A
    wrong and B right; under the null ``b ~ Binomial(b + c, 1/2)``. The p-value is
    ``min(1, 2 * P(X <= min(b, c)))`` computed with exact integer arithmetic.

    Returns:
        ``{"a_only": b, "b_only": c, "discordant": b + c, "p_value": p}``.
    """
    a = np.asarray(correct_a, dtype=bool).reshape(-1)
    b_arr = np.asarray(correct_b, dtype=bool).reshape(-1)
    if a.shape != b_arr.shape:
        raise MRNetVLADError(f"McNemar test needs paired outcomes: {a.size} vs {b_arr.size} queries")
    b = int(np.count_nonzero(a & ~b_arr))
    c = int(np.count_nonzero(~a & b_arr))
    n = b + c
    if n == 0:
        p = 1.0
    else:
        k = min(b, c)
        tail = sum(math.comb(n, i) for i in range(k + 1))
        p = min(1.0, 2 * tail / 2**n)  # int / int: correctly rounded even for huge n
    return {"a_only": b, "b_only": c, "discordant": n, "p_value": float(p)}


def paired_comparison(
    ranks_a: np.ndarray,
    ranks_b: np.ndarray,
    ns: Sequence[int] = DEFAULT_NS,
    n_boot: int = DEFAULT_N_BOOT,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
) -> dict:
    """Two runs on the same queries (first-correct ranks): ``difference``, the per-N paired
    bootstrap of A - B (:func:`paired_bootstrap_difference`), and ``mcnemar_r1``, the exact test
    of the queries right at R@1 in one run only (:func:`mcnemar_exact`)."""
    return {"difference": paired_bootstrap_difference(ranks_a, ranks_b, ns, n_boot, confidence, seed),
            "mcnemar_r1": mcnemar_exact(correct_at_n(ranks_a, 1), correct_at_n(ranks_b, 1))}
