"""Recall@N from ranked predictions, the way the paper (and NetVLAD) computes it.

A query is correct at N when at least one of its first N predicted database entries is a
positive. Recall@N is the fraction of queries correct at N, over **all** queries.

Panorama de-duplication (Tokyo 24/7, ``db_group_size=12``): database entries are mapped to
places ``index // db_group_size``; each query's prediction list is reduced to its first
occurrence of every place (order kept), and N counts *places*, not crops. A prediction is
correct when its place holds any positive. The paper's released Tokyo predictions are already
one crop per panorama (100 distinct panoramas per query), so on them the de-duplication is a
no-op and N counts list positions; either ``db_group_size`` (1 or 12) reproduces the released
recalls exactly. Raw crop rankings must hold at least ``max(ns)`` distinct places in every row
(``evaluate`` retrieves ``top_k * db_group_size`` crops); a larger N is refused, not scored as a
lower bound (:func:`prediction_width`).

Queries without positives: by default (``no_positives="miss"``) they stay in the denominator
and are never correct, like the NetVLAD and Patch-NetVLAD evaluation code that divides by the
number of queries. None of the paper's released files has such a query (every Tokyo and Kudamm
query has >= 1 positive), so the choice cannot change a reproduced number; ``"exclude"`` drops
them from the denominator instead and ``"error"`` refuses to score.

Padding entries ``-1`` (a compressed index that found fewer than k candidates) are ignored.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mrnetvlad.data.dataset import positive_indices
from mrnetvlad.errors import MRNetVLADError

DEFAULT_NS: tuple[int, ...] = (1, 5, 10, 20, 50, 100)
NO_POSITIVES_POLICIES = ("miss", "exclude", "error")


def _rows(predictions: np.ndarray | Sequence[Sequence[int]]) -> list[np.ndarray]:
    if isinstance(predictions, np.ndarray):
        if predictions.ndim != 2:
            raise MRNetVLADError(f"predictions must be (num_queries, k), got shape {predictions.shape}")
        if predictions.dtype.kind not in "iu":
            raise MRNetVLADError(f"predictions must be integer database indices, got {predictions.dtype}")
        return list(predictions.astype(np.int64, copy=False))
    rows = []
    for i, r in enumerate(predictions):
        a = np.asarray(r)
        if a.size and a.dtype.kind not in "iu":
            raise MRNetVLADError(f"predictions of query {i} must be integer database indices")
        rows.append(a.astype(np.int64).reshape(-1))
    return rows


def _dedup_row(row: np.ndarray, group: int) -> tuple[np.ndarray, np.ndarray]:
    """(places in first-occurrence order, the position in ``row`` of each)."""
    valid = np.flatnonzero(row >= 0)
    places = row[valid] // group
    _, first = np.unique(places, return_index=True)
    first.sort()
    return places[first], valid[first]


def first_correct_rank(
    predictions: np.ndarray | Sequence[Sequence[int]],
    positives: Sequence[np.ndarray | Sequence[int]],
    db_group_size: int = 1,
) -> np.ndarray:
    """0-based rank of the first correct prediction of each query, ``-1`` if none is correct.

    Ranks count distinct places (``index // db_group_size``) in prediction order.
    """
    rows = _rows(predictions)
    if len(rows) != len(positives):
        raise MRNetVLADError(
            f"predictions have {len(rows)} queries but the ground truth has {len(positives)}"
        )
    if db_group_size < 1:
        raise MRNetVLADError(f"db_group_size must be >= 1, got {db_group_size}")
    out = np.full(len(rows), -1, dtype=np.int64)
    for q, (row, pos) in enumerate(zip(rows, positives, strict=True)):
        pos = positive_indices(pos, q)
        if not pos.size or not row.size:
            continue
        places, _ = _dedup_row(row, db_group_size)
        hit = np.flatnonzero(np.isin(places, np.unique(pos // db_group_size)))
        if hit.size:
            out[q] = hit[0]
    return out


def dedup_predictions(
    indices: np.ndarray,
    similarities: np.ndarray | None = None,
    db_group_size: int = 1,
    k: int | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Keep the best-ranked entry of each place per query (as the paper's Tokyo predictions).

    Returns ``(indices, similarities)`` of shape (Nq, k) (k defaults to the input width),
    padded with ``-1`` / ``-inf`` where a query has fewer distinct places.
    """
    indices = np.asarray(indices, dtype=np.int64)
    k = indices.shape[1] if k is None else int(k)
    out_i = np.full((indices.shape[0], k), -1, dtype=np.int64)
    out_s = None if similarities is None else np.full((indices.shape[0], k), -np.inf, dtype=np.float32)
    for q, row in enumerate(indices):
        _, where = _dedup_row(row, db_group_size)
        where = where[:k]
        out_i[q, : where.size] = row[where]
        if out_s is not None:
            out_s[q, : where.size] = similarities[q, where]
    return out_i, out_s


def recall_from_ranks(
    ranks: np.ndarray,
    ns: Sequence[int] = DEFAULT_NS,
    has_positives: np.ndarray | None = None,
    no_positives: str = "miss",
) -> dict[str, float]:
    """Recall@N from first-correct ranks (``-1`` = never correct); see module doc for policy."""
    ranks = np.asarray(ranks, dtype=np.int64)
    if no_positives not in NO_POSITIVES_POLICIES:
        raise MRNetVLADError(f"no_positives must be one of {NO_POSITIVES_POLICIES}, got '{no_positives}'")
    keep = np.ones(len(ranks), dtype=bool)
    if has_positives is not None and not np.all(has_positives):
        missing = np.flatnonzero(~np.asarray(has_positives))
        if no_positives == "error":
            raise MRNetVLADError(
                f"{missing.size} queries have no positives (first: query {int(missing[0])})"
            )
        if no_positives == "exclude":
            keep = np.asarray(has_positives, dtype=bool)
    denom = int(keep.sum())
    if denom == 0:
        raise MRNetVLADError("no queries to score")
    r = ranks[keep]
    out = {}
    for n in ns:
        n = int(n)
        if n < 1:
            raise MRNetVLADError(f"Recall@N needs N >= 1, got {n}")
        out[str(n)] = int(np.count_nonzero((r >= 0) & (r < n))) / denom
    return out


def prediction_width(predictions: np.ndarray | Sequence[Sequence[int]], db_group_size: int = 1) -> int:
    """Candidates per query of a ranking: its columns, or the longest row of a list of lists.
    With ``db_group_size`` > 1 N counts places, so the width is the fewest distinct places any
    query's row holds (100 crops of Tokyo's 12 per place may be only 9 places)."""
    if db_group_size > 1:
        return min((len(_dedup_row(np.asarray(row), db_group_size)[0]) for row in _rows(predictions)), default=0)
    if isinstance(predictions, np.ndarray) and predictions.ndim == 2:
        return int(predictions.shape[1])
    return max((len(row) for row in predictions), default=0)


def check_ns_within(width: int, ns: Sequence[int], db_group_size: int = 1) -> None:
    """Raise :class:`MRNetVLADError` unless every N of ``ns`` fits rankings of ``width``
    candidates (places where ``db_group_size`` > 1: :func:`prediction_width`), as a Recall@N
    past them would be a lower bound shown as a value."""
    too_big = [int(n) for n in ns if int(n) > width]
    if too_big:
        what = "candidates" if db_group_size <= 1 else f"distinct places (of {db_group_size} entries each)"
        raise MRNetVLADError(
            f"predictions hold {width} {what} per query; cannot compute Recall@{max(too_big)}"
        )


def recall_at_n(
    predictions: np.ndarray | Sequence[Sequence[int]],
    positives: Sequence[np.ndarray | Sequence[int]],
    ns: Sequence[int] = DEFAULT_NS,
    db_group_size: int = 1,
    no_positives: str = "miss",
) -> dict[str, float]:
    """Recall@N for each N in ``ns`` as ``{"1": 0.71, "5": 0.83, ...}`` (fractions).

    Args:
        predictions: (Nq, k) ranked database indices (best first), or a list of lists.
        positives: per query, the database indices that are correct.
        ns: the N values; each must be <= k (the prediction list length).
        db_group_size: database entries per place (12 for Tokyo 24/7); see module doc.
        no_positives: ``"miss"`` (default), ``"exclude"`` or ``"error"``; see module doc.
    """
    rows = _rows(predictions)
    check_ns_within(prediction_width(rows, db_group_size), ns, db_group_size)
    ranks = first_correct_rank(rows, positives, db_group_size)
    has_pos = np.array([np.asarray(p).size > 0 for p in positives], dtype=bool)
    return recall_from_ranks(ranks, ns, has_pos, no_positives)


def correct_at_n(ranks: np.ndarray, n: int) -> np.ndarray:
    """Boolean per query: correct within the first ``n`` (from :func:`first_correct_rank`)."""
    ranks = np.asarray(ranks)
    return (ranks >= 0) & (ranks < int(n))
