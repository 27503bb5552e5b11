"""Scoring a ranking: Recall@N and its bootstrap intervals, the one way every command does it.

``evaluate``, ``demo``, ``table``, training's validation and test, and ``recall`` (re-scoring a
saved file) all call :func:`score_ranking`, so a file re-scored by ``recall`` gives back the
recalls and intervals it was written with.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mrnetvlad.evaluation.intervals import (
    DEFAULT_CONFIDENCE,
    DEFAULT_N_BOOT,
    bootstrap_recall_intervals,
)
from mrnetvlad.evaluation.recall import (
    DEFAULT_NS,
    check_ns_within,
    first_correct_rank,
    prediction_width,
    recall_from_ranks,
)

INTERVAL_METHOD = "percentile bootstrap over queries"


@dataclass
class Scores:
    """Recall@N of a ranking, with the first-correct rank of each query."""

    recalls: dict[str, float]  # {"1": 0.71, ...} fractions
    intervals: dict[str, list[float]]  # {"1": [low, high], ...}; empty without bootstrap
    ranks: np.ndarray  # (Nq,) int64, -1 where no prediction is correct

    @property
    def num_queries(self) -> int:
        return len(self.ranks)


def ns_within(k: int, ns: Sequence[int] = DEFAULT_NS) -> tuple[int, ...]:
    """The N of ``ns`` a ranking of ``k`` candidates can score (``(1,)`` when none fits)."""
    return tuple(int(n) for n in ns if int(n) <= max(1, k)) or (1,)


def interval_settings(n_boot: int, confidence: float = DEFAULT_CONFIDENCE, seed: int = 0) -> dict:
    """How the intervals were computed, for documents that report them."""
    return {"method": INTERVAL_METHOD, "confidence": confidence, "n_boot": int(n_boot), "seed": int(seed)}


def score_ranking(
    predictions: np.ndarray | Sequence[Sequence[int]],
    positives: Sequence[np.ndarray],
    ns: Sequence[int] = DEFAULT_NS,
    db_group_size: int = 1,
    n_boot: int = DEFAULT_N_BOOT,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
) -> Scores:
    """Recall@N (queries without positives count as misses) and percentile-bootstrap intervals.

    Args:
        predictions: (Nq, k) ranked database indices, best first (or a list of lists).
        positives: per query, the correct database indices.
        ns: the N values; each must be <= k.
        db_group_size: database entries per place (12 for Tokyo 24/7; see ``evaluation.recall``).
        n_boot: bootstrap resamples over queries; 0 skips the intervals.
        confidence, seed: of the bootstrap.
    """
    ns = [int(n) for n in ns]
    check_ns_within(prediction_width(predictions, db_group_size), ns, db_group_size)
    ranks = first_correct_rank(predictions, positives, db_group_size)
    recalls = recall_from_ranks(ranks, ns)
    intervals = bootstrap_recall_intervals(ranks, ns, n_boot, confidence, seed) if n_boot > 0 else {}
    return Scores(recalls, intervals, ranks)
