"""``mrnetvlad train``: vocabulary -> triplet training -> (PCA) -> (test), from one config.

Datasets come from :func:`mrnetvlad.data.registry.load_dataset`; ``frames`` selects a range of an
aligned traverse pair (Nordland: position = frame index). Ground truth of a selection is
recomputed from positions with the dataset's radius.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from mrnetvlad.config import ModelConfig, from_dict, load_preset, load_yaml, to_dict
from mrnetvlad.data.dataset import Dataset
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import check_writable_dir, write_json
from mrnetvlad.models.model import MRNetVLAD, load_model
from mrnetvlad.pipelines.common import describe_images, seed_everything
from mrnetvlad.training.clustering import build_vocabulary
from mrnetvlad.training.feature_cache import PrefixCache, level_keys
from mrnetvlad.training.trainer import TrainConfig, Trainer

log = logging.getLogger(__name__)


# -- configuration ------------------------------------------------------------------------------
def load_train_config(config: str | Path | None = None, preset: str | None = None, overrides: dict | None = None) -> TrainConfig:
    """A :class:`TrainConfig` from a YAML file or a shipped preset, with top-level overrides."""
    if (config is None) == (preset is None):
        raise MRNetVLADError("train: give exactly one of --config FILE or --preset NAME")
    data = load_yaml(Path(config)) if config is not None else load_preset(preset)
    data = dict(data)
    for k, v in (overrides or {}).items():
        if v is None:
            continue
        if k.startswith("model."):
            data.setdefault("model", {})[k[6:]] = v
        else:
            data[k] = v
    conf = from_dict(TrainConfig, data)
    conf.model = from_dict(ModelConfig, data.get("model")) if isinstance(conf.model, dict) else conf.model
    conf.validate()
    return conf


# -- datasets -----------------------------------------------------------------------------------
def select_frames(dataset: Dataset, frames: Sequence[int] | None, name: str | None = None) -> Dataset:
    """Queries and database rows ``range(*frames)`` of a dataset with positions; positives are
    recomputed within the dataset's radius."""
    if frames is None:
        return dataset
    if not 2 <= len(frames) <= 3:
        raise MRNetVLADError(f"frames: expected [start, stop] or [start, stop, step], got {list(frames)}")
    if dataset.query_positions is None or dataset.db_positions is None or dataset.radius is None:
        raise MRNetVLADError(f"dataset '{dataset.name}': frames need positions and a radius")
    qi = np.arange(*frames)
    qi = qi[(qi >= 0) & (qi < dataset.num_queries)]
    di = np.arange(*frames)
    di = di[(di >= 0) & (di < dataset.num_database)]
    if qi.size == 0 or di.size == 0:
        raise MRNetVLADError(f"frames {list(frames)}: select no image of dataset '{dataset.name}'")
    qpos = np.asarray(dataset.query_positions)[qi]
    dpos = np.asarray(dataset.db_positions)[di]
    qpos2 = qpos[:, None] if qpos.ndim == 1 else qpos
    dpos2 = dpos[:, None] if dpos.ndim == 1 else dpos
    tree = cKDTree(dpos2)
    positives = [np.sort(np.asarray(r, dtype=np.int64)) for r in tree.query_ball_point(qpos2, r=dataset.radius + 1e-9)]
    return Dataset(
        name=name or f"{dataset.name}[{':'.join(map(str, frames))}]",
        queries=[dataset.queries[i] for i in qi],
        database=[dataset.database[i] for i in di],
        positives=positives,
        query_positions=qpos,
        db_positions=dpos,
        radius=dataset.radius,
        meta={**dataset.meta, "frames": list(frames)},
    )


def load_split(spec: str | None, frames: Sequence[int] | None) -> Dataset | None:
    """``load_dataset(spec)`` (``$VARS`` expanded) then :func:`select_frames` (None when no spec)."""
    if spec is None:
        return None
    import os

    from mrnetvlad.data.registry import load_dataset

    return select_frames(load_dataset(os.path.expandvars(spec)), frames)


# -- descriptors of whole sets ----------------------------------------------------------------
@torch.inference_mode()
def describe_set(
    model: MRNetVLAD,
    paths: Sequence[Path],
    variants: Sequence[str],
    scales: str | None = None,
    prefix: PrefixCache | None = None,
    batch_size: int = 8,
    progress: bool = True,
    desc: str = "describe",
) -> dict[str, np.ndarray]:
    """Descriptors of ``paths`` for ``variants`` with the pyramid ``scales`` (default: the
    model's); through the prefix cache when given (identical to the full forward, up to its
    storage dtype)."""
    old = model.config.scales
    if scales is not None:
        model.set_scales(scales)
    try:
        if prefix is None:
            return describe_images(model, list(paths), variants, batch_size, None, progress, desc)
        model.eval()
        keys = level_keys(model)
        rows = prefix.rows(paths)
        out = {v: np.zeros((len(paths), model.descriptor_dim(v)), dtype=np.float32) for v in variants}
        for s in range(0, len(rows), batch_size):
            r = rows[s : s + batch_size]
            need = keys if "BR+MLR" in variants else ["1"]
            levels = prefix.encode(model, r, need)
            base = levels[need.index("1")] if "1" in need else None
            for v in variants:
                out[v][s : s + len(r)] = model.aggregate(levels, v, base).float().cpu().numpy()
        return out
    finally:
        model.set_scales(old)


def score(dataset: Dataset, q: np.ndarray, db: np.ndarray, ns: Sequence[int], bootstrap: int = 0, seed: int = 0) -> dict:
    """Recall@N (and bootstrap 95% intervals) of query vs database descriptors, scored exactly as
    ``mrnetvlad evaluate`` scores them."""
    from mrnetvlad.pipelines.evaluate import EvaluateConfig, score_variant

    ns = tuple(int(n) for n in ns if int(n) <= dataset.num_database) or (1,)
    run = score_variant(dataset, "BR", q, db, EvaluateConfig(top_k=max(ns), bootstrap=bootstrap, seed=seed), ns=ns)
    out = {"recalls": run.recalls}
    if bootstrap > 0:
        out["intervals"] = run.intervals
    return out


def evaluate(model: MRNetVLAD, dataset: Dataset, variants: Sequence[str], scales: str | None, ns: Sequence[int],
             prefix: PrefixCache | None = None, batch_size: int = 8, bootstrap: int = 0, seed: int = 0,
             progress: bool = True) -> dict:
    """Recall@N of each variant on ``dataset`` (database and queries described by ``model``)."""
    db = describe_set(model, dataset.database, variants, scales, prefix, batch_size, progress, "database")
    q = describe_set(model, dataset.queries, variants, scales, prefix, batch_size, progress, "queries")
    return {v: score(dataset, q[v], db[v], ns, bootstrap, seed) for v in variants}


def training_variant(model: MRNetVLAD) -> str:
    """The variant matching the training descriptor: BR+MLR (pyramid union), BR when L=1."""
    return "BR+MLR" if model.pyramid.num_levels > 1 else "BR"


# -- vocabulary ---------------------------------------------------------------------------------
@torch.inference_mode()
def prefix_level_batches(model: MRNetVLAD, prefix: PrefixCache, batch_size: int):
    """A :func:`build_vocabulary` feature source reading the frozen-prefix cache."""

    def batches(paths: Sequence[Path]):
        rows = prefix.rows(paths)
        for s in range(0, len(rows), batch_size):
            yield list(range(s, min(len(rows), s + batch_size))), prefix.encode(model, rows[s : s + batch_size])

    return batches


def vocabulary_from_prefix(model: MRNetVLAD, prefix: PrefixCache, paths: Sequence[Path], conf, progress: bool = True,
                           cache_file: str | Path | None = None) -> float | list[float]:
    """k-means vocabulary exactly like :func:`build_vocabulary`, its features from the prefix cache."""
    key = f"prefix:{conf.key_fields()}:{model.config.scales}:{model.config.num_clusters}:{len(paths)}:{model.config.weights_resolved or model.config.weights}"
    if model.config.scale_clusters is not None:  # shared-vocabulary keys unchanged
        key += f":scale_clusters={list(model.config.scale_clusters)}"
    alpha, _ = build_vocabulary(model, paths, conf, cache_file=cache_file, progress=progress,
                                level_batches=prefix_level_batches(model, prefix, conf.batch_size), cache_key=key)
    return alpha


def fit_vocabulary(model: MRNetVLAD, conf: TrainConfig, train_set: Dataset, prefix: PrefixCache | None, progress: bool = True) -> None:
    """Initialise the vocabulary on the training database (cached in ``conf.vocabulary``)."""
    if prefix is None:
        build_vocabulary(model, train_set.database, conf.cluster, cache_file=conf.vocabulary, progress=progress)
    else:
        vocabulary_from_prefix(model, prefix, train_set.database, conf.cluster, progress, cache_file=conf.vocabulary)


# -- the run ------------------------------------------------------------------------------------
def build_model(conf: TrainConfig) -> MRNetVLAD:
    """The model to train: encoder weights from ``conf.model.weights``, trainable layers set."""
    model = load_model(weights=conf.model.weights, config=conf.model, device=conf.device)
    model.encoder.set_trainable(conf.model.trainable)
    return model


def prepare_prefix(conf: TrainConfig, model: MRNetVLAD, sets: Sequence[Dataset | None], progress: bool = True) -> PrefixCache | None:
    """The frozen-prefix cache of every image of ``sets`` (train, val, test), for the training
    pyramid and the test pyramid, or None when ``cache_frozen_prefix`` is off."""
    if not conf.cache_frozen_prefix:
        return None
    paths: list[Path] = []
    seen = set()
    for ds in sets:
        if ds is None:
            continue
        for p in list(ds.queries) + list(ds.database):
            if str(p) not in seen:
                seen.add(str(p))
                paths.append(p)
    prefix = PrefixCache(paths, model.config.resize, dtype=conf.prefix_dtype)
    old = model.config.scales
    for scales in dict.fromkeys([conf.test_scales or old, old]):
        model.set_scales(scales)
        prefix.build(model, batch_size=conf.batch_size, progress=progress, file=conf.prefix_cache)
    model.set_scales(old)
    log.info("prefix cache: %d images, %.0f MB", len(paths), prefix.memory_bytes() / 2**20)
    return prefix


def main(conf: TrainConfig, out_dir: str | Path, resume: bool = False, progress: bool = True,
         dist: tuple[int, int] = (0, 1), step_callback=None) -> dict:
    """Run the whole chain of ``conf``; writes ``out_dir/{last,best}.pth``, ``history.json``,
    ``results.json``. ``resume``: continue from ``out_dir/last.pth``. Returns the results dict."""
    out_dir = Path(out_dir)
    if dist[0] == 0:
        check_writable_dir(out_dir / "last.pth", "output folder")
    if conf.num_threads:
        torch.set_num_threads(conf.num_threads)
    seed_everything(conf.seed)
    t0 = time.perf_counter()
    train_set = load_split(conf.dataset, conf.frames)
    val_set = load_split(conf.val_dataset, conf.val_frames)
    test_set = load_split(conf.test_dataset, conf.test_frames)
    model = build_model(conf)
    prefix = prepare_prefix(conf, model, [train_set, val_set, test_set], progress)
    timings = {"prefix_seconds": round(time.perf_counter() - t0, 1)}
    t1 = time.perf_counter()
    fit_vocabulary(model, conf, train_set, prefix, progress)
    timings["vocabulary_seconds"] = round(time.perf_counter() - t1, 1)
    ns = conf.recall_ns

    def val_fn(m: MRNetVLAD) -> dict:
        res = evaluate(m, val_set, [training_variant(m)], None, ns, prefix, conf.batch_size, 0, conf.seed, False)
        return next(iter(res.values()))["recalls"]

    history: list = []
    t2 = time.perf_counter()
    if conf.train:
        trainer = Trainer(conf, model, train_set, out_dir, val_fn if val_set is not None else None, prefix, dist,
                          progress, step_callback)
        if resume:
            trainer.load(out_dir / "last.pth")
        history = trainer.fit()
        best = out_dir / "best.pth"
        if best.is_file():
            from mrnetvlad.models.checkpoint import read_checkpoint

            model.load_state_dict(read_checkpoint(best)["state_dict"], strict=False)
    elif dist[0] == 0:
        from mrnetvlad.models.checkpoint import save_checkpoint

        save_checkpoint(model, out_dir / "best.pth", train_config=str(to_dict(conf)))
    timings["train_seconds"] = round(time.perf_counter() - t2, 1)
    results: dict = {"config": to_dict(conf), "history": history, "timings": timings}
    if dist[0] != 0:
        return results
    if conf.fit_pca:
        from mrnetvlad.training.pca import append_pca, fit_pca

        t3 = time.perf_counter()
        fit_pca(model, train_set.database, conf.pca_variants, conf.pca_dim, conf.test_scales, prefix, conf.batch_size, progress)
        append_pca(out_dir / "best.pth", model, out_dir / "best.pth")
        timings["pca_seconds"] = round(time.perf_counter() - t3, 1)
    if test_set is not None:
        t4 = time.perf_counter()
        results["test"] = evaluate(model, test_set, conf.test_variants, conf.test_scales, ns, prefix, conf.batch_size,
                                   conf.bootstrap, conf.seed, progress)
        results["test_dataset"] = {"name": test_set.name, "queries": test_set.num_queries, "database": test_set.num_database}
        timings["test_seconds"] = round(time.perf_counter() - t4, 1)
    timings["total_seconds"] = round(time.perf_counter() - t0, 1)
    write_json(out_dir / "results.json", results)
    return results
