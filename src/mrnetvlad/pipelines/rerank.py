"""``evaluate --rerank patches[:KEY=VALUE,...]``: re-rank the top K of the global retrieval by
multi-resolution patch matching (``docs/patch_rerank.md``).

The settings string is ``patches`` then, after a colon, ``KEY=VALUE`` pairs separated by commas;
a list value continues over the commas that follow it (``patches:sizes=2,5,8,levels=1,2,k=20``).
Patch descriptors (:mod:`mrnetvlad.models.patches`) come from the run's model (its encoder and
vocabulary) on the levels asked, PCA-reduced with a projection fitted on database patches, and
are kept in a patch file (``cache``; default ``RESULTS.patches.h5`` beside the results) that a
later run with the same model and compatible settings reads instead of describing again. The
matching and scoring are :mod:`mrnetvlad.retrieval.rerank`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mrnetvlad.config import parse_resize
from mrnetvlad.data.dataset import Dataset
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.pr import ranking_pr
from mrnetvlad.evaluation.scoring import score_ranking
from mrnetvlad.models.backbones import backbone_class
from mrnetvlad.models.fingerprint import check_same_model
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.models.pyramid import PyramidSpec, level_size
from mrnetvlad.pipelines.patch_files import PatchStore, covers, describing_into, load_or_describe
from mrnetvlad.pipelines.rerank_settings import RerankSettings, parse_rerank
from mrnetvlad.pipelines.score import VariantRun
from mrnetvlad.retrieval.rerank import rerank_query, size_groups

__all__ = ["Reranker", "RerankSettings", "make_reranker", "model_of_settings", "parse_rerank", "rerank_run"]


# -- re-ranking a run -------------------------------------------------------------------------------
def rerank_predictions(store: PatchStore, q_names: Sequence[str], db_names: Sequence[str], predictions: np.ndarray,
                       similarities: np.ndarray, settings: RerankSettings, seed: int = 0,
                       progress: bool = True) -> tuple[np.ndarray, np.ndarray, float]:
    """Predictions with each query's top ``k`` re-ordered by patch matching (the rest as they
    were; each candidate keeps its global similarity). Returns them and seconds per query."""
    spec = settings.spec()
    steps = {(s, lv): float(lv * store.cell * st) for s, st in zip(spec.sizes, spec.strides, strict=True)
             for lv in spec.levels}
    match = settings.match(seed)
    k = min(settings.k, predictions.shape[1])
    db_groups: dict[int, list] = {}
    preds, sims = predictions.copy(), similarities.copy()
    t0 = time.perf_counter()
    for qi in tqdm(range(len(q_names)), desc="re-rank", unit="query", disable=not progress or None, leave=False):
        # a compressed index's empty slots (-1, last) stay out: db_names[-1] was the last image, moved to the top
        kq = int((predictions[qi, :k] >= 0).sum())
        cands = predictions[qi, :kq]
        for c in cands:
            if int(c) not in db_groups:
                db_groups[int(c)] = size_groups(store.patches[db_names[int(c)]], spec.sizes, steps)
        query = size_groups(store.patches[q_names[qi]], spec.sizes, steps)
        order, _ = rerank_query(query, [db_groups[int(c)] for c in cands], match, spec.sizes, similarities[qi, :kq])
        preds[qi, :kq], sims[qi, :kq] = cands[order], similarities[qi, :kq][order]
    per_query = (time.perf_counter() - t0) / max(1, len(q_names))
    return preds, sims, per_query


def rerank_run(dataset: Dataset, run: VariantRun, store: PatchStore, q_names: Sequence[str], db_names: Sequence[str],
               settings: RerankSettings, n_boot: int, seed: int, progress: bool = True) -> tuple[VariantRun, dict]:
    """The re-ranked run of a scored global ``run`` and the results fields of the re-ranking
    (``global_recalls``, ``global_intervals``, ``global_pr``, ``rerank``)."""
    preds, sims, per_query = rerank_predictions(store, q_names, db_names, run.predictions, run.similarities,
                                                settings, seed, progress)
    ns = [int(n) for n in run.recalls]
    scores = score_ranking(preds, dataset.positives, ns, dataset.db_group_size, n_boot=n_boot, seed=seed)
    # precision-recall after re-ranking: the new top-1's (global) similarity is what a threshold sweeps
    best = np.where(preds[:, 0] >= 0, sims[:, 0], np.nan) if preds.shape[1] else np.full(len(preds), np.nan)
    pr = None if run.pr is None else ranking_pr(scores.ranks, best, dataset.positives)
    new = dataclasses.replace(run, recalls=scores.recalls, intervals=scores.intervals, predictions=preds,
                              similarities=sims, pr=pr)
    k = int(min(settings.k, preds.shape[1]))  # what ran, in the settings too (they said the default 100)
    info = {"method": "patches", "settings": settings.as_ran(k), "k": k,
            "cell": store.cell, "seconds_per_query": round(per_query, 4), "patch_seconds": round(store.seconds, 2),
            "patches_per_image": round(float(np.mean([len(p) for p in store.patches.values()])), 1),
            "patch_bytes_per_image": round(store.bytes_per_image(), 1)}
    return new, {"global_recalls": run.recalls, "global_intervals": run.intervals, "global_pr": run.pr, "rerank": info}


class Reranker:
    """The re-ranking step of one ``evaluate`` run: its settings, the run's model (handed over
    by the describing step, or built from the run's settings when descriptors came from files)
    and where the patch file goes."""

    def __init__(self, spec: str, json_path: Path | None = None, batch_size: int = 8, seed: int = 0,
                 progress: bool = True) -> None:
        self.settings = parse_rerank(spec)
        self.json_path = None if json_path is None else Path(json_path)
        self.batch_size, self.seed, self.progress = batch_size, seed, progress
        self.model: MRNetVLAD | None = None
        #: The global (not re-ranked) results entry of each variant, once re-ranked.
        self.global_entries: dict[str, dict] = {}

    def keep_model(self, model: MRNetVLAD) -> None:
        """Called with the model that described the run (its encoder and vocabulary make the patches)."""
        self.model = model

    def cache_path(self, variant: str) -> Path | None:
        if self.settings.cache:
            return Path(self.settings.cache)
        if self.json_path is None:
            return None
        stem = self.json_path.with_suffix("")
        return stem.with_name(f"{stem.name}.{variant.replace('+', '_')}.patches.h5")

    @contextlib.contextmanager
    def writing(self, names: Sequence[str], variants: Sequence[str]) -> Iterator[None]:
        """Hold the lock of each patch file the run may describe into, from before any work: a
        second run into one patch file is refused at once, not after describing its global
        descriptors (minutes on a real dataset)."""
        with contextlib.ExitStack() as stack:
            for cache in dict.fromkeys(self.cache_path(v) for v in variants):  # cache= is one file for all
                stack.enter_context(describing_into(cache, list(names)))
            yield

    def apply(self, dataset: Dataset, run: VariantRun, fingerprint: str | None, q_names: Sequence[str],
              db_names: Sequence[str], n_boot: int, build_model=None,
              global_descriptors: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[VariantRun, dict]:
        """Re-rank a scored global run. ``build_model()`` gives the model when none was kept (the
        run's descriptors came from files) and patches must be described."""
        names = dict(zip(q_names, dataset.queries, strict=True)) | dict(zip(db_names, dataset.database, strict=True))
        cache = self.cache_path(run.variant)
        model = self.model
        if model is None and build_model is not None and not covers(cache, list(names)):
            model = build_model()
        globals_by_name = None
        if global_descriptors is not None:
            qd, dd = global_descriptors
            globals_by_name = dict(zip(q_names, qd, strict=True)) | dict(zip(db_names, dd, strict=True))
        store = load_or_describe(self.settings, fingerprint, names, db_names, model, cache,
                                 f"the {run.variant} descriptors of this run", self.batch_size, self.seed,
                                 self.progress, globals_by_name, run.variant)
        new, fields = rerank_run(dataset, run, store, q_names, db_names, self.settings, n_boot, self.seed, self.progress)
        fields["rerank"]["patch_file"] = None if cache is None else cache.name if self.json_path and \
            cache.parent == self.json_path.parent else str(cache)
        return new, fields



def model_of_settings(conf, variant: str, fingerprint: str | None) -> MRNetVLAD:
    """The model an ``evaluate --features`` run's settings name (``--checkpoint``, or weights
    with ``--vocabulary``), refused unless it made the feature files (same fingerprint)."""
    from mrnetvlad.models.fingerprint import model_fingerprint
    from mrnetvlad.training.clustering import load_vocabulary_file

    model = conf.build_model()
    if conf.checkpoint is None:
        if not conf.vocabulary or not Path(conf.vocabulary).is_file():
            raise MRNetVLADError("--rerank with --features: describing patches needs the model of the feature files: "
                                 "--checkpoint, or --vocabulary FILE (the extraction's vocabulary cache)")
        load_vocabulary_file(model, Path(conf.vocabulary))
    check_same_model(model_fingerprint(model, variant), fingerprint, "the model of these settings (--checkpoint / "
                     "--weights / --vocabulary / --resize / --scales)", "the feature files")
    return model


def make_reranker(conf, json_path: Path | None, progress: bool = True) -> Reranker:
    """The re-ranking of an ``evaluate`` run (``conf.rerank``), refused up front where it cannot
    run: a method without the mrnetvlad model, or several variants (one patch file each run)."""
    reranker = Reranker(conf.rerank, json_path, conf.batch_size, conf.seed, progress)
    if conf.method not in ("mrnetvlad", "netvlad"):
        raise MRNetVLADError(f"--rerank: needs the mrnetvlad model's encoder and vocabulary; method {conf.method!r} "
                             "has none (use mrnetvlad or netvlad)")
    if not conf.features and len(conf.variants) != 1:
        raise MRNetVLADError(f"--rerank: one --variant per run (got {', '.join(conf.variants)})")
    _check_map_sizes(reranker.settings, conf)
    return reranker


def _check_map_sizes(settings: RerankSettings, conf) -> None:
    """Refuse, before anything is described, patch sizes larger than the map of a level at the
    run's ``--resize`` (VGG-16's map is floor(size / 16); each image is checked again anyway)."""
    size = parse_resize(conf.resize)
    if size is None or (conf.backbone or "vgg16") != "vgg16" or conf.checkpoint:
        return
    spec = settings.spec()
    stride = backbone_class("vgg16").stride
    pyramid = PyramidSpec("stride", spec.levels)
    maps = {}
    for i, lv in enumerate(spec.levels):
        h, w = level_size(size[1], size[0], pyramid, i)
        maps[lv] = (h // stride, w // stride)
    spec.check_fits(maps, f"{size[0]}x{size[1]} images")
