"""``mrnetvlad evaluate``: Recall@N of one descriptor variant on a dataset.

Describes the database and the queries, searches with faiss, scores Recall@N with bootstrap
95% intervals, and writes (atomically) a results JSON plus the per-query predictions (top-k
database indices and similarities) so any run can be re-scored and compared later.
Without a trained checkpoint the vocabulary comes from k-means on the database images.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mrnetvlad.config import check_variant, from_dict, parse_resize, to_dict
from mrnetvlad.data.dataset import Dataset
from mrnetvlad.data.registry import load_dataset
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation import results as results_io
from mrnetvlad.evaluation.intervals import bootstrap_recall_intervals
from mrnetvlad.evaluation.recall import first_correct_rank, recall_at_n
from mrnetvlad.io import check_writable_dir, write_json
from mrnetvlad.pipelines.common import (
    describe_images,
    ensure_vocabulary,
    make_model,
    seed_everything,
)
from mrnetvlad.pipelines.methods import BASELINE_METHODS, MethodOutput, check_method, run_baseline
from mrnetvlad.retrieval.search import search_with_info
from mrnetvlad.training.clustering import ClusterConfig

log = logging.getLogger(__name__)

RECALL_NS = (1, 5, 10, 20, 50, 100)


@dataclass
class EvaluateConfig:
    """Settings of ``evaluate`` (and of each variant the demo runs)."""

    dataset: str = "corridor"
    variants: list[str] = field(default_factory=lambda: ["BR"])
    method: str = "mrnetvlad"
    resize: str | None = "640x480"
    scales: str | None = None
    weights: str = "auto"
    checkpoint: str | None = None
    vocabulary: str | None = None
    batch_size: int = 8
    top_k: int = 100
    index: str = "flat"
    index_params: dict = field(default_factory=dict)  # e.g. {"nprobe": 128} (retrieval.search)
    radius: float | None = None
    seed: int = 0
    bootstrap: int = 1000
    skip_small_levels: bool = False
    cluster: ClusterConfig = field(default_factory=ClusterConfig)


@dataclass
class VariantRun:
    """Everything one variant's evaluation produced."""

    variant: str
    recalls: dict[str, float]
    intervals: dict[str, list[float]]
    predictions: np.ndarray
    similarities: np.ndarray
    index_info: dict
    dim: int


def score_variant(
    dataset: Dataset,
    variant: str,
    q_desc: np.ndarray,
    db_desc: np.ndarray,
    conf: EvaluateConfig,
    ranked: tuple[np.ndarray, np.ndarray] | None = None,
    ns: tuple[int, ...] | None = None,
) -> VariantRun:
    """Search (or take the method's own ranking) and score one variant's descriptors.

    ``ns``: the Recall@N values (default: those of 1, 5, 10, 20, 50, 100 within ``top_k``).
    """
    if not np.isfinite(q_desc).all() or not np.isfinite(db_desc).all():
        raise MRNetVLADError(f"{variant}: descriptors contain NaN or inf (check the weights)")
    if ranked is None:
        sims, preds, info = search_with_info(db_desc, q_desc, conf.top_k, index=conf.index,
                                             index_params=conf.index_params)
    else:
        preds, sims = ranked
        info = {"index": "method similarity", "k": int(preds.shape[1])}
    if ns is None:
        ns = tuple(n for n in RECALL_NS if n <= max(1, preds.shape[1])) or (1,)
    recalls = recall_at_n(preds, dataset.positives, ns=ns, db_group_size=dataset.db_group_size)
    ranks = first_correct_rank(preds, dataset.positives, dataset.db_group_size)
    intervals = bootstrap_recall_intervals(ranks, ns, n_boot=conf.bootstrap, seed=conf.seed) if conf.bootstrap > 0 else {}
    return VariantRun(variant, recalls, intervals, preds, sims, info, int(q_desc.shape[1]))


def describe_dataset(dataset: Dataset, conf: EvaluateConfig, progress: bool = True) -> tuple[dict, dict, dict]:
    """Query and database descriptors of every variant asked, and model information.

    ``conf.method`` ``netvlad`` is the same model with one resolution (L=1).
    """
    scales = "1" if conf.method == "netvlad" else conf.scales
    model = make_model(conf.weights, conf.checkpoint, scales, conf.resize, skip_small_levels=conf.skip_small_levels)
    seed_everything(conf.seed)
    kept = ensure_vocabulary(
        model, dataset.database, Path(conf.vocabulary) if conf.vocabulary else None,
        conf.cluster, keep_levels=True, progress=progress,
    )
    db = describe_images(model, dataset.database, conf.variants, conf.batch_size, kept, progress, "database")
    q = describe_images(model, dataset.queries, conf.variants, conf.batch_size, None, progress, "queries")
    return q, db, {"model": to_dict(model.config), "vocabulary": "checkpoint" if conf.checkpoint else "k-means on database"}


def describe_with_method(dataset: Dataset, conf: EvaluateConfig, progress: bool = True) -> dict[str, MethodOutput]:
    """Descriptors of every variant of ``conf.method`` (one encoder pass for model methods)."""
    check_method(conf.method, conf.variants)
    if conf.method in BASELINE_METHODS:
        return {"BR": run_baseline(conf.method, dataset, conf, conf.top_k, progress)}
    t0 = time.perf_counter()
    q, db, extra = describe_dataset(dataset, conf, progress)
    extra["describe_seconds"] = round(time.perf_counter() - t0, 2)
    return {v: MethodOutput(v, q[v], db[v], extra) for v in conf.variants}


def write_predictions(path: Path, run: VariantRun, dataset: Dataset) -> Path:
    """Per-query top-k indices, similarities and the ground truth used (``.npz``, atomic)."""
    return results_io.write_predictions(
        path, run.predictions, run.similarities, positives=dataset.positives,
        db_group_size=dataset.db_group_size,
        query_names=[str(p) for p in dataset.queries], database_names=[str(p) for p in dataset.database],
    )


def variant_results(run: VariantRun, dataset: Dataset, predictions_file: Path | None, conf: EvaluateConfig, extra: dict) -> dict:
    """The results-JSON entry of one variant."""
    return {
        "dataset": dataset.name,
        "variant": run.variant,
        "method": conf.method,
        "recalls": run.recalls,
        "intervals": run.intervals,
        "num_queries": dataset.num_queries,
        "num_database": dataset.num_database,
        "descriptor_dim": run.dim,
        "index": run.index_info,
        "predictions_file": predictions_file.name if predictions_file else None,
        "config": {**to_dict(conf), **extra},
    }


def main(conf: EvaluateConfig | dict, json_path: Path | None = None, progress: bool = True) -> dict:
    """Evaluate every variant of ``conf`` (an :class:`EvaluateConfig` or a dict of its fields);
    writes ``json_path`` (one variant: its results at the top level; several:
    ``{"variants": {...}}``). Returns the results dict."""
    conf = from_dict(EvaluateConfig, conf)
    for v in conf.variants:
        check_variant(v)
    parse_resize(conf.resize)
    check_method(conf.method, conf.variants)
    if json_path is not None:
        check_writable_dir(Path(json_path), "results file")
    dataset = load_dataset(conf.dataset, radius=conf.radius)
    outputs = describe_with_method(dataset, conf, progress)
    results = {}
    for v, out in outputs.items():
        run = score_variant(dataset, v, out.queries, out.database, conf, out.ranked)
        pred_file = None
        if json_path is not None:
            stem = Path(json_path).with_suffix("")
            pred_file = write_predictions(stem.with_name(f"{stem.name}.{v.replace('+', '_')}.predictions.npz"), run, dataset)
        results[v] = variant_results(run, dataset, pred_file, conf, out.info)
    out = next(iter(results.values())) if len(results) == 1 else {"variants": results, "config": to_dict(conf)}
    if json_path is not None:
        write_json(json_path, out)
    return out
