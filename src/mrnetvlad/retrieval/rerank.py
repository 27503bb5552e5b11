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
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.patches import PatchSet

#: Patch-NetVLAD's weights of its sizes 2, 5, 8 (``performance.ini``, ``patchweights2use``).
PATCH_NETVLAD_WEIGHTS = {2: 0.45, 5: 0.15, 8: 0.4}
#: Candidates whose similarity matrices are built in one product (memory: a few 100 MB at 640x480).
CANDIDATE_CHUNK = 16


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
        out.append(SizeGroup(torch.from_numpy(np.ascontiguousarray(patches.descriptors[keep], dtype=np.float32)),
                             patches.centres[keep].astype(np.float64),
                             np.array([steps[(s, int(v))] for v in lv], dtype=np.float64)))
    return out


def mutual_matches(sims: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours of a (Nq, Nc) similarity matrix: query and candidate indices."""
    if sims.shape[0] == 0 or sims.shape[1] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    qi, ci = batch_mutual_matches(sims.unsqueeze(0))[0]
    return qi, ci


def batch_mutual_matches(sims: torch.Tensor) -> list[tuple[np.ndarray, np.ndarray]]:
    """Mutual nearest neighbours of each candidate of a (C, Nq, Nc) similarity block (C candidates
    with Nc patches each), from two reductions over the whole block."""
    fw = sims.max(2).indices  # (C, Nq): best candidate patch of each query patch
    bw = sims.max(1).indices  # (C, Nc): best query patch of each candidate patch
    q = torch.arange(sims.shape[1])
    mutual = bw.gather(1, fw) == q  # (C, Nq)
    return [(q[m].numpy(), f[m].numpy()) for m, f in zip(mutual, fw, strict=True)]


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


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (M, 3) arrays (``np.cross`` costs more in checks than in work here)."""
    return np.stack([u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1], u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
                     u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]], axis=1)


def _inverse3(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverses of (M, 3, 3) matrices by their adjugates, and which were invertible."""
    a, b, c = m[..., 0], m[..., 1], m[..., 2]  # columns
    rows = np.stack([_cross(b, c), _cross(c, a), _cross(a, b)], axis=1)  # adj(m), row by row
    det = (a * rows[:, 0]).sum(1)
    ok = np.abs(det) > 1e-12
    return rows / np.where(ok, det, 1.0)[:, None, None], ok


def _basis(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3, 3) projective maps taking e1, e2, e3, e1+e2+e3 onto each (M, 4, 2) point sample."""
    hom = np.concatenate([p, np.ones(p.shape[:2] + (1,))], axis=2)  # (M, 4, 3)
    cols = hom[:, :3].transpose(0, 2, 1)  # (M, 3, 3): the first three points as columns
    inv, ok = _inverse3(cols)
    lam = np.einsum("mij,mj->mi", inv, hom[:, 3])  # p4 = sum_i lam_i p_i
    return cols * lam[:, None, :], ok


def _homographies(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3, 3) homographies mapping each (M, 4, 2) ``src`` sample exactly onto ``dst`` (closed
    form: ``B A^-1`` with A, B the maps of the canonical frame), and which samples gave one."""
    a, ok_a = _basis(src)
    b, ok_b = _basis(dst)
    a_inv, ok_i = _inverse3(a)
    return b @ a_inv, ok_a & ok_b & ok_i


def _affines(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3, 3) affine maps of each (M, 3, 2) sample (``[u v 1] = T [x y 1]``), and which samples
    gave one."""
    s = np.concatenate([src, np.ones(src.shape[:2] + (1,))], axis=2).transpose(0, 2, 1)  # (M, 3, 3)
    d = np.concatenate([dst, np.ones(dst.shape[:2] + (1,))], axis=2).transpose(0, 2, 1)
    inv, ok = _inverse3(s)
    return d @ inv, ok


#: geometric model -> (points per hypothesis, batched solver)
GEOMETRIC_MODELS: dict[str, tuple[int, Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]]] = {
    "homography": (4, _homographies),
    "affine": (3, _affines),
}


def ransac_inliers(q_xy: np.ndarray, c_xy: np.ndarray, threshold: np.ndarray | float, model: str = "homography",
                   iterations: int = 256, seed: int = 0) -> np.ndarray:
    """Inlier mask of the best of ``iterations`` random minimal-sample fits of ``model`` mapping
    the candidate's matched centres onto the query's (re-projection error <= ``threshold`` px,
    per match or one value). Fewer matches than a minimal sample: no inliers.

    Every hypothesis is solved in closed form and scored in a few batched array operations."""
    if model not in GEOMETRIC_MODELS:
        raise MRNetVLADError(f"rerank model {model!r}: expected one of {', '.join(GEOMETRIC_MODELS)}")
    need, solve = GEOMETRIC_MODELS[model]
    n = len(q_xy)
    if n < need:
        return np.zeros(n, dtype=bool)
    samples = np.random.default_rng(seed).integers(0, n, (iterations, need))
    distinct = (np.diff(np.sort(samples, axis=1), axis=1) > 0).all(1)  # a repeated point fits nothing
    # normalised coordinates (Hartley) keep the solves well conditioned
    c, q = np.asarray(c_xy, dtype=np.float64), np.asarray(q_xy, dtype=np.float64)
    cm, qm = c.mean(0), q.mean(0)
    cs, qs = max(float(np.abs(c - cm).mean()), 1e-9), max(float(np.abs(q - qm).mean()), 1e-9)
    src, dst = (c - cm) / cs, (q - qm) / qs
    with np.errstate(all="ignore"):
        h, ok = solve(src[samples], dst[samples])
        proj = h @ np.concatenate([src, np.ones((n, 1))], axis=1).T  # (M, 3, n)
        err = np.hypot(proj[:, 0] / proj[:, 2] - dst[:, 0], proj[:, 1] / proj[:, 2] - dst[:, 1]) * qs
    inl = (err <= np.asarray(threshold, dtype=np.float64)) & (ok & distinct)[:, None]  # NaN compares False
    return inl[int(inl.sum(1).argmax())]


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
    fused = standardise(per_size) @ (w / max(float(w.sum()), 1e-12))
    if global_sims is not None and global_weight:
        fused = fused + global_weight * standardise(np.asarray(global_sims, dtype=np.float64)[:, None])[:, 0]
    return fused


def candidate_scores(query: list[SizeGroup], candidates: Sequence[list[SizeGroup]], settings: MatchSettings) -> np.ndarray:
    """(K, S) spatial scores of each candidate, per patch size. Candidates with as many patches
    (images of one size) are matched a chunk at a time: their similarity matrices are written
    into one reused (C, Nq, Nc) buffer, then two reductions find every mutual match."""
    k, s = len(candidates), len(query)
    out = np.zeros((k, s))
    for j, qg in enumerate(query):
        order = sorted(range(k), key=lambda i: len(candidates[i][j].descriptors))
        buf = None
        start = 0
        while start < k:
            n = len(candidates[order[start]][j].descriptors)
            stop = start
            while stop < k and stop - start < CANDIDATE_CHUNK and len(candidates[order[stop]][j].descriptors) == n:
                stop += 1
            ids = order[start:stop]
            if n and len(qg.descriptors):
                if buf is None or buf.shape[1:] != (len(qg.descriptors), n):
                    buf = torch.empty(CANDIDATE_CHUNK, len(qg.descriptors), n)
                for c, i in enumerate(ids):
                    torch.mm(qg.descriptors, candidates[i][j].descriptors.T, out=buf[c])
                for i, (qi, ci) in zip(ids, batch_mutual_matches(buf[: len(ids)]), strict=True):
                    out[i, j] = score_pair(qg, candidates[i][j], qi, ci, settings)
            start = stop
    return out


def rerank_query(query: list[SizeGroup], candidates: Sequence[list[SizeGroup]], settings: MatchSettings,
                 sizes: Sequence[int], global_sims: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Re-rank one query's candidates: ``(order, fused scores)``, ``order`` indexing
    ``candidates`` best first (stable: ties keep the global order)."""
    if settings.scoring not in SCORINGS:
        raise MRNetVLADError(f"rerank scoring {settings.scoring!r}: expected one of {', '.join(SCORINGS)}")
    if not candidates:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    per_size = candidate_scores(query, candidates, settings)
    fused = fuse(per_size, [settings.weight(s) for s in sizes], global_sims, settings.global_weight)
    order = np.argsort(-fused, kind="stable")
    return order, fused[order]
