"""Re-ranking candidates by their patches: mutual nearest neighbours and spatial consistency.

For each patch size (the patches of every level of that size together, matched across levels:
their centres are in base-resolution pixels), a query's and a candidate's patches are matched by
mutual nearest neighbours of their descriptors, and the matches are scored for spatial
consistency by one of the registered scorers:

* ``rapid`` — Patch-NetVLAD's rapid spatial scoring: the displacement of each match, in patch
  steps, against the mean displacement; ``sum((x_max - |dx - mean dx|)^2 + (y_max - |dy - mean
  dy|)^2) / num_query_patches``.
* ``ransac`` — the inliers of a homography (or affine map, ``model``) fitted with RANSAC on the
  matched centres, divided by the number of query patches; the inlier threshold is
  ``threshold`` patch steps (Patch-NetVLAD: 1.5 x 16 px at stride 1 for VGG-16).

Per-size scores of the K candidates are standardised (z-scores over the candidates, as
Patch-NetVLAD does) and fused with per-size weights, optionally with the global similarity
(``global_weight``), and the candidates sorted by the fused score. :func:`rerank_query` is the
whole step for one query (used by ``evaluate --rerank`` and by anything that ranks a query
online against cached patches).

Cost (``docs/patch_rerank.md``): the similarity products of a block of candidates (as many as fit ``BLOCK_ELEMENTS``) are one
float32 product whose inputs oneDNN rounds to bfloat16 (``matmul_dtype``; AMX on CPUs that have
it, float32 accumulation and output), the mutual nearest neighbours two NumPy reductions over
that block, and the RANSAC of all candidates of a size one batch (:mod:`.ransac`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.patches import PatchSet
from mrnetvlad.retrieval.precision import MATMUL_DTYPES, matmul_precision
from mrnetvlad.retrieval.ransac import GEOMETRIC_MODELS, ransac_counts, ransac_inliers

__all__ = ["GEOMETRIC_MODELS", "MATMUL_DTYPES", "SCORINGS", "MatchSettings", "SizeGroup", "candidate_scores", "fuse",
           "matmul_precision", "mutual_matches", "ransac_counts", "ransac_inliers", "rapid_score", "rerank_query",
           "size_groups", "standardise"]

#: Patch-NetVLAD's weights of its sizes 2, 5, 8 (``performance.ini``, ``patchweights2use``).
PATCH_NETVLAD_WEIGHTS = {2: 0.45, 5: 0.15, 8: 0.4}
#: Similarities per product block (float32: 12 MB). Candidates are stacked into one product until
#: their (Nc, Nq) matrices fill it: a block that stays in cache is read back by the two reductions
#: about twice as fast as one of 16 candidates (82 MB at 640x480; docs/patch_rerank.md, "Cost").
BLOCK_ELEMENTS = 3_000_000


@dataclass(frozen=True)
class MatchSettings:
    """How patches are matched and scored (the ``--rerank patches:`` keys of that name)."""

    scoring: str = "ransac"
    model: str = "homography"  # ransac: homography or affine
    threshold: float = 1.5  # ransac inlier distance, in patch steps (cell * patch stride) of the base level
    iterations: int = 256  # ransac hypotheses
    weights: dict[int, float] = field(default_factory=dict)  # per patch size; missing: Patch-NetVLAD's, else 1
    global_weight: float = 0.0
    seed: int = 0
    matmul_dtype: str = "bfloat16"  # the patch similarity products: bfloat16 or float32 (MATMUL_DTYPES)

    def weight(self, size: int) -> float:
        return float(self.weights.get(size, PATCH_NETVLAD_WEIGHTS.get(size, 1.0)))


@dataclass
class SizeGroup:
    """One patch size's patches of one image: descriptors, centres, the step between windows
    in base pixels (for the spatial scorers)."""

    descriptors: torch.Tensor
    centres: np.ndarray
    steps: np.ndarray


def size_groups(patches: PatchSet, sizes: Sequence[int], steps: dict[tuple[int, int], float]) -> list[SizeGroup]:
    """The patches of each size (all levels), with each patch's window step in base pixels
    (``steps[(size, level)]``)."""
    out = []
    for s in sizes:
        keep = patches.sizes == s
        lv = patches.levels[keep]
        levels, where = np.unique(lv, return_inverse=True)  # a look-up per level, not per patch
        out.append(SizeGroup(torch.from_numpy(np.ascontiguousarray(patches.descriptors[keep], dtype=np.float32)),
                             patches.centres[keep].astype(np.float64),
                             np.array([steps[(s, int(v))] for v in levels], dtype=np.float64)[where.reshape(-1)]))
    return out


def _mutual(block: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Mutual nearest neighbours of each (Nc, Nq) matrix of a (C, Nc, Nq) block of candidate x
    query similarities: (query indices ascending, candidate indices) of each candidate.

    Two reductions over the block, both along contiguous memory: each candidate patch's best
    query patch (``argmax``: the first of equal maxima) and each query patch's best value
    (``max``). A candidate patch j with best query patch i is mutual when S[j, i] is i's best
    value; of several such j for one i the first is kept, which is i's ``argmax``. This is
    exactly "i = argmax_i' S[j, i'] and j = argmax_j' S[j', i]" with first-index ties, except
    where distinct patch pairs have bit-identical similarities (equal descriptors give equal
    rows and are handled exactly)."""
    best_q = block.argmax(2)  # (C, Nc)
    value = np.take_along_axis(block, best_q[:, :, None], 2)[:, :, 0]
    q_best = block.max(1)  # (C, Nq)
    mutual = value == np.take_along_axis(q_best, best_q, 1)
    out = []
    for m, bq in zip(mutual, best_q, strict=True):
        cj = np.flatnonzero(m)
        qi, first = np.unique(bq[cj], return_index=True)  # the first candidate patch of each query patch
        out.append((qi, cj[first]))
    return out


def mutual_matches(sims: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours of a (Nq, Nc) similarity matrix: query and candidate indices."""
    if sims.shape[0] == 0 or sims.shape[1] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return _mutual(np.ascontiguousarray(torch.as_tensor(sims, dtype=torch.float32).numpy().T)[None])[0]


def rapid_score(q_xy: np.ndarray, c_xy: np.ndarray, step: np.ndarray, extent: np.ndarray, num_query: int) -> float:
    """Patch-NetVLAD's rapid spatial score of matched centres (larger: more consistent).

    Displacements are in patch steps of each match; ``extent`` the (x, y) span of the query's
    patch grid in the same steps (Patch-NetVLAD's ``xmax``, ``ymax``).
    """
    if len(q_xy) == 0:
        return 0.0
    d = (c_xy - q_xy) / step[:, None]
    r = np.abs(d - d.mean(0))
    return float((((extent[0] - r[:, 0]) ** 2) + ((extent[1] - r[:, 1]) ** 2)).sum() / num_query)


def _extent(group: SizeGroup) -> np.ndarray:
    """The (x, y) span of a patch grid in patch steps (Patch-NetVLAD's xmax, ymax)."""
    if len(group.centres) == 0:
        return np.zeros(2)
    span = group.centres.max(0) - group.centres.min(0)
    return span / group.steps.min()


def score_pair(q: SizeGroup, c: SizeGroup, qi: np.ndarray, ci: np.ndarray, settings: MatchSettings) -> float:
    """The spatial score of one size's mutual matches (query indices ``qi``, candidate ``ci``)."""
    nq = max(len(q.centres), 1)
    if settings.scoring == "rapid":
        return rapid_score(q.centres[qi], c.centres[ci], q.steps[qi], _extent(q), nq)
    inl = ransac_inliers(q.centres[qi], c.centres[ci], settings.threshold * q.steps[qi], settings.model,
                         settings.iterations, settings.seed)
    return float(inl.sum()) / nq


SCORINGS = ("ransac", "rapid")


def standardise(scores: np.ndarray) -> np.ndarray:
    """Z-scores of each column over the rows (a column with no spread scores 0)."""
    mean, std = scores.mean(0), scores.std(0)
    return np.where(std > 0, (scores - mean) / np.where(std > 0, std, 1.0), 0.0)


def fuse(per_size: np.ndarray, weights: Sequence[float], global_sims: np.ndarray | None = None,
         global_weight: float = 0.0) -> np.ndarray:
    """Weighted mean of the standardised per-size scores (K, S), plus ``global_weight`` times
    the standardised global similarity (1: patches and global count alike)."""
    w = np.asarray(weights, dtype=np.float64)
    if (w < 0).any() or not w.sum() > 0:  # a negative sum was taken as 1e-12: 1e12 times larger, reversed
        raise MRNetVLADError(f"fuse: weights {w.tolist()}: expected weights >= 0 with a positive sum")
    fused = standardise(per_size) @ (w / float(w.sum()))
    if global_sims is not None and global_weight:
        fused = fused + global_weight * standardise(np.asarray(global_sims, dtype=np.float64)[:, None])[:, 0]
    return fused


def _size_matches(qg: SizeGroup, groups: Sequence[SizeGroup]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Mutual matches of one size's query patches with each candidate's. Candidates with as many
    patches (images of one size) are matched a chunk at a time: one product writes their (Nc, Nq)
    similarity matrices, one after the other, into a reused buffer, then two reductions find
    every mutual match of the chunk."""
    empty = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    out: list[tuple[np.ndarray, np.ndarray]] = [empty] * len(groups)
    qd, nq = qg.descriptors.float(), len(qg.descriptors)
    order = sorted(range(len(groups)), key=lambda i: len(groups[i].descriptors))
    buf = None
    start = 0
    while start < len(order):
        n = len(groups[order[start]].descriptors)
        chunk = max(1, BLOCK_ELEMENTS // max(n * nq, 1))
        stop = start
        while stop < len(order) and stop - start < chunk and len(groups[order[stop]].descriptors) == n:
            stop += 1
        ids = order[start:stop]
        start = stop
        if not (n and nq):
            continue
        if buf is None or buf.numel() < len(ids) * n * nq:
            buf = torch.empty(len(ids) * n * nq)
        stacked = torch.from_numpy(np.concatenate([groups[i].descriptors.float().numpy() for i in ids]))
        sims = torch.mm(stacked, qd.T, out=buf[: len(ids) * n * nq].view(len(ids) * n, nq))
        for i, m in zip(ids, _mutual(sims.numpy().reshape(len(ids), n, nq)), strict=True):
            out[i] = m
    return out


def candidate_scores(query: list[SizeGroup], candidates: Sequence[list[SizeGroup]], settings: MatchSettings) -> np.ndarray:
    """(K, S) spatial scores of each candidate, per patch size: :func:`score_pair` of each
    candidate's mutual matches, the RANSAC of all candidates of a size run together."""
    k, s = len(candidates), len(query)
    out = np.zeros((k, s))
    for j, qg in enumerate(query):
        groups = [c[j] for c in candidates]
        with matmul_precision(settings.matmul_dtype):
            matches = _size_matches(qg, groups)
        if settings.scoring == "rapid":
            out[:, j] = [score_pair(qg, g, qi, ci, settings) for g, (qi, ci) in zip(groups, matches, strict=True)]
            continue
        pairs = [(qg.centres[qi], g.centres[ci], settings.threshold * qg.steps[qi])
                 for g, (qi, ci) in zip(groups, matches, strict=True)]
        out[:, j] = ransac_counts(pairs, settings.model, settings.iterations, settings.seed) / max(len(qg.centres), 1)
    return out


def rerank_query(query: list[SizeGroup], candidates: Sequence[list[SizeGroup]], settings: MatchSettings,
                 sizes: Sequence[int], global_sims: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Re-rank one query's candidates: ``(order, fused scores)``, ``order`` indexing
    ``candidates`` best first (stable: ties keep the global order)."""
    if settings.scoring not in SCORINGS:
        raise MRNetVLADError(f"rerank scoring {settings.scoring!r}: expected one of {', '.join(SCORINGS)}")
    if settings.matmul_dtype not in MATMUL_DTYPES:
        raise MRNetVLADError(f"rerank matmul_dtype {settings.matmul_dtype!r}: expected one of {', '.join(MATMUL_DTYPES)}")
    if not candidates:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    per_size = candidate_scores(query, candidates, settings)
    fused = fuse(per_size, [settings.weight(s) for s in sizes], global_sims, settings.global_weight)
    order = np.argsort(-fused, kind="stable")
    return order, fused[order]
