"""Writing results files: the versioned results JSON and the per-query predictions ``.npz``.

Every results JSON starts with ``"format": "mrnetvlad-results", "version": 1``; the keys are
documented in ``docs/results.md``. One variant's scores are one *entry*
(:func:`variant_entry`); a file holds one entry at its top level, several under
``"variants"`` (``evaluate`` with several variants, ``demo``), or a table of them under
``"cells"`` (``table``). Files are written atomically.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import atomic_path, write_json

RESULTS_FORMAT = "mrnetvlad-results"
RESULTS_VERSION = 1


def _flatten_positives(positives: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    arrays = [np.asarray(p, dtype=np.int64).reshape(-1) for p in positives]
    offsets = np.zeros(len(arrays) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([a.size for a in arrays])
    flat = np.concatenate(arrays) if arrays else np.zeros(0, dtype=np.int64)
    return flat, offsets


def write_predictions(
    path: str | Path,
    indices: np.ndarray,
    similarities: np.ndarray | None = None,
    positives: Sequence[np.ndarray] | None = None,
    db_group_size: int = 1,
    query_names: Sequence[str] | None = None,
    database_names: Sequence[str] | None = None,
) -> Path:
    """Write per-query predictions (and the ground truth used) to an ``.npz`` atomically.

    Arrays: ``indices`` (Nq, k) int64, ``similarities`` (Nq, k) float32, ``positives_flat`` +
    ``positives_offsets`` (query ``i`` owns ``flat[offsets[i]:offsets[i+1]]``),
    ``db_group_size``, ``query_names``, ``database_names`` (the optional ones when given;
    ``evaluate`` stores dataset-relative names, see ``docs/results.md``).
    """
    indices = np.asarray(indices, dtype=np.int64)
    if indices.ndim != 2:
        raise MRNetVLADError(f"predictions must be (num_queries, k), got shape {indices.shape}")
    arrays: dict[str, np.ndarray] = {"indices": indices, "db_group_size": np.int64(db_group_size)}
    if similarities is not None:
        sims = np.asarray(similarities, dtype=np.float32)
        if sims.shape != indices.shape:
            raise MRNetVLADError(f"similarities {sims.shape} do not match indices {indices.shape}")
        arrays["similarities"] = sims
    if positives is not None:
        if len(positives) != len(indices):
            raise MRNetVLADError(
                f"{len(positives)} ground-truth rows for {len(indices)} queries of predictions"
            )
        arrays["positives_flat"], arrays["positives_offsets"] = _flatten_positives(positives)
    if query_names is not None:
        if len(query_names) != len(indices):
            raise MRNetVLADError(f"{len(query_names)} query names for {len(indices)} queries")
        arrays["query_names"] = np.asarray([str(n) for n in query_names], dtype=str)
    if database_names is not None:
        arrays["database_names"] = np.asarray([str(n) for n in database_names], dtype=str)
    keep_previous(Path(path))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    return Path(path)


def previous_copy(path: Path) -> Path:
    """Where the predictions file an earlier run's results name is kept while a re-run writes
    its own (:func:`keep_previous`): ``.NAME.prev`` beside it."""
    return path.with_name(f".{path.name}.prev")


def keep_previous(path: Path) -> None:
    """Keep the predictions file ``path`` as :func:`previous_copy` before a re-run replaces it:
    a re-run killed between its predictions and its results left the earlier results naming
    replaced predictions (refused by their SHA-256: the earlier run was lost). The reader falls
    back to the copy; :func:`write_results` removes it once the new results are written."""
    prev = previous_copy(path)
    # a copy there is of the last results written (each finished run removes it): a second run
    # killed the same way, or one beside it, replaced it with its own predictions
    if path.is_file() and not prev.exists():
        try:
            os.link(path, prev)  # the old bytes, no copy: the atomic write replaces the name only
        except OSError:
            shutil.copy2(path, prev)


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of a file's bytes (hex): results record their predictions file's, so that a
    predictions file of another run (copied over, or written by a second run to the same
    ``--json`` meanwhile) is refused instead of scored."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def variant_entry(
    *,
    dataset: str,
    variant: str,
    method: str,
    recalls: dict[str, float],
    intervals: dict[str, list[float]],
    num_queries: int,
    num_database: int,
    descriptor_dim: int,
    index: dict,
    predictions_file: str | None,
    config: dict,
    fingerprint: str | None = None,
    rerank: dict | None = None,
    pr: dict | None = None,
    predictions_sha256: str | None = None,
) -> dict:
    """The results entry of one variant (the keys of ``docs/results.md``, in that order).

    ``intervals`` maps N to ``[low, high]`` (empty without bootstrap); ``predictions_file`` is
    the ``.npz``'s path relative to the JSON's folder (``None``: not written); ``fingerprint``
    the model identity of this variant (``model_fingerprint(model, variant)``; ``None`` for
    methods that are not a mrnetvlad model). ``rerank``: a re-ranked run's fields (recalls and
    intervals are then those after re-ranking): ``global_recalls``, ``global_intervals``,
    ``global_predictions_file``, ``rerank`` (settings and costs), placed before ``config``.
    ``pr``: the precision-recall fields placed after
    ``intervals`` (``evaluation.pr.pr_summary``: ``auc_pr``, ``recall_at_100_precision``, ...).
    ``predictions_sha256``: the predictions file's :func:`file_sha256`, checked when it is read.
    """
    entry = {
        "dataset": str(dataset),
        "variant": str(variant),
        "method": str(method),
        "recalls": {str(n): float(r) for n, r in recalls.items()},
        "intervals": {str(n): [float(b) for b in iv] for n, iv in intervals.items()},
        **(pr or {}),
        "num_queries": int(num_queries),
        "num_database": int(num_database),
        "descriptor_dim": int(descriptor_dim),
        "fingerprint": None if fingerprint is None else str(fingerprint),
        "index": index,
        "predictions_file": predictions_file,
    }
    if predictions_sha256 is not None:
        entry["predictions_sha256"] = predictions_sha256
    if rerank is not None:
        entry.update(rerank_fields(**rerank))
    entry["config"] = config
    return entry


def rerank_fields(global_recalls: dict[str, float], global_intervals: dict[str, list[float]], rerank: dict,
                  global_predictions_file: str | None = None, global_pr: dict | None = None) -> dict:
    """The entry keys of a re-ranked run: the global run's recalls, intervals, precision-recall
    fields (``global_auc_pr``, ``global_recall_at_100_precision``, ... : each PR key prefixed)
    and predictions file, and the re-ranking's settings and costs."""
    return {
        "global_recalls": {str(n): float(r) for n, r in global_recalls.items()},
        "global_intervals": {str(n): [float(b) for b in iv] for n, iv in global_intervals.items()},
        **{f"global_{k}": v for k, v in (global_pr or {}).items()},
        "global_predictions_file": global_predictions_file,
        "rerank": rerank,
    }


def results_document(body: dict) -> dict:
    """``body`` with the format and version fields first (they overwrite none of its keys)."""
    clash = {"format", "version"} & set(body)
    if clash:
        raise MRNetVLADError(f"results: key '{sorted(clash)[0]}' is reserved for the format fields")
    return {"format": RESULTS_FORMAT, "version": RESULTS_VERSION, **body}


def write_results(path: str | Path, body: dict) -> dict:
    """Write ``results_document(body)`` as JSON atomically; returns that document. The earlier
    run's predictions kept while this one wrote its own (:func:`keep_previous`) are removed."""
    doc = results_document(body)
    replaced = _predictions_named(_read_json(Path(path)))  # the earlier results' (a variant left out now too)
    write_json(path, doc)
    for name in {*replaced, *_predictions_named(doc)}:
        with contextlib.suppress(OSError):
            previous_copy(Path(path).parent / name).unlink(missing_ok=True)
    return doc


def _read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _predictions_named(doc) -> list[str]:
    """Every predictions file a results document names (variants, sequences, cells, global)."""
    if isinstance(doc, dict):
        return [v for k, v in doc.items() if k.endswith("predictions_file") and isinstance(v, str)] + [
            n for v in doc.values() for n in _predictions_named(v)]
    if isinstance(doc, list):
        return [n for v in doc for n in _predictions_named(v)]
    return []
