"""Scoring pipelines: Recall@N with intervals, saving a run, re-scoring, comparing, plotting.

The ``recall``, ``compare`` and ``plot`` CLI commands are thin wrappers over these functions;
the ``evaluate`` pipeline uses :func:`score_predictions` and :func:`save_run`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mrnetvlad.data.dataset import Dataset
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.intervals import (
    DEFAULT_CONFIDENCE,
    DEFAULT_N_BOOT,
    bootstrap_recall_intervals,
    mcnemar_exact,
    paired_bootstrap_difference,
)
from mrnetvlad.evaluation.plots import plot_recall_curves
from mrnetvlad.evaluation.recall import (
    DEFAULT_NS,
    correct_at_n,
    first_correct_rank,
    recall_from_ranks,
)
from mrnetvlad.evaluation.results import (
    RunResults,
    atomic_write_text,
    load_all_results,
    load_results,
    write_predictions,
    write_results,
)

INTERVAL_METHOD = "percentile bootstrap over queries"


def score_predictions(
    predictions: np.ndarray | Sequence[Sequence[int]],
    positives: Sequence[np.ndarray],
    ns: Sequence[int] = DEFAULT_NS,
    db_group_size: int = 1,
    n_boot: int = DEFAULT_N_BOOT,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
) -> dict:
    """Recall@N and bootstrap intervals from ranked predictions.

    Returns ``{"recalls": {...}, "intervals": {...record...}, "ranks": int64 array,
    "num_queries": int}``. ``n_boot=0`` skips the intervals (``"intervals": None``).
    Every N must be <= the prediction list length.
    """
    width = (
        predictions.shape[1] if isinstance(predictions, np.ndarray) and predictions.ndim == 2
        else max((len(p) for p in predictions), default=0)
    )
    ns = [int(n) for n in ns]
    if any(n > width for n in ns):
        raise MRNetVLADError(
            f"predictions hold {width} candidates per query; cannot compute Recall@{max(ns)}"
        )
    ranks = first_correct_rank(predictions, positives, db_group_size)
    recalls = recall_from_ranks(ranks, ns)
    intervals = None
    if n_boot > 0:
        intervals = {
            "method": INTERVAL_METHOD,
            "confidence": confidence,
            "n_boot": int(n_boot),
            "seed": int(seed),
            "recalls": bootstrap_recall_intervals(ranks, ns, n_boot, confidence, seed),
        }
    return {"recalls": recalls, "intervals": intervals, "ranks": ranks, "num_queries": len(ranks)}


def save_run(
    out_json: str | Path,
    indices: np.ndarray,
    similarities: np.ndarray | None,
    dataset: Dataset,
    config: dict | None = None,
    ns: Sequence[int] = DEFAULT_NS,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
    label: str | None = None,
) -> Path:
    """Score a retrieval and write ``out_json`` plus ``<stem>.predictions.npz`` next to it.

    ``ns`` larger than the number of retrieved candidates are dropped (with the rest kept).
    """
    out_json = Path(out_json)
    indices = np.asarray(indices, dtype=np.int64)
    if len(indices) != dataset.num_queries:
        raise MRNetVLADError(
            f"{len(indices)} prediction rows for dataset '{dataset.name}' with "
            f"{dataset.num_queries} queries"
        )
    k = indices.shape[1]
    ns_ok = [int(n) for n in ns if int(n) <= k] or [k]
    scored = score_predictions(indices, dataset.positives, ns_ok, dataset.db_group_size, n_boot, seed=seed)
    pred_path = out_json.with_name(out_json.stem + ".predictions.npz")
    write_predictions(
        pred_path,
        indices,
        similarities,
        positives=dataset.positives,
        db_group_size=dataset.db_group_size,
        query_names=[str(p) for p in dataset.queries],
    )
    conf = dict(config or {})
    conf.setdefault("dataset", dataset.name)
    conf.setdefault("db_group_size", dataset.db_group_size)
    if dataset.radius is not None:
        conf.setdefault("radius", dataset.radius)
    conf.setdefault("num_database", dataset.num_database)
    return write_results(
        out_json,
        scored["recalls"],
        scored["num_queries"],
        config=conf,
        intervals=scored["intervals"],
        predictions_file=pred_path,
        extra={"label": label} if label else None,
    )


def rescore(
    run: RunResults, ns: Sequence[int] = DEFAULT_NS, n_boot: int = DEFAULT_N_BOOT, seed: int = 0
) -> dict:
    """Recompute recalls (and intervals) of a loaded run from its predictions.

    Adds ``"stored_recalls"`` (the file's own values at the same N) and ``"matches_stored"``.
    Runs without predictions (recalls-only paper files) return their stored values.
    """
    if not run.has_predictions:
        missing = [str(n) for n in ns if str(n) not in run.recalls]
        if missing:
            raise MRNetVLADError(f"{run.path}: has no predictions and no Recall@{missing[0]}")
        return {
            "recalls": {str(n): run.recalls[str(n)] for n in ns},
            "intervals": None,
            "ranks": None,
            "num_queries": run.num_queries,
            "stored_recalls": {str(n): run.recalls[str(n)] for n in ns},
            "matches_stored": None,
            "from_predictions": False,
        }
    scored = score_predictions(run.predictions, run.positives, ns, run.db_group_size, n_boot, seed=seed)
    stored = {str(n): run.recalls[str(n)] for n in ns if str(n) in run.recalls}
    scored["stored_recalls"] = stored
    scored["matches_stored"] = all(scored["recalls"][k] == v for k, v in stored.items()) if stored else None
    scored["from_predictions"] = True
    return scored


def format_recall_table(label: str, scored: dict) -> str:
    """A plain-text table of Recall@N (percent) with intervals when present."""
    lines = [f"{label}  ({scored['num_queries'] if scored['num_queries'] is not None else '?'} queries)"]
    lines.append(f"{'N':>5}  {'Recall@N':>9}  95% interval")
    ivs = (scored.get("intervals") or {}).get("recalls", {})
    for n, r in scored["recalls"].items():
        iv = ivs.get(n)
        iv_s = f"[{100 * iv[0]:5.1f}, {100 * iv[1]:5.1f}]" if iv else "-"
        lines.append(f"{n:>5}  {100 * r:8.2f}%  {iv_s}")
    m = scored.get("matches_stored")
    if m is not None:
        lines.append("recomputed from predictions: " + ("matches the file's recalls exactly" if m else "DIFFERS from the file's recalls"))
    return "\n".join(lines)


def _doc_for_json(run: RunResults, scored: dict) -> dict:
    return {
        "source": str(run.path),
        "label": run.label,
        "recalls": scored["recalls"],
        "num_queries": scored["num_queries"],
        "intervals": scored["intervals"],
        "stored_recalls": scored["stored_recalls"],
        "matches_stored": scored["matches_stored"],
        "from_predictions": scored["from_predictions"],
    }


def recall_file(
    path: str | Path,
    json_out: str | Path | None = None,
    ns: Sequence[int] = DEFAULT_NS,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
) -> tuple[str, dict]:
    """Score a results file (ours or the paper's); optionally write the scores as JSON.

    A multi-variant results file is scored variant by variant (``FILE#VARIANT`` picks one);
    the document is then ``{"runs": [...]}``. Returns ``(table_text, document)``.
    """
    import json

    runs = load_all_results(path)
    tables, docs = [], []
    for run in runs:
        scored = rescore(run, ns, n_boot, seed)
        docs.append(_doc_for_json(run, scored))
        tables.append(format_recall_table(run.label, scored))
    doc = docs[0] if len(docs) == 1 else {"runs": docs}
    if json_out is not None:
        atomic_write_text(json_out, json.dumps(doc, indent=2) + "\n")
    return "\n\n".join(tables), doc


def check_same_queries(a: RunResults, b: RunResults) -> None:
    """Raise :class:`MRNetVLADError` unless both runs score the same queries with the same
    ground truth (query count, per-query positives, and query names when both carry them)."""
    for run in (a, b):
        if not run.has_predictions:
            raise MRNetVLADError(
                f"{run.path}: carries no per-query predictions and ground truth; a paired "
                "comparison needs both"
            )
    na, nb = len(a.positives), len(b.positives)
    if na != nb:
        raise MRNetVLADError(f"runs are on different queries: {a.path} has {na}, {b.path} has {nb}")
    if a.query_names is not None and b.query_names is not None and a.query_names != b.query_names:
        i = next(i for i, (x, y) in enumerate(zip(a.query_names, b.query_names, strict=True)) if x != y)
        raise MRNetVLADError(
            f"runs are on different queries: query {i} is {a.query_names[i]} in {a.path} but "
            f"{b.query_names[i]} in {b.path}"
        )
    for i, (pa, pb) in enumerate(zip(a.positives, b.positives, strict=True)):
        if not np.array_equal(np.unique(pa), np.unique(pb)):
            raise MRNetVLADError(
                f"runs are on different queries or ground truth: positives of query {i} differ "
                f"between {a.path} and {b.path}"
            )


def compare_runs(
    a: RunResults,
    b: RunResults,
    ns: Sequence[int] = DEFAULT_NS,
    n_boot: int = DEFAULT_N_BOOT,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
) -> dict:
    """Per-N difference A - B with a paired bootstrap interval and an exact McNemar test on
    R@1. Refuses runs on different queries."""
    check_same_queries(a, b)
    ra = first_correct_rank(a.predictions, a.positives, a.db_group_size)
    rb = first_correct_rank(b.predictions, b.positives, b.db_group_size)
    recall_a, recall_b = recall_from_ranks(ra, ns), recall_from_ranks(rb, ns)
    diff = paired_bootstrap_difference(ra, rb, ns, n_boot, confidence, seed)
    mc = mcnemar_exact(correct_at_n(ra, 1), correct_at_n(rb, 1))
    return {
        "a": {"source": str(a.path), "label": a.label, "recalls": recall_a},
        "b": {"source": str(b.path), "label": b.label, "recalls": recall_b},
        "num_queries": len(ra),
        "difference": diff,
        "interval": {"method": "paired " + INTERVAL_METHOD, "confidence": confidence,
                     "n_boot": int(n_boot), "seed": int(seed)},
        "mcnemar_r1": mc,
    }


def format_compare_table(cmp: dict) -> str:
    """Plain-text table of a :func:`compare_runs` result."""
    conf = int(round(100 * cmp["interval"]["confidence"]))
    lines = [
        f"A: {cmp['a']['label']}  ({cmp['a']['source']})",
        f"B: {cmp['b']['label']}  ({cmp['b']['source']})",
        f"{cmp['num_queries']} paired queries",
        f"{'N':>5}  {'A':>7}  {'B':>7}  {'A-B':>7}  {conf}% paired bootstrap",
    ]
    for n, d in cmp["difference"].items():
        lines.append(
            f"{n:>5}  {100 * cmp['a']['recalls'][n]:6.2f}%  {100 * cmp['b']['recalls'][n]:6.2f}%  "
            f"{100 * d['difference']:+6.2f}  [{100 * d['low']:+6.2f}, {100 * d['high']:+6.2f}]"
        )
    mc = cmp["mcnemar_r1"]
    lines.append(
        f"McNemar exact test on R@1: A-only correct {mc['a_only']}, B-only correct "
        f"{mc['b_only']}, p = {mc['p_value']:.4g}"
    )
    return "\n".join(lines)


def compare_files(
    path_a: str | Path,
    path_b: str | Path,
    json_out: str | Path | None = None,
    ns: Sequence[int] = DEFAULT_NS,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
) -> tuple[str, dict]:
    """Load two results files, compare them, optionally write the comparison JSON."""
    import json

    cmp = compare_runs(load_results(path_a), load_results(path_b), ns, n_boot, seed=seed)
    if json_out is not None:
        atomic_write_text(json_out, json.dumps(cmp, indent=2) + "\n")
    return format_compare_table(cmp), cmp


def plot_recall_files(
    paths: Sequence[str | Path], out: str | Path, title: str | None = None, max_n: int | None = None
) -> Path:
    """Recall@N curves of several results files (ours and/or the paper's) in one PNG."""
    if not paths:
        raise MRNetVLADError("plot recall: give at least one results file")
    runs: dict[str, dict[str, float]] = {}
    bands: dict[str, dict] = {}
    for run in (r for p in paths for r in load_all_results(p)):
        label = run.label
        if run.dataset and run.dataset not in label:
            label = f"{label} [{run.dataset}]"
        base, i = label, 2
        while label in runs:
            label, i = f"{base} #{i}", i + 1
        runs[label] = run.recalls
        if run.intervals and run.intervals.get("recalls"):
            bands[label] = run.intervals["recalls"]
    return plot_recall_curves(runs, out, title=title, max_n=max_n, intervals=bands)
