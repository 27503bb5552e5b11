"""The scoring path: search + Recall@N of a variant, re-scoring, comparing and plotting runs.

:func:`score_variant` scores the descriptors of ``evaluate``, ``demo``, ``table``, the
resolution figure and training's validation and test; :func:`rescore` scores a saved file for
``recall``. Both go through :func:`mrnetvlad.evaluation.scoring.score_ranking`, so a saved run
re-scores to the numbers it was written with. The ``recall``, ``compare`` and ``plot recall``
commands are thin wrappers over this module; the files they read are described in
``docs/results.md``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from mrnetvlad.data.dataset import Dataset
from mrnetvlad.data.registry import load_dataset
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.intervals import (
    DEFAULT_CONFIDENCE,
    DEFAULT_N_BOOT,
    paired_comparison,
)
from mrnetvlad.evaluation.plots import plot_pr_curves, plot_recall_curves
from mrnetvlad.evaluation.pr import DEFAULT_PR_RECALLS, ranking_pr
from mrnetvlad.evaluation.reader import RunResults, load_all_results, load_results
from mrnetvlad.evaluation.recall import (
    DEFAULT_NS,
    check_ns_within,
    first_correct_rank,
    prediction_width,
    recall_from_ranks,
)
from mrnetvlad.evaluation.report import format_compare_table, format_recall_table
from mrnetvlad.evaluation.scoring import (
    INTERVAL_METHOD,
    interval_settings,
    ns_within,
    score_ranking,
)
from mrnetvlad.io import atomic_write_text, check_not_input
from mrnetvlad.retrieval.search import search_with_info


class SearchSettings(Protocol):
    """What :func:`score_variant` reads of a configuration (``EvaluateConfig`` has it all)."""

    top_k: int
    index: str
    index_params: dict
    bootstrap: int
    seed: int


@dataclass
class VariantRun:
    """Everything one variant's scoring produced."""

    variant: str
    recalls: dict[str, float]
    intervals: dict[str, list[float]]
    predictions: np.ndarray
    similarities: np.ndarray
    index_info: dict
    dim: int
    pr: dict | None = None  # single-best-match precision-recall (evaluation.pr.ranking_pr)
    ranks: np.ndarray | None = None  # first-correct rank of each query (-1: never), as scored


def score_variant(
    dataset: Dataset,
    variant: str,
    q_desc: np.ndarray,
    db_desc: np.ndarray,
    conf: SearchSettings,
    ranked: tuple[np.ndarray, np.ndarray] | None = None,
    ns: Sequence[int] | None = None,
) -> VariantRun:
    """Search (or take the method's own ranking) and score one variant's descriptors.

    ``ns``: the Recall@N values (default: those of 1, 5, 10, 20, 50, 100 within the ranking's
    length). Intervals: ``conf.bootstrap`` resamples (0: none) with ``conf.seed``.
    """
    if not np.isfinite(q_desc).all() or not np.isfinite(db_desc).all():
        raise MRNetVLADError(f"{variant}: descriptors contain NaN or inf (check the weights)")
    if ranked is None:
        # N counts places: top_k of them need top_k * db_group_size crops (12 per Tokyo panorama)
        k = min(len(db_desc), int(conf.top_k) * int(dataset.db_group_size))
        sims, preds, info = search_with_info(db_desc, q_desc, k, index=conf.index, index_params=conf.index_params)
    else:
        preds, sims = ranked
        info = {"index": "method similarity", "k": int(preds.shape[1])}
    ns = ns_within(prediction_width(preds, dataset.db_group_size)) if ns is None else tuple(int(n) for n in ns)
    scores = score_ranking(preds, dataset.positives, ns, dataset.db_group_size, n_boot=conf.bootstrap, seed=conf.seed)
    loop = getattr(conf, "loop", None)
    best = np.where(preds[:, 0] >= 0, sims[:, 0], np.nan) if preds.shape[1] else np.full(len(preds), np.nan)
    pr = ranking_pr(scores.ranks, best, dataset.positives, getattr(loop, "precision_at_recalls", DEFAULT_PR_RECALLS),
                    getattr(loop, "target_precision", None))
    return VariantRun(variant, scores.recalls, scores.intervals, preds, sims, info, int(q_desc.shape[1]), pr,
                      scores.ranks)


def dataset_ground_truth(spec: str, radius: float | None) -> tuple[list[np.ndarray], list[str], int]:
    """Positives, query names and ``db_group_size`` of a dataset spec as loaded now (for
    predictions files written without their ground truth)."""
    ds = load_dataset(spec, radius=radius, check_images=False)
    return ds.positives, [str(q) for q in ds.queries], ds.db_group_size


def default_ns(run: RunResults) -> tuple[int, ...]:
    """The N a run is scored at when none are asked for: those of :data:`DEFAULT_NS` its
    predictions reach (as ``evaluate`` prints them), or that a recalls-only file holds."""
    if run.has_predictions:
        return ns_within(run.width)
    return tuple(n for n in DEFAULT_NS if str(n) in run.recalls) or DEFAULT_NS


def rescore(
    run: RunResults, ns: Sequence[int] | None = None, n_boot: int = DEFAULT_N_BOOT, seed: int = 0
) -> dict:
    """Recompute recalls (and intervals) of a loaded run from its predictions (``ns``: None
    for :func:`default_ns`).

    Adds ``"stored_recalls"`` (the file's own values at the same N) and ``"matches_stored"``.
    Runs without predictions (recalls-only paper files) return their stored values.
    """
    ns = default_ns(run) if ns is None else ns
    if not run.has_predictions:
        missing = [str(n) for n in ns if str(n) not in run.recalls]
        if missing:
            raise MRNetVLADError(f"{run.path}: has no predictions and no Recall@{missing[0]}")
        stored_iv = (run.intervals or {}).get("recalls") or {}  # the file's own (a table cell's): shown, not "-"
        return {
            "recalls": {str(n): run.recalls[str(n)] for n in ns},
            "intervals": {**run.intervals, "recalls": {str(n): stored_iv[str(n)] for n in ns if str(n) in stored_iv}}
            if stored_iv else None,
            "ranks": None,
            "num_queries": run.num_queries,
            "stored_recalls": {str(n): run.recalls[str(n)] for n in ns},
            "matches_stored": None,
            "from_predictions": False,
        }
    scores = score_ranking(run.predictions, run.positives, ns, run.db_group_size, n_boot, seed=seed)
    stored = {str(n): run.recalls[str(n)] for n in ns if str(n) in run.recalls}
    return {
        "recalls": scores.recalls,
        "intervals": {**interval_settings(n_boot, seed=seed), "recalls": scores.intervals} if n_boot > 0 else None,
        "ranks": scores.ranks,
        "num_queries": scores.num_queries,
        "stored_recalls": stored,
        "matches_stored": all(scores.recalls[k] == v for k, v in stored.items()) if stored else None,
        "from_predictions": True,
    }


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


def files_read(runs: Sequence[RunResults]) -> list[Path]:
    """Every file the runs were read from (an output that is one of them is refused)."""
    return [f for r in runs for f in r.files]


def recall_file(
    path: str | Path,
    json_out: str | Path | None = None,
    ns: Sequence[int] | None = None,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
) -> tuple[str, dict]:
    """Score a results file (ours or the paper's; ``ns`` None: each run's :func:`default_ns`);
    optionally write the scores as JSON.

    A multi-variant results file is scored variant by variant (``FILE#VARIANT`` picks one);
    the document is then ``{"runs": [...]}``. Returns ``(table_text, document)``.
    """
    runs = load_all_results(path, dataset_ground_truth)
    if json_out is not None:
        check_not_input(Path(json_out), files_read(runs), "--json")
    tables, docs = [], []
    for run in runs:
        scored = rescore(run, ns, n_boot, seed)
        docs.append(_doc_for_json(run, scored))
        tables.append(format_recall_table(run.label, scored))
    doc = docs[0] if len(docs) == 1 else {"runs": docs}
    if json_out is not None:
        atomic_write_text(json_out, json.dumps(doc, indent=2) + "\n")
    return "\n\n".join(tables), doc


def _first_difference(xs: Sequence, ys: Sequence) -> int:
    """The first index where ``xs`` and ``ys`` differ (the shorter one's length when one is the other's start)."""
    return next((i for i, (x, y) in enumerate(zip(xs, ys)) if x != y), min(len(xs), len(ys)))


def check_same_queries(a: RunResults, b: RunResults) -> None:
    """Raise :class:`MRNetVLADError` unless both runs score the same queries with the same
    ground truth against one database (query count, per-query positives, the database's
    grouping, and query and database names when both carry them)."""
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
        i = _first_difference(a.query_names, b.query_names)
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
    # positives are database indices: another database (or its crops grouped otherwise) pairs nothing
    if a.db_group_size != b.db_group_size:
        raise MRNetVLADError(f"runs are on different databases: {a.db_group_size} entries per place in {a.path}, "
                             f"{b.db_group_size} in {b.path}")
    if a.database_names is not None and b.database_names is not None and a.database_names != b.database_names:
        i = _first_difference(a.database_names, b.database_names)
        na, nb = (names[i] if i < len(names) else "none" for names in (a.database_names, b.database_names))
        raise MRNetVLADError(f"runs are on different databases: database image {i} is {na} in {a.path} but {nb} "
                             f"in {b.path}")


def compare_runs(
    a: RunResults,
    b: RunResults,
    ns: Sequence[int] | None = None,
    n_boot: int = DEFAULT_N_BOOT,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
) -> dict:
    """Per-N difference A - B with a paired bootstrap interval and an exact McNemar test on
    R@1 (``ns`` None: those of :data:`DEFAULT_NS` both runs' predictions reach). Refuses runs
    on different queries, and N past either run's candidates."""
    check_same_queries(a, b)
    width = min(a.width, b.width)
    ns = ns_within(width) if ns is None else ns
    check_ns_within(width, ns, max(a.db_group_size, b.db_group_size))
    ra = first_correct_rank(a.predictions, a.positives, a.db_group_size)
    rb = first_correct_rank(b.predictions, b.positives, b.db_group_size)
    recall_a, recall_b = recall_from_ranks(ra, ns), recall_from_ranks(rb, ns)
    paired = paired_comparison(ra, rb, ns, n_boot, confidence, seed)
    return {
        "a": {"source": str(a.path), "label": a.label, "recalls": recall_a},
        "b": {"source": str(b.path), "label": b.label, "recalls": recall_b},
        "num_queries": len(ra),
        "difference": paired["difference"],
        "interval": {**interval_settings(n_boot, confidence, seed), "method": "paired " + INTERVAL_METHOD},
        "mcnemar_r1": paired["mcnemar_r1"],
    }


def compare_files(
    path_a: str | Path,
    path_b: str | Path,
    json_out: str | Path | None = None,
    ns: Sequence[int] | None = None,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
) -> tuple[str, dict]:
    """Load two results files, compare them, optionally write the comparison JSON."""
    a, b = (load_results(p, ground_truth=dataset_ground_truth) for p in (path_a, path_b))
    if json_out is not None:
        check_not_input(Path(json_out), files_read([a, b]), "--json")
    cmp = compare_runs(a, b, ns, n_boot, seed=seed)
    if json_out is not None:
        atomic_write_text(json_out, json.dumps(cmp, indent=2) + "\n")
    return format_compare_table(cmp), cmp


def check_recalls_as_predicted(run: RunResults) -> None:
    """Refuse to draw a file's recalls where its own predictions give others (an edited file:
    R@1 50% was drawn while its predictions give 87.4%, and ``compare`` used the latter)."""
    if not run.has_predictions:
        return
    ns = [n for n in default_ns(run) if str(n) in run.recalls]
    if not ns:
        return
    got = rescore(run, ns, n_boot=0)
    off = next((n for n, v in got["stored_recalls"].items() if abs(v - got["recalls"][n]) > 1e-9), None)
    if off is not None:
        raise MRNetVLADError(f"{run.path}: stores R@{off} {got['stored_recalls'][off]:.4f}, but its predictions give "
                             f"{got['recalls'][off]:.4f} (an edited file?); `mrnetvlad recall` re-scores it")


def plot_recall_files(
    paths: Sequence[str | Path], out: str | Path, title: str | None = None, max_n: int | None = None
) -> Path:
    """Recall@N curves of several results files (ours and/or the paper's) in one PNG."""
    if not paths:
        raise MRNetVLADError("plot recall: give at least one results file")
    if max_n is not None and max_n < 1:  # drew an empty plot
        raise MRNetVLADError(f"--max-n: expected >= 1, got {max_n}")
    runs: dict[str, dict[str, float]] = {}
    bands: dict[str, dict] = {}
    loaded = [r for p in paths for r in load_all_results(p, dataset_ground_truth)]
    check_not_input(Path(out), files_read(loaded), "--out")
    for run in loaded:
        check_recalls_as_predicted(run)
        label = run.label
        if run.dataset and run.dataset not in label:
            label = f"{label} [{run.dataset}]"
        if label in runs:  # two one-run files: "BR [corridor]" and "BR [corridor] #2" named neither file
            label = f"{run.path.stem} {label}"
        base, i = label, 2
        while label in runs:
            label, i = f"{base} #{i}", i + 1
        runs[label] = run.recalls
        if run.intervals and run.intervals.get("recalls"):
            bands[label] = run.intervals["recalls"]
    return plot_recall_curves(runs, out, title=title, max_n=max_n, intervals=bands)


def pr_curves_of(run: RunResults, label: str) -> dict[str, dict]:
    """The precision-recall curves a run carries: single frame, multi-match, each sequence."""
    out = {}
    for name, e in (("", run.pr), (" multi-match", run.pr.get("multi_match") or {}),
                    *((f" {s.get('method', 'sequence')} L={n}", s) for n, s in (run.pr.get("sequence") or {}).items())):
        if e.get("pr_curve"):
            out[label + name] = {**e["pr_curve"], "auc_pr": e["auc_pr"], "recall_at_100_precision": e["recall_at_100_precision"]}
    return out


def plot_pr_files(paths: Sequence[str | Path], out: str | Path, title: str | None = None) -> Path:
    """Precision-recall curves of several results files (every variant, sequence and
    multi-match curve they hold) in one PNG."""
    if not paths:
        raise MRNetVLADError("plot pr: give at least one results file")
    curves: dict[str, dict] = {}
    loaded = [r for p in paths for r in load_all_results(p, dataset_ground_truth)]
    check_not_input(Path(out), files_read(loaded), "--out")
    for run in loaded:
        label = run.label if not run.dataset or run.dataset in run.label else f"{run.label} [{run.dataset}]"
        found = pr_curves_of(run, label)
        if not found:
            raise MRNetVLADError(f"{run.path}: {run.label} has no precision-recall curve (written before "
                                 "evaluate recorded one, or a paper file); re-run evaluate")
        for lb, c in found.items():
            base, i = lb, 2
            while lb in curves:
                lb, i = f"{base} #{i}", i + 1
            curves[lb] = c
    return plot_pr_curves(curves, out, title=title)
