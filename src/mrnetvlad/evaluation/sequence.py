"""Sequence matching over ordered frames: SeqSLAM and SeqMatch on a similarity matrix.

Queries and database are traverses (frame ``i`` follows frame ``i - 1``). The sequence ending at
query ``j`` is queries ``j - L + 1 .. j`` (causal: what a robot has seen so far); it is matched
to the database along straight trajectories ending at frame ``d``: query ``j - k`` meets
database frame ``d - round(v * k)`` for ``k = 0 .. L - 1`` and each velocity ``v`` (database
frames per query frame). A trajectory's cost is the mean of its L cells' costs; for the first
``L - 1`` queries a cell before the first query frame costs the matrix's mean cost (an average
cell: short histories are then not extreme by chance, which would put them at the top of the
precision-recall sweep), and a cell before the database's first frame costs the worst cost of
its query's row. The score of ``(j, d)`` is minus the lowest cost over the velocities, so higher is better
like a similarity and precision-recall sweeps it unchanged.

Methods (:data:`SEQUENCE_METHODS`):

* ``seqslam`` (Milford & Wyeth 2012): cell cost is the descriptor distance after local contrast
  enhancement: each cell minus the mean, over the standard deviation, of the distances from the
  same query to the ``2 * window + 1`` database frames around it (mirrored at the ends); velocities 0.8, 1, 1.25.
* ``seqmatch`` (the SeqNet paper's baseline): the plain descriptor distance summed along
  aligned sequences (velocity 1).

Traverse centring (``centre=True``, off by default): before the search, every database frame's
similarities are centred on their mean over the query traverse. That is exactly centring the query
descriptors on the traverse's mean descriptor (``(q - mean q) . d = q . d - mean_q(q . d)``), the
mean part of per-traverse descriptor standardisation (Schubert, Neubert & Protzel, ICRA 2020): a
condition shared by every query frame (snow, night) stops pulling all of them towards the same
database frames. It reads the whole query traverse, so it is an offline (batch) setting.

Descriptor distance: ``sqrt(max(0, 2 - 2 s))`` of the similarity ``s`` (the Euclidean distance
of L2-normalised descriptors). Everything is whole-matrix numpy: one shifted add per (velocity,
offset), no loop over queries (blocks of query rows, for the cache).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mrnetvlad.config import first_repeat
from mrnetvlad.errors import MRNetVLADError, UnusedSetting


@dataclass(frozen=True)
class SequenceMethod:
    """A sequence matcher: whether it contrast-enhances, its default velocities, its help."""

    name: str
    enhance: bool
    velocities: tuple[float, ...]
    help: str


SEQUENCE_METHODS: dict[str, SequenceMethod] = {
    m.name: m for m in (
        SequenceMethod("seqslam", True, (0.8, 1.0, 1.25),
                       "SeqSLAM: contrast-enhanced distances, best straight trajectory over the velocities"),
        SequenceMethod("seqmatch", False, (1.0,), "SeqMatch: summed descriptor distances along aligned sequences"),
    )
}
DEFAULT_WINDOW = 10
DEFAULT_METHOD = "seqslam"


def check_sequence_asked(lengths: Sequence[int] | int | None, method: str, velocities: Sequence[float] | None,
                         window: int, centre: bool = False) -> None:
    """Refuse sequence-matching settings given without a sequence length, and a window for a
    method that enhances no contrast: nothing would use them (they were recorded as if used).
    A length given but invalid (``--sequence 0``) is left to the length check, which names it."""
    if lengths is not None and lengths != [] and lengths != ():
        if window != DEFAULT_WINDOW and method in SEQUENCE_METHODS and not SEQUENCE_METHODS[method].enhance:
            raise UnusedSetting("seq_window", f"{method} enhances no contrast (its window is seqslam's)",
                                f"--seq-window {window}")
        return
    given = [f"--seq-method {method}" if method != DEFAULT_METHOD else None,
             None if velocities is None else "--velocities " + ",".join(f"{float(v):g}" for v in velocities),
             f"--seq-window {window}" if window != DEFAULT_WINDOW else None, "--seq-centre" if centre else None]
    given = [g for g in given if g]
    if given:
        raise MRNetVLADError(f"sequence: {', '.join(given)} set sequence matching, which runs only with --sequence L; "
                             "give --sequence or leave them out")


def get_sequence_method(name: str) -> SequenceMethod:
    """The registered method ``name`` (one line naming the choices otherwise)."""
    if name not in SEQUENCE_METHODS:
        raise MRNetVLADError(f"seq_method: unknown {name!r}, expected one of {', '.join(SEQUENCE_METHODS)}")
    return SEQUENCE_METHODS[name]


def check_sequence_settings(lengths: Sequence[int], velocities: Sequence[float] | None, num_queries: int,
                            num_database: int, window: int = DEFAULT_WINDOW) -> None:
    """Refuse lengths outside ``1 .. min(traverse lengths)``, velocities <= 0 or an empty list."""
    frames = min(num_queries, num_database)
    for n in lengths:
        if int(n) != n or n < 1:
            raise MRNetVLADError(f"sequence: length {n} must be an integer >= 1")
        if n > frames:
            raise MRNetVLADError(f"sequence: length {n} is longer than the traverse ({num_queries} queries, "
                                 f"{num_database} database frames)")
    again = first_repeat(lengths)
    if again is not None:  # ran once and was recorded twice
        raise MRNetVLADError(f"sequence: length {again} is given twice")
    if velocities is not None:
        if len(velocities) == 0:
            raise MRNetVLADError("velocities: empty, expected e.g. 0.8,1,1.25")
        bad = [v for v in velocities if not (float(v) > 0 and np.isfinite(float(v)))]
        if bad:
            raise MRNetVLADError(f"velocities: {bad[0]} is not > 0 (database frames per query frame)")
        twice = first_repeat([float(v) for v in velocities])
        if twice is not None:
            raise MRNetVLADError(f"velocities: {twice:g} is given twice")
    if window < 1:
        raise MRNetVLADError(f"seq_window: {window} must be >= 1 frame")


def distance_matrix(similarity: np.ndarray) -> np.ndarray:
    """``sqrt(max(0, 2 - 2 s))`` in float32 (a new array)."""
    d = np.asarray(similarity, dtype=np.float32) * np.float32(-2.0)
    d += np.float32(2.0)
    np.maximum(d, 0, out=d)
    return np.sqrt(d, out=d)


def window_used(window: int, num_database: int) -> int:
    """The contrast window that runs: at most ``num_database - 1`` frames each side (a longer
    one would mirror the traverse onto itself)."""
    return max(0, min(int(window), int(num_database) - 1))


def contrast_enhance(dist: np.ndarray, window: int = DEFAULT_WINDOW) -> np.ndarray:
    """SeqSLAM's local contrast enhancement along the database axis: ``(d - mean) / std`` over
    the ``2 * window + 1`` database frames around each cell (mirrored at the traverse's ends)."""
    from scipy.ndimage import uniform_filter1d  # a running-sum box filter: O(1) per cell

    d = np.array(dist, dtype=np.float32)
    # centred per query first: the z-scores are the same and E[x^2] - E[x]^2 cancels less
    d -= d.mean(axis=1, keepdims=True)
    size = 2 * window_used(window, d.shape[1]) + 1
    mean = uniform_filter1d(d, size, axis=1, mode="mirror")
    var = uniform_filter1d(np.square(d), size, axis=1, mode="mirror")
    var -= np.square(mean)
    np.maximum(var, 0, out=var)
    np.sqrt(var, out=var)
    var += np.float32(1e-6)  # a flat window (identical frames) must not divide by zero
    d -= mean
    d /= var
    return d


def trajectory_cost(cost: np.ndarray, length: int, velocities: Sequence[float], block: int = 64) -> np.ndarray:
    """Mean cell cost of the best straight trajectory ending at each (query, database) cell.

    A trajectory has ``length`` cells: one before the first query frame (the first ``length - 1``
    queries) costs the matrix's mean cost, an average cell, so that short histories are not
    extreme by chance; one before the database's first frame costs the worst cost of its query's
    row, so a short database history never wins by being short.

    Whole-matrix shifted adds, one per (velocity, offset), done ``block`` query rows at a time
    so that the running sums and the ``block + length`` cost rows they read stay in cache."""
    nq, nd = cost.shape
    worst = cost.max(axis=1).astype(np.float32)
    missing = (length - np.minimum(np.arange(nq) + 1, length)).astype(np.float32)[:, None] * np.float32(cost.mean())
    shifts = {float(v): [int(np.rint(float(v) * k)) for k in range(min(length, nq))] for v in velocities}
    best = np.empty((nq, nd), dtype=np.float32)
    acc = np.empty((min(block, nq), nd), dtype=np.float32)
    for a in range(0, nq, block):
        b = min(a + block, nq)
        out = best[a:b]
        out[...] = np.inf
        run = acc[: b - a]
        for steps in shifts.values():
            run[...] = missing[a:b]
            for k, s in enumerate(steps):
                first = max(a, k)  # rows j >= k have a query k frames back
                if first >= b:
                    break
                dst, src = run[first - a:], slice(first - k, b - k)
                if s < nd:
                    dst[:, s:] += cost[src, : nd - s]
                if s > 0:
                    dst[:, : min(s, nd)] += worst[src, None]
            run /= np.float32(length)
            np.minimum(out, run, out=out)
    return best


def centre_on_queries(similarity: np.ndarray) -> np.ndarray:
    """Each database column minus its mean over the queries (float32, a new array): the similarities
    of the query descriptors centred on their mean."""
    sim = np.array(similarity, dtype=np.float32)
    sim -= sim.mean(axis=0, dtype=np.float64).astype(np.float32)
    return sim


def check_similarity(similarity: np.ndarray, what: str = "similarity") -> np.ndarray:
    """``similarity`` as an array, refused when it holds NaN or inf: one such cell made every
    sequence score NaN (the missing-history cost is the matrix's mean), and ranked first."""
    sim = np.asarray(similarity)
    if not np.isfinite(sim).all():
        bad = np.argwhere(~np.isfinite(sim))[0]
        raise MRNetVLADError(f"{what}: holds NaN or inf (first at row {bad[0]}, column {bad[-1]}); "
                             "a similarity matrix must be finite")
    return sim


def sequence_scores(similarity: np.ndarray, length: int, method: str = "seqslam",
                    velocities: Sequence[float] | None = None, window: int = DEFAULT_WINDOW,
                    centre: bool = False) -> np.ndarray:
    """(queries x database) sequence scores, higher is better (minus the trajectory cost);
    ``centre``: traverse centring first (module docstring)."""
    m = get_sequence_method(method)
    sim = check_similarity(similarity)
    vel = tuple(m.velocities if velocities is None else velocities)
    check_sequence_settings([length], vel, sim.shape[0], sim.shape[1], window)
    if centre:
        sim = centre_on_queries(sim)
    cost = distance_matrix(sim)
    if m.enhance:
        cost = contrast_enhance(cost, window)
    out = trajectory_cost(cost, int(length), vel)
    np.negative(out, out=out)
    return out


def top_k(scores: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` best database indices of every row (best first) and their scores."""
    k = min(int(k), scores.shape[1])
    vals, idx = torch.from_numpy(np.ascontiguousarray(scores)).topk(k, dim=1, largest=True, sorted=True)
    return idx.numpy().astype(np.int64), vals.numpy()


def match_last_frames(similarity: np.ndarray, method: str = "seqslam", velocities: Sequence[float] | None = None,
                      window: int = DEFAULT_WINDOW, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Sequence match of a stream's last frames: ``similarity`` is (L x database), row ``i`` the
    ``i``-th of the last L query frames in time order (the newest last). Returns the ``k`` best
    database frames ending the best sequences and their scores (higher is better), the same
    numbers :func:`sequence_scores` gives that query in a whole traverse."""
    sim = np.asarray(similarity)
    if sim.ndim != 2 or sim.shape[0] < 1:
        raise MRNetVLADError(f"sequence: expected (frames x database) similarities, got shape {sim.shape}")
    scores = sequence_scores(sim, sim.shape[0], method, velocities, window)
    idx, val = top_k(scores[-1:], k)
    return idx[0], val[0]
