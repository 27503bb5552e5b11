"""``evaluate``'s loop-closure options: accept threshold, multi-match PR, the similarity matrix
and sequence matching over ordered frames (``evaluation.pr``, ``evaluation.sequence``).

Every evaluation reports the single-best-match precision-recall of its variants
(``pipelines.score.score_variant``). The settings here add, per variant:

* ``target_precision``: the accept threshold reaching it (``accept_threshold`` in the entry);
* ``multi_match``: the multi-match curve over the full (queries x database) similarity matrix;
* ``save_similarity``: that matrix as float32 ``.npy`` (several variants: ``STEM.VARIANT.npy``);
* ``sequence``: sequence lengths L; each gives a ``sequence`` sub-entry ``{"L": entry}`` with
  Recall@N, intervals and PR of the sequence scores, and its predictions file (per query the
  top-k database frames ending the best sequences and their scores) beside the results JSON.

Everything is checked before any image is described (:func:`check_loop_closure`): a bad setting
is one error line and nothing is written.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mrnetvlad.data.dataset import Dataset
from mrnetvlad.errors import MRNetVLADError, UnusedSetting
from mrnetvlad.evaluation import writer
from mrnetvlad.evaluation.pr import (
    DEFAULT_PR_RECALLS,
    check_target_precision,
    multi_match_curve,
    pr_summary,
    ranking_pr,
)
from mrnetvlad.evaluation.recall import prediction_width
from mrnetvlad.evaluation.scoring import ns_within, score_ranking
from mrnetvlad.evaluation.sequence import (
    DEFAULT_METHOD,
    DEFAULT_WINDOW,
    check_sequence_asked,
    check_sequence_settings,
    get_sequence_method,
    sequence_scores,
    top_k,
    window_used,
)
from mrnetvlad.io import atomic_path, check_writable_dir


@dataclass
class LoopClosureConfig:
    """Loop-closure settings of ``evaluate`` (see the module docstring)."""

    precision_at_recalls: list[float] = field(default_factory=lambda: list(DEFAULT_PR_RECALLS))
    target_precision: float | None = None
    multi_match: bool = False
    save_similarity: str | None = None
    # the largest (queries x database) float32 matrix computed or written, in bytes
    max_similarity_bytes: int = 2 * 1024**3
    sequence: list[int] = field(default_factory=list)
    seq_method: str = DEFAULT_METHOD
    velocities: list[float] | None = None  # None: the method's own (seqslam 0.8,1,1.25; seqmatch 1)
    seq_window: int = DEFAULT_WINDOW
    seq_centre: bool = False  # centre each database frame's similarities on the query traverse first


def needs_similarity(loop: LoopClosureConfig) -> bool:
    """Whether the settings need the full similarity matrix."""
    return bool(loop.sequence or loop.multi_match or loop.save_similarity)


def is_ordered_frames(dataset: Dataset) -> bool:
    """Whether the dataset's queries and database are ordered frames of traverses
    (``Dataset.meta["ordered_frames"]``, set by the traverse readers and named datasets)."""
    return bool(dataset.meta.get("ordered_frames"))


def check_loop_closure(loop: LoopClosureConfig, dataset: Dataset | None = None, ranked_method: str | None = None) -> None:
    """Refuse bad settings before any work; with ``dataset`` also those that do not fit it.

    ``ranked_method``: the method's name when it ranks by its own similarity (no matrix)."""
    if loop.target_precision is not None:
        check_target_precision(loop.target_precision)
    for r in loop.precision_at_recalls:
        if not 0.0 < float(r) <= 1.0:
            raise MRNetVLADError(f"precision_at_recalls: {r} is outside (0, 1]")
    if loop.max_similarity_bytes < 1:
        raise MRNetVLADError(f"max_similarity_bytes: {loop.max_similarity_bytes} must be >= 1")
    if loop.max_similarity_bytes != LoopClosureConfig.max_similarity_bytes and not needs_similarity(loop):
        raise UnusedSetting("max_similarity_bytes", "no similarity matrix is made without --sequence, --multi-match "
                            "or --save-similarity", f"--max-similarity-bytes {loop.max_similarity_bytes}")
    check_sequence_asked(loop.sequence, loop.seq_method, loop.velocities, loop.seq_window, loop.seq_centre)
    if loop.sequence:
        get_sequence_method(loop.seq_method)
    if loop.save_similarity and loop.sequence:
        raise MRNetVLADError("save_similarity: writes the single-frame similarity matrix; it cannot be combined "
                             f"with sequence matching (--sequence {','.join(map(str, loop.sequence))})")
    if loop.save_similarity and Path(loop.save_similarity).suffix != ".npy":
        raise MRNetVLADError(f"save_similarity {loop.save_similarity}: expected a .npy file name")
    if loop.save_similarity:
        check_writable_dir(Path(loop.save_similarity), "similarity file")
    check_sequence_settings(loop.sequence, loop.velocities, 10**12, 10**12, loop.seq_window)
    if dataset is None:
        return
    if loop.sequence:
        if not is_ordered_frames(dataset):
            raise MRNetVLADError(f"sequence: dataset '{dataset.name}' is not ordered frames: its format gives no frame "
                                 "order (sequence matching needs a traverses: spec, or a named dataset of traverses: "
                                 "nordland64, corridor, ...)")
        check_sequence_settings(loop.sequence, loop.velocities, dataset.num_queries, dataset.num_database,
                                loop.seq_window)
    if needs_similarity(loop):
        if ranked_method is not None:
            raise MRNetVLADError(f"method {ranked_method} ranks by its own similarity: no similarity matrix for "
                                 "sequence matching, multi-match or save_similarity")
        size = dataset.num_queries * dataset.num_database * 4
        if size > loop.max_similarity_bytes:
            raise MRNetVLADError(f"similarity matrix {dataset.num_queries} x {dataset.num_database} float32 is {size} "
                                 f"bytes, above max_similarity_bytes={loop.max_similarity_bytes}")


def similarity_matrix(queries: np.ndarray, database: np.ndarray, block: int = 512) -> np.ndarray:
    """``queries @ database.T`` as float32, summed in float64 a block of rows of each at a time:
    a float32 GEMM sums each column in its own order, so two equal database images differed in
    the last bit and did not tie (the multi-match curve takes exact ties together)."""
    out = np.empty((len(queries), len(database)), dtype=np.float32)
    for s in range(0, len(database), block):
        d = np.asarray(database[s:s + block], dtype=np.float64).T
        for r in range(0, len(queries), block):
            out[r:r + block, s:s + block] = np.asarray(queries[r:r + block], dtype=np.float64) @ d
    return out


def similarity_path(path: str | Path, variant: str, several: bool) -> Path:
    """Where a variant's similarity matrix goes: the path itself, or ``STEM.VARIANT.npy``."""
    p = Path(path)
    return p.with_name(f"{p.stem}.{variant.replace('+', '_')}.npy") if several else p


def window_fields(window: int, num_database: int) -> dict:
    """The ``window`` that ran (clipped to the database), and ``window_asked`` where it was clipped."""
    used = window_used(window, num_database)
    return {"window": used, **({"window_asked": int(window)} if used != int(window) else {})}


def sequence_entry(dataset: Dataset, similarity: np.ndarray, length: int, loop: LoopClosureConfig, k: int,
                   bootstrap: int, seed: int, predictions_file: Path | None) -> tuple[dict, np.ndarray, np.ndarray]:
    """The ``sequence`` sub-entry of one length, and its top-k predictions and scores."""
    method = get_sequence_method(loop.seq_method)
    velocities = tuple(float(v) for v in (loop.velocities if loop.velocities is not None else method.velocities))
    t0 = time.perf_counter()
    scores = sequence_scores(similarity, length, method.name, velocities, loop.seq_window, loop.seq_centre)
    preds, sims = top_k(scores, k)
    seconds = round(time.perf_counter() - t0, 3)
    ranked = score_ranking(preds, dataset.positives, ns_within(prediction_width(preds, dataset.db_group_size)), dataset.db_group_size,
                           n_boot=bootstrap, seed=seed)
    pr = ranking_pr(ranked.ranks, sims[:, 0], dataset.positives, loop.precision_at_recalls, loop.target_precision)
    entry = {
        "method": method.name, "length": int(length), "velocities": list(velocities),
        **(window_fields(loop.seq_window, similarity.shape[1]) if method.enhance else {}),
        "centred": bool(loop.seq_centre),
        "recalls": ranked.recalls, "intervals": ranked.intervals, **pr,
        "predictions_file": predictions_file.name if predictions_file else None, "search_seconds": seconds,
    }
    return entry, preds, sims


def loop_closure_fields(dataset: Dataset, variant: str, queries: np.ndarray, database: np.ndarray, loop: LoopClosureConfig,
                        k: int, bootstrap: int, seed: int, predictions_path: Callable[[str], Path] | None,
                        several: bool, names: tuple[list[str], list[str]] | None = None,
                        similarity: np.ndarray | None = None) -> dict:
    """What the loop-closure settings add to a variant's entry (``multi_match``, ``sequence``),
    writing the similarity matrix and the sequence predictions when asked. ``similarity``: the
    (queries x database) matrix when it exists already (``queries``/``database`` are then unused)."""
    if not needs_similarity(loop):
        return {}
    sim = similarity_matrix(queries, database) if similarity is None else similarity
    extra: dict = {}
    if loop.save_similarity:
        out = similarity_path(loop.save_similarity, variant, several)
        with atomic_path(out, ".npy") as tmp:
            with open(tmp, "wb") as fh:
                np.save(fh, sim)
        extra["similarity_file"] = os.path.abspath(out)  # given relative to the working folder, not to the JSON's
    if loop.multi_match:
        extra["multi_match"] = pr_summary(multi_match_curve(sim, dataset.positives), loop.precision_at_recalls,
                                          loop.target_precision)
    seqs = {}
    for length in loop.sequence:
        pred_file = None
        if predictions_path is not None:
            base = predictions_path(variant)
            pred_file = base.with_name(base.name.replace(".predictions.npz", f".seq{length}.predictions.npz"))
        entry, preds, sims = sequence_entry(dataset, sim, length, loop, k, bootstrap, seed, pred_file)
        if pred_file is not None:
            writer.write_predictions(pred_file, preds, sims, positives=dataset.positives,
                                     db_group_size=dataset.db_group_size,
                                     query_names=names[0] if names else None, database_names=names[1] if names else None)
            entry["predictions_sha256"] = writer.file_sha256(pred_file)  # checked when `recall FILE#V/seqL` reads it
        seqs[str(length)] = entry
    if seqs:
        extra["sequence"] = seqs
    return extra
