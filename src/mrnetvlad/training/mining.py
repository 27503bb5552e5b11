"""Weakly supervised triplet mining from positions (NetVLAD's recipe, paper section IV-B).

Small composable parts, each testable on its own:

* :func:`radius_neighbours` — potential positives (within ``pos_radius``) and the complement
  of the non-negatives (everything within ``neg_radius`` is never a negative), from positions
  with a :class:`scipy.spatial.cKDTree`.
* :class:`BestPositiveSelector` — the positive nearest the query in the *current* features.
* :class:`HardNegativeSelector` — of the candidate negatives (``num_neg_samples`` sampled plus
  the query's cached hard negatives), keep the ``num_negatives`` nearest that violate the margin.
* :class:`HardNegativeCache` — each query's last hard negatives. It lives in the trainer (not in
  DataLoader workers, where the reference loses it), survives feature-cache refreshes and
  epochs, and is saved in checkpoints (``state_dict`` holds only tensors).
* :class:`TripletMiner` — the three together.

Distance convention (the NetVLAD reference, Nanne/pytorch-NetVlad): *plain* Euclidean distance
between L2-normalised descriptors, and the paper's margin g = 0.1 is applied as ``sqrt(g)``
(the reference's ``nn.TripletMarginLoss(margin=margin**0.5, p=2)`` and its mining test
``dNeg < dPos + margin**0.5``). ``distance="squared"`` uses squared distances with margin g.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from mrnetvlad.errors import MRNetVLADError


@dataclass
class MiningConfig:
    """Settings of triplet mining (paper: 10 m, 25 m, 1000 samples, 10 negatives, g=0.1)."""

    pos_radius: float = 10.0
    neg_radius: float = 25.0
    num_neg_samples: int = 1000
    num_negatives: int = 10
    margin: float = 0.1
    distance: str = "plain"  # "plain" (reference: margin sqrt(g)) or "squared" (margin g)

    def validate(self) -> None:
        if self.pos_radius < 0 or self.neg_radius < self.pos_radius:
            raise MRNetVLADError(
                f"mining: need 0 <= pos_radius <= neg_radius, got {self.pos_radius}, {self.neg_radius}"
            )
        if self.num_negatives < 1 or self.num_neg_samples < 1:
            raise MRNetVLADError("mining: num_negatives and num_neg_samples must be >= 1")
        if self.distance not in ("plain", "squared"):
            raise MRNetVLADError(f"mining.distance: expected plain or squared, got {self.distance!r}")
        if not (0 <= self.margin < math.inf):  # inf: an infinite loss, and "Infinity" in history.json (not JSON)
            raise MRNetVLADError(f"mining.margin: expected a finite number >= 0, got {self.margin}")


def effective_margin(margin: float, distance: str) -> float:
    """The margin on the distance actually used: ``sqrt(g)`` for plain, ``g`` for squared."""
    return math.sqrt(margin) if distance == "plain" else margin


def _positions(p: np.ndarray, what: str) -> np.ndarray:
    arr = np.asarray(p, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or not np.isfinite(arr).all():
        raise MRNetVLADError(f"mining: {what} positions must be a finite (N, d) array, got shape {arr.shape}")
    return arr


def radius_neighbours(
    query_positions: np.ndarray, db_positions: np.ndarray, pos_radius: float, neg_radius: float
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per query: database indices within ``pos_radius`` (potential positives, sorted) and
    within ``neg_radius`` (never negatives, sorted)."""
    q = _positions(query_positions, "query")
    d = _positions(db_positions, "database")
    if q.shape[1] != d.shape[1]:
        raise MRNetVLADError(f"mining: query positions are {q.shape[1]}-D, database {d.shape[1]}-D")
    tree = cKDTree(d)
    pos = [np.sort(np.asarray(r, dtype=np.int64)) for r in tree.query_ball_point(q, r=pos_radius)]
    near = [np.sort(np.asarray(r, dtype=np.int64)) for r in tree.query_ball_point(q, r=neg_radius)]
    return pos, near


def feature_distances(query: np.ndarray, candidates: np.ndarray, distance: str = "plain") -> np.ndarray:
    """Euclidean (``plain``) or squared distances from one query vector to (N, dim) rows."""
    q = np.asarray(query, dtype=np.float32)
    c = np.asarray(candidates, dtype=np.float32)
    sq = np.maximum(((c - q[None, :]) ** 2).sum(axis=1), 0.0)
    return np.sqrt(sq) if distance == "plain" else sq


class BestPositiveSelector:
    """The potential positive nearest the query in the current feature space."""

    def __init__(self, distance: str = "plain") -> None:
        self.distance = distance

    def __call__(self, q_feat: np.ndarray, db_feats: np.ndarray, positives: np.ndarray) -> tuple[int, float]:
        d = feature_distances(q_feat, db_feats[positives], self.distance)
        j = int(np.argmin(d))
        return int(positives[j]), float(d[j])


class HardNegativeSelector:
    """The ``k`` nearest candidates that violate the margin: ``d(q, n) < d(q, p) + m``."""

    def __init__(self, k: int = 10, margin: float = math.sqrt(0.1), distance: str = "plain") -> None:
        self.k, self.margin, self.distance = k, margin, distance

    def __call__(self, q_feat: np.ndarray, db_feats: np.ndarray, candidates: np.ndarray, d_pos: float) -> np.ndarray:
        if candidates.size == 0:
            return candidates
        d = feature_distances(q_feat, db_feats[candidates], self.distance)
        order = np.argsort(d, kind="stable")
        violating = order[d[order] < d_pos + self.margin]
        return candidates[violating[: self.k]].astype(np.int64)


class HardNegativeCache:
    """Each query's hard negatives from its last mining, kept across refreshes and epochs."""

    def __init__(self) -> None:
        self._store: dict[int, np.ndarray] = {}

    def get(self, query: int) -> np.ndarray:
        """The cached negatives of ``query`` (empty if none)."""
        return self._store.get(int(query), np.zeros(0, dtype=np.int64))

    def set(self, query: int, negatives: np.ndarray) -> None:
        self._store[int(query)] = np.asarray(negatives, dtype=np.int64).copy()

    def __len__(self) -> int:
        return len(self._store)

    def __contains__(self, query: int) -> bool:
        return int(query) in self._store

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Tensors only (loadable with ``torch.load(weights_only=True)``)."""
        keys = sorted(self._store)
        lengths = [len(self._store[k]) for k in keys]
        values = np.concatenate([self._store[k] for k in keys]) if keys else np.zeros(0, dtype=np.int64)
        return {
            "queries": torch.tensor(keys, dtype=torch.int64),
            "lengths": torch.tensor(lengths, dtype=torch.int64),
            "values": torch.from_numpy(values.astype(np.int64)),
        }

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        keys = state["queries"].tolist()
        lengths = state["lengths"].tolist()
        values = state["values"].numpy()
        self._store = {}
        start = 0
        for k, n in zip(keys, lengths):
            self._store[int(k)] = values[start : start + n].astype(np.int64).copy()
            start += n


@dataclass
class Triplet:
    """One query's training tuple (indices into the query and database sets)."""

    query: int
    positive: int
    negatives: np.ndarray


class TripletMiner:
    """GPS-supervised triplet mining with a persistent hard-negative cache.

    Args:
        query_positions: (Nq, d) positions of the training queries.
        db_positions: (Ndb, d) positions of the training database.
        config: :class:`MiningConfig`.
        cache: a :class:`HardNegativeCache` (the trainer owns it; one is made if None).
    """

    def __init__(
        self,
        query_positions: np.ndarray,
        db_positions: np.ndarray,
        config: MiningConfig | None = None,
        cache: HardNegativeCache | None = None,
    ) -> None:
        self.config = config or MiningConfig()
        self.config.validate()
        self.num_db = len(db_positions)
        self.positives, near = radius_neighbours(
            query_positions, db_positions, self.config.pos_radius, self.config.neg_radius
        )
        everything = np.arange(self.num_db, dtype=np.int64)
        self.negatives = [np.setdiff1d(everything, n, assume_unique=True) for n in near]
        self.cache = cache if cache is not None else HardNegativeCache()
        margin = effective_margin(self.config.margin, self.config.distance)
        self.select_positive = BestPositiveSelector(self.config.distance)
        self.select_negatives = HardNegativeSelector(self.config.num_negatives, margin, self.config.distance)

    def trainable_queries(self) -> np.ndarray:
        """Queries with at least one potential positive and one negative (others are skipped)."""
        ok = [i for i, (p, n) in enumerate(zip(self.positives, self.negatives)) if p.size and n.size]
        return np.asarray(ok, dtype=np.int64)

    def candidates(self, query: int, rng: np.random.Generator) -> np.ndarray:
        """``num_neg_samples`` random negatives plus the cached ones (unique, sorted)."""
        pool = self.negatives[query]
        take = min(self.config.num_neg_samples, pool.size)
        sample = rng.choice(pool, size=take, replace=False) if take < pool.size else pool
        return np.unique(np.concatenate([sample.astype(np.int64), self.cache.get(query)]))

    def mine(
        self, query: int, q_feats: np.ndarray, db_feats: np.ndarray, rng: np.random.Generator
    ) -> Triplet | None:
        """Mine one query against the current feature cache; None when nothing violates the
        margin (the query is skipped, as in the reference). Updates the hard-negative cache."""
        if self.positives[query].size == 0:
            return None
        q = np.asarray(q_feats[query], dtype=np.float32)
        pos, d_pos = self.select_positive(q, db_feats, self.positives[query])
        cand = self.candidates(query, rng)
        neg = self.select_negatives(q, db_feats, cand, d_pos)
        if neg.size == 0:
            return None
        self.cache.set(query, neg)
        return Triplet(int(query), pos, neg)
