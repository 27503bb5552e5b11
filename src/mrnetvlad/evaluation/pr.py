"""Precision-recall of place matches: may a match be *accepted*? (loop closure, localisation)

Definitions (those of the VPR tutorial of Schubert et al. 2023, ``evaluation/metrics.py``
``createPR`` / ``recallAt100precision``, taken to the limit of every threshold):

* **single-best-match**: each query proposes its best database match with that match's
  similarity; a proposal is *true* when the match is one of the query's positives. A threshold
  ``t`` accepts the proposals with similarity ``>= t``; precision = true accepted / accepted,
  recall = true accepted / queries that have at least one positive. The threshold is swept over
  every distinct proposal similarity, highest first; the curve starts at recall 0, precision 1.
* **multi-match**: every (query, database) pair of the full similarity matrix is a proposal,
  true when the pair is a positive; recall counts positive pairs.
* ``auc_pr``: area under precision over recall, trapezoid rule over the curve's points.
* ``recall_at_100_precision``: the largest recall of a point without a false accept (0 when the
  best-scored proposal is already wrong).
* precision at recall ``r``: the highest precision of a point whose recall is ``>= r``
  (``None`` when the curve never reaches ``r``).

:func:`threshold_for_precision` turns a target precision into an accept threshold: of the
accepted sets that reach the target, the one with the most recall and, among those, the fewest
false accepts; its threshold halfway between the last score it accepts and the first it rejects (the boundary score itself was rejected again by a map,
whose float16 descriptors give it in its last digits).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mrnetvlad.errors import MRNetVLADError

#: Recalls at which ``precision_at_recall`` is reported by default.
DEFAULT_PR_RECALLS: tuple[float, ...] = (0.5, 0.8, 0.9, 0.95)
#: At most this many curve points are stored in results files (the numbers use all of them).
MAX_CURVE_POINTS = 1000


@dataclass
class PRCurve:
    """A precision-recall curve: point 0 is (recall 0, precision 1, threshold +inf).

    ``true_accepts`` / ``false_accepts`` count the accepted proposals at each threshold.
    """

    recall: np.ndarray
    precision: np.ndarray
    threshold: np.ndarray
    true_accepts: np.ndarray
    false_accepts: np.ndarray
    num_positives: int
    matching: str = "single"


def pr_curve(scores: np.ndarray, is_true: np.ndarray, num_positives: int, matching: str = "single") -> PRCurve:
    """The curve of proposals ``scores`` (higher: more similar) labelled ``is_true``, with
    ``num_positives`` as the recall denominator; one point per distinct score."""
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    is_true = np.asarray(is_true, dtype=bool).reshape(-1)
    if scores.shape != is_true.shape:
        raise MRNetVLADError(f"precision-recall: {scores.size} scores but {is_true.size} labels")
    if scores.size and not np.isfinite(scores).all():
        raise MRNetVLADError("precision-recall: scores contain NaN or inf")
    order = np.argsort(-scores, kind="stable")
    s, t = scores[order], is_true[order]
    tp, fp = np.cumsum(t), np.cumsum(~t)
    last = np.flatnonzero(np.r_[s[1:] != s[:-1], True]) if s.size else np.zeros(0, dtype=np.int64)
    tp, fp = np.r_[0, tp[last]], np.r_[0, fp[last]]
    denom = max(int(num_positives), 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(tp + fp > 0, tp / np.maximum(tp + fp, 1), 1.0)
    return PRCurve(recall=tp / denom, precision=precision, threshold=np.r_[np.inf, s[last]],
                   true_accepts=tp.astype(np.int64), false_accepts=fp.astype(np.int64),
                   num_positives=int(num_positives), matching=matching)


def single_match_curve(best_similarity: np.ndarray, correct: np.ndarray, has_positive: np.ndarray | None = None) -> PRCurve:
    """Single-best-match curve: per query its best match's similarity and whether it is right.

    ``has_positive``: per query whether it has any positive (default: every query)."""
    correct = np.asarray(correct, dtype=bool)
    n_pos = int(np.count_nonzero(has_positive)) if has_positive is not None else len(correct)
    return pr_curve(best_similarity, correct, n_pos, "single")


def multi_match_curve(similarity: np.ndarray, positives: Sequence[np.ndarray]) -> PRCurve:
    """Multi-match curve over every pair of the (queries x database) ``similarity`` matrix."""
    sim = np.asarray(similarity)
    if sim.ndim != 2 or sim.shape[0] != len(positives):
        raise MRNetVLADError(f"precision-recall: similarity {sim.shape} does not fit {len(positives)} queries")
    gt = positive_mask(positives, sim.shape[1])
    return pr_curve(sim, gt, int(gt.sum()), "multi")


def positive_mask(positives: Sequence[np.ndarray], num_database: int) -> np.ndarray:
    """Boolean (queries x database) matrix of the positives."""
    gt = np.zeros((len(positives), num_database), dtype=bool)
    rows = np.repeat(np.arange(len(positives)), [len(p) for p in positives])
    cols = np.concatenate([np.asarray(p, dtype=np.int64) for p in positives]) if positives else np.zeros(0, dtype=np.int64)
    gt[rows, cols] = True
    return gt


def auc_pr(curve: PRCurve) -> float:
    """Area under precision over recall (trapezoid rule over the curve's points)."""
    r, p = curve.recall, curve.precision
    return float(np.sum(np.diff(r) * (p[1:] + p[:-1]) / 2.0))


def recall_at_100_precision(curve: PRCurve) -> float:
    """The largest recall reached without a false accept."""
    return float(curve.recall[curve.false_accepts == 0].max())


def precision_at_recall(curve: PRCurve, recall: float) -> float | None:
    """The highest precision of a point whose recall is ``>= recall`` (None: never reached)."""
    ok = curve.recall >= recall - 1e-12
    return float(curve.precision[ok].max()) if ok.any() else None


def check_target_precision(target: float) -> float:
    """Refuse a target precision outside (0, 1] with one line."""
    try:
        value = float(target)
    except (TypeError, ValueError):
        raise MRNetVLADError(f"target_precision: {target!r} is not a number in (0, 1]") from None
    if not (0.0 < value <= 1.0):
        raise MRNetVLADError(f"target_precision: {target!r} is outside (0, 1]")
    return value


#: Below the lowest score, where no lower one bounds the threshold: more than float16 storage
#: moves a cosine similarity (~1e-6 .. 1e-4).
LOWEST_MARGIN = 1e-3


def curve_threshold_for_precision(curve: PRCurve, target: float) -> tuple[float, float, float]:
    """``(threshold, recall, precision)`` of the smallest accepted set with the most recall whose
    precision is at least ``target``, the threshold halfway to the next lower score (to one :data:`LOWEST_MARGIN` below
    the lowest: half of it below); ``(inf, 0.0, 1.0)`` when none is (accept nothing)."""
    target = check_target_precision(target)
    ok = np.flatnonzero(curve.true_accepts >= target * (curve.true_accepts + curve.false_accepts) - 1e-9)
    ok = ok[ok > 0]  # point 0 accepts nothing
    if not ok.size:
        return math.inf, 0.0, 1.0
    last = int(ok.max())  # thresholds fall along the curve: the last point that qualifies recalls most
    # the strictest point of that recall: the false accepts after it add none (for loop closure each
    # one does harm; the largest set took them: 80% precision where 100% had the same recall)
    i = int(np.flatnonzero(curve.true_accepts == curve.true_accepts[last])[0])
    score = float(curve.threshold[i])
    below = float(curve.threshold[i + 1]) if i + 1 < len(curve.threshold) else score - LOWEST_MARGIN
    return (score + below) / 2, float(curve.recall[i]), float(curve.precision[i])


def threshold_for_precision(best_similarity: np.ndarray, correct: np.ndarray, target: float,
                            has_positive: np.ndarray | None = None) -> tuple[float, float]:
    """The accept threshold reaching precision ``target`` on these matches, and the recall there.

    ``best_similarity`` / ``correct``: per query its best match's similarity and whether that
    match is right. Accept a match when its similarity is ``>= threshold``; ``inf`` means no
    threshold reaches the target (accept nothing, recall 0). ``target`` must lie in (0, 1].
    """
    thr, rec, _ = curve_threshold_for_precision(single_match_curve(best_similarity, correct, has_positive), target)
    return thr, rec


def _thin(curve: PRCurve, max_points: int = MAX_CURVE_POINTS) -> np.ndarray:
    n = len(curve.recall)
    if n <= max_points:
        return np.arange(n)
    keep = set(np.linspace(0, n - 1, max_points - 1).round().astype(int).tolist())
    keep.add(int(np.flatnonzero(curve.false_accepts == 0).max()))  # the 100%-precision point
    return np.asarray(sorted(keep))


def _finite(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def pr_summary(curve: PRCurve, recalls: Sequence[float] = DEFAULT_PR_RECALLS, target_precision: float | None = None) -> dict:
    """The results-file fields of a curve: ``auc_pr``, ``recall_at_100_precision``,
    ``precision_at_recall``, ``accept_threshold`` (with a target) and ``pr_curve`` (thinned to
    :data:`MAX_CURVE_POINTS` points for drawing; the numbers use every point)."""
    keep = _thin(curve)
    out = {
        "auc_pr": auc_pr(curve),
        "recall_at_100_precision": recall_at_100_precision(curve),
        "precision_at_recall": {f"{r:g}": precision_at_recall(curve, r) for r in recalls},
    }
    if target_precision is not None:
        thr, rec, prec = curve_threshold_for_precision(curve, target_precision)
        out["accept_threshold"] = {"target_precision": float(target_precision), "threshold": _finite(thr),
                                   "recall": rec, "precision": prec}
    out["pr_curve"] = {
        "matching": curve.matching,
        "num_positives": curve.num_positives,
        "recall": [round(float(x), 6) for x in curve.recall[keep]],
        "precision": [round(float(x), 6) for x in curve.precision[keep]],
        "threshold": [_finite(round(float(x), 6)) for x in curve.threshold[keep]],
    }
    return out


def ranking_pr(ranks: np.ndarray, best_similarity: np.ndarray, positives: Sequence[np.ndarray],
               recalls: Sequence[float] = DEFAULT_PR_RECALLS, target_precision: float | None = None) -> dict:
    """:func:`pr_summary` of a ranking's single-best-match curve: ``ranks`` the first-correct
    rank per query (0: the best match is right), ``best_similarity`` the best match's score
    (NaN where a query has no match: never accepted)."""
    best = np.asarray(best_similarity, dtype=np.float64).copy()
    if np.isinf(best).any():  # taken for "no match", a right one counted wrong (AUC 0.8145 for 0.824)
        raise MRNetVLADError(f"best_similarity: {int(np.isinf(best).sum())} score(s) are infinite, expected finite "
                             "scores (NaN: a query without a match)")
    missing = np.isnan(best)
    if missing.any():  # below every real match, so accepted last and never right
        best[missing] = (best[~missing].min() if (~missing).any() else 0.0) - 1.0
    correct = (np.asarray(ranks) == 0) & ~missing
    has_pos = np.asarray([len(p) > 0 for p in positives])
    return pr_summary(single_match_curve(best, correct, has_pos), recalls, target_precision)
