"""RANSAC of a homography or an affine map on matched patch centres, for many match lists at once.

Every hypothesis is a minimal sample solved in closed form; the hypotheses of several match lists
(a query against each of its candidates) are solved and scored together, the lists padded to the
longest of a block, so that re-ranking K candidates costs a few array operations per block rather
than K calls. Each list draws its own samples exactly as alone (``default_rng(seed)``, its length),
and its padding never counts, so a list's result does not depend on the others it is batched with.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.retrieval.precision import matmul_precision

#: Point-hypothesis pairs scored per block (float64 temporaries of ~8 MB each).
BLOCK_ELEMENTS = 1 << 20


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

Pair = tuple[np.ndarray, np.ndarray, "np.ndarray | float"]  # (query xy, candidate xy, threshold px)


def _normalised(q_xy: np.ndarray, c_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Hartley-normalised candidate (source) and query (destination) centres and the query's
    scale (errors are measured back in query pixels): keeps the closed-form solves well conditioned."""
    c, q = np.asarray(c_xy, dtype=np.float64), np.asarray(q_xy, dtype=np.float64)
    cm, qm = c.mean(0), q.mean(0)
    cs, qs = max(float(np.abs(c - cm).mean()), 1e-9), max(float(np.abs(q - qm).mean()), 1e-9)
    return (c - cm) / cs, (q - qm) / qs, qs


def _score_block(pairs: Sequence[Pair], model: str, iterations: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Inlier counts (B, iterations) of every hypothesis of each pair (all with enough matches),
    and the (B, n_max) inlier masks of each pair's best one."""
    need, solve = GEOMETRIC_MODELS[model]
    b, n_max = len(pairs), max(len(p[0]) for p in pairs)
    src, dst = np.zeros((b, n_max, 2)), np.zeros((b, n_max, 2))
    thr = np.full((b, n_max), np.nan)  # padding: never an inlier (NaN compares False)
    scale = np.ones(b)
    samples = np.zeros((b, iterations, need), dtype=np.int64)
    drawn: dict[int, np.ndarray] = {}  # the samples depend on the list's length only
    for k, (q_xy, c_xy, threshold) in enumerate(pairs):
        n = len(q_xy)
        if n not in drawn:
            drawn[n] = np.random.default_rng(seed).integers(0, n, (iterations, need))
        samples[k] = drawn[n]
        src[k, :n], dst[k, :n], scale[k] = _normalised(q_xy, c_xy)
        thr[k, :n] = np.broadcast_to(np.asarray(threshold, dtype=np.float64), (n,))
    distinct = (np.diff(np.sort(samples, axis=2), axis=2) > 0).all(2)  # a repeated point fits nothing
    rows = np.arange(b)[:, None, None]
    with np.errstate(all="ignore"):
        h, ok = solve(src[rows, samples].reshape(-1, need, 2), dst[rows, samples].reshape(-1, need, 2))
    # Residuals without divisions, in float32 (decisions at the 1e-7 relative level): with
    # (p0, p1, w) = h [x y 1],  |(p0, p1) / w - (u, v)| <= t  <=>  (p0 - u w)^2 + (p1 - v w)^2 <= t^2 w^2,
    # and p0 - u w = [h0 h1 h2 h6 h7 h8] . [x y 1 -ux -uy -u]: one product gives all three.
    h = h.reshape(b, iterations, 9).astype(np.float32)
    zero = np.zeros_like(h[..., :3])
    g = np.concatenate([h[..., 0:3], h[..., 6:9], zero, h[..., 3:6], zero, h[..., 6:9], h[..., 6:9], zero, zero], -1)
    x, y, u, v = src[..., 0], src[..., 1], dst[..., 0], dst[..., 1]
    z = np.stack([x, y, np.ones_like(x), -u * x, -u * y, -u, -v * x, -v * y, -v], axis=1).astype(np.float32)
    with matmul_precision("float32"):  # whatever the caller's setting: residuals need float32
        e = torch.bmm(torch.from_numpy(g.reshape(b, iterations * 3, 9)), torch.from_numpy(z)).numpy()
    e = e.reshape(b, iterations, 3, n_max)
    np.square(e, out=e)
    e0, e1, w2 = e[:, :, 0], e[:, :, 1], e[:, :, 2]
    e0 += e1
    w2 *= np.square(thr / scale[:, None]).astype(np.float32)[:, None, :]  # t^2 w^2, t in normalised units
    inl = e0 <= w2  # NaN (padding) compares False
    inl &= (ok.reshape(b, iterations) & distinct)[:, :, None]
    counts = np.count_nonzero(inl, axis=2)
    return counts, inl[np.arange(b), counts.argmax(1)]


def _check(model: str) -> None:
    if model not in GEOMETRIC_MODELS:
        raise MRNetVLADError(f"rerank model {model!r}: expected one of {', '.join(GEOMETRIC_MODELS)}")


def ransac_counts(pairs: Sequence[Pair], model: str = "homography", iterations: int = 256, seed: int = 0) -> np.ndarray:
    """The inliers of the best hypothesis of each (query xy, candidate xy, threshold) match list:
    ``ransac_inliers(*pair, ...).sum()`` of each, computed in blocks of similar lengths."""
    _check(model)
    need = GEOMETRIC_MODELS[model][0]
    out = np.zeros(len(pairs), dtype=np.int64)
    todo = sorted((k for k, p in enumerate(pairs) if len(p[0]) >= need), key=lambda k: len(pairs[k][0]))
    blocks, start = [], 0
    while start < len(todo):  # lists sorted by length: little padding; blocks bounded in memory
        stop = start + 1
        while stop < len(todo) and (stop + 1 - start) * iterations * len(pairs[todo[stop]][0]) <= BLOCK_ELEMENTS:
            stop += 1
        blocks.append(todo[start:stop])
        start = stop
    for ids in blocks:
        out[ids] = _score_block([pairs[k] for k in ids], model, iterations, seed)[0].max(1)
    return out


def ransac_inliers(q_xy: np.ndarray, c_xy: np.ndarray, threshold: np.ndarray | float, model: str = "homography",
                   iterations: int = 256, seed: int = 0) -> np.ndarray:
    """Inlier mask of the best of ``iterations`` random minimal-sample fits of ``model`` mapping
    the candidate's matched centres onto the query's (re-projection error <= ``threshold`` px,
    per match or one value). Fewer matches than a minimal sample: no inliers."""
    _check(model)
    n = len(q_xy)
    if n < GEOMETRIC_MODELS[model][0]:
        return np.zeros(n, dtype=bool)
    return _score_block([(q_xy, c_xy, threshold)], model, iterations, seed)[1][0]
