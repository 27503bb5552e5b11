"""``mrnetvlad train``: vocabulary -> triplet training -> (PCA) -> (test), from one config.

Datasets come from :func:`mrnetvlad.data.registry.load_dataset`; ``frames`` selects a range of an
aligned traverse pair (Nordland: position = frame index) with :meth:`Dataset.subset`: the
dataset's positives, re-indexed into the selection. :class:`TrainConfig` is the run's config:
the trainer's settings (:class:`~mrnetvlad.training.trainer.TrainerConfig`) and what the run
reads around them, all top-level keys of one YAML file.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from mrnetvlad.config import (
    ScalesText,
    check_at_least,
    check_variant,
    from_dict,
    load_preset,
    load_yaml,
    to_dict,
)
from mrnetvlad.data.dataset import Dataset
from mrnetvlad.data.registry import absolute_spec, load_dataset
from mrnetvlad.describe import describe_paths
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.writer import write_results
from mrnetvlad.factory import load_model
from mrnetvlad.io import check_writable_dir
from mrnetvlad.io.locks import folder_lock
from mrnetvlad.models.checkpoint import read_checkpoint, save_checkpoint
from mrnetvlad.models.config import ModelConfig
from mrnetvlad.models.fingerprint import model_fingerprint
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.models.pyramid import parse_scales
from mrnetvlad.pipelines.common import seed_everything
from mrnetvlad.training.clustering import ClusterConfig, build_vocabulary
from mrnetvlad.training.feature_cache import PrefixCache
from mrnetvlad.training.trainer import Trainer, TrainerConfig, check_trainable
from mrnetvlad.training.vocabulary_key import images_digest

log = logging.getLogger(__name__)


# -- configuration ------------------------------------------------------------------------------
@dataclass
class TrainConfig(TrainerConfig):
    """A training run (YAML presets in ``mrnetvlad/presets``): the trainer's settings plus the
    model, the datasets, the vocabulary, PCA and the test.

    Dataset fields take :func:`mrnetvlad.data.registry.load_dataset` specs; ``*_frames`` select
    ``[start, stop]`` or ``[start, stop, step]`` of both queries and database (aligned traverses).
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    dataset: str = "mat:pitts30k_train.mat"
    frames: list[int] | None = None
    val_dataset: str | None = None
    val_frames: list[int] | None = None
    test_dataset: str | None = None
    test_frames: list[int] | None = None
    test_variants: list[str] = field(default_factory=lambda: ["BR", "BR+MLR"])
    test_scales: ScalesText | None = "1-10"
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    vocabulary: str | None = None
    train: bool = True
    recall_ns: list[int] = field(default_factory=lambda: [1, 5, 10, 20])
    cache_frozen_prefix: bool = False
    prefix_cache: str | None = None
    prefix_dtype: str = "float16"
    device: str = "cpu"
    # the encoder's arithmetic (fp32, bf16, auto) wherever it runs: feature-cache refreshes,
    # evaluations and the training steps' forward (``bf16: true`` adds CUDA autocast around a step)
    precision: str = "fp32"
    num_threads: int | None = None
    fit_pca: bool = False
    pca_dim: int = 4096
    pca_variants: list[str] = field(default_factory=lambda: ["BR", "BR+MLR"])
    bootstrap: int = 1000

    def validate(self) -> None:
        super().validate()
        self.cluster.validate()
        check_at_least(self, pca_dim=1, bootstrap=0, num_threads=1)  # else found after training (pca_dim 0: a traceback)
        if not self.recall_ns or min(self.recall_ns) < 1:  # found after k-means, without the field's name
            raise MRNetVLADError(f"recall_ns: expected N values >= 1, got {self.recall_ns}")
        for name in ("test_variants", "pca_variants"):  # a typo failed after training, with no field named
            for v in getattr(self, name):
                try:
                    check_variant(v)
                except MRNetVLADError as err:
                    raise MRNetVLADError(f"{name}: {err}") from None
        if self.cache_frozen_prefix and self.random_resize:
            raise MRNetVLADError("random_resize: cannot be combined with cache_frozen_prefix")
        scale_clusters = getattr(self.model, "scale_clusters", None)
        if scale_clusters is not None:
            if self.random_resize:
                raise MRNetVLADError(
                    "random_resize: cannot be combined with model.scale_clusters (a randomly resized image "
                    "belongs to no pyramid level's vocabulary)"
                )
            if self.test_scales is not None and parse_scales(self.test_scales) != parse_scales(self.model.scales):
                raise MRNetVLADError(
                    f"test_scales: {self.test_scales!r} differs from model.scales {self.model.scales!r}, but a "
                    "scale-specific vocabulary (model.scale_clusters) is tied to its pyramid"
                )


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


#: The checkpoint entry that records the run's config (read by ``fit-pca`` and ``train --resume``).
TRAIN_CONFIG_KEY = "train_config"


def train_config_record(conf: TrainConfig) -> dict[str, str]:
    """The checkpoint entry recording ``conf``: its dict as a JSON string (weights_only-safe).
    Every checkpoint of a run (trained or not) records it this one way."""
    return {TRAIN_CONFIG_KEY: json.dumps(to_dict(conf))}


def read_train_config(checkpoint: str | Path) -> dict:
    """The run config recorded in ``checkpoint`` (as a dict), or a clear error when it has none."""
    data = read_checkpoint(checkpoint)
    text = data.get(TRAIN_CONFIG_KEY)
    try:
        conf = json.loads(text) if isinstance(text, str) else None
    except ValueError:
        conf = None
    if not isinstance(conf, dict):
        raise MRNetVLADError(f"checkpoint {checkpoint}: {TRAIN_CONFIG_KEY} holds no JSON training config")
    return conf


def read_epoch(checkpoint: str | Path) -> int | None:
    """The epochs a run's ``last.pth`` has trained (None when it records none)."""
    state = read_checkpoint(checkpoint).get("train_state")
    return int(state["epoch"]) if isinstance(state, dict) and "epoch" in state else None


# -- datasets -----------------------------------------------------------------------------------
def load_split(spec: str | None, frames: Sequence[int] | None) -> Dataset | None:
    """``load_dataset(spec)`` (``$VARS`` expanded; None when no spec), restricted to the queries
    and database rows ``range(*frames)`` (clipped to each side) when ``frames`` is given."""
    if spec is None:
        return None
    dataset = load_dataset(os.path.expandvars(spec))
    if frames is None:
        return dataset
    if not 2 <= len(frames) <= 3:
        raise MRNetVLADError(f"frames: expected [start, stop] or [start, stop, step], got {list(frames)}")
    if len(frames) == 3 and int(frames[2]) < 1:  # np.arange with step 0: a ZeroDivisionError
        raise MRNetVLADError(f"frames: the step must be >= 1, got {list(frames)}")
    qi, di = np.arange(*frames), np.arange(*frames)
    qi = qi[(qi >= 0) & (qi < dataset.num_queries)]
    di = di[(di >= 0) & (di < dataset.num_database)]
    if qi.size == 0 or di.size == 0:
        raise MRNetVLADError(f"frames {list(frames)}: select no image of dataset '{dataset.name}'")
    return dataset.subset(qi, di, name=f"{dataset.name}[{':'.join(map(str, frames))}]", meta={"frames": list(frames)})


def score(dataset: Dataset, q: np.ndarray, db: np.ndarray, ns: Sequence[int], bootstrap: int = 0, seed: int = 0,
          variant: str = "BR", fingerprint: str | None = None) -> dict:
    """The results entry (``docs/results.md``) of query vs database descriptors, scored exactly
    as ``mrnetvlad evaluate`` scores them (exact search, Recall@N of ``ns`` within the database)."""
    from mrnetvlad.evaluation.writer import variant_entry
    from mrnetvlad.pipelines.evaluate import EvaluateConfig
    from mrnetvlad.pipelines.score import score_variant

    ns = tuple(int(n) for n in ns if int(n) <= dataset.num_database) or (1,)
    run = score_variant(dataset, variant, q, db, EvaluateConfig(top_k=max(ns), bootstrap=bootstrap, seed=seed), ns=ns)
    return variant_entry(
        dataset=dataset.name, variant=variant, method="mrnetvlad", recalls=run.recalls, intervals=run.intervals,
        num_queries=dataset.num_queries, num_database=dataset.num_database, descriptor_dim=run.dim,
        index=run.index_info, predictions_file=None, config={"bootstrap": bootstrap, "seed": seed, "recall_ns": list(ns)},
        fingerprint=fingerprint, pr=run.pr,  # precision-recall as evaluate's entries (docs/results.md): it had none
    )


def evaluate(model: MRNetVLAD, dataset: Dataset, variants: Sequence[str], scales: str | None, ns: Sequence[int],
             prefix: PrefixCache | None = None, batch_size: int = 8, bootstrap: int = 0, seed: int = 0,
             progress: bool = True) -> dict:
    """Results entries ``{variant: entry}`` of each variant on ``dataset`` (database and queries
    described by ``model``)."""
    with model.scales_set_to(scales):
        db = describe_paths(model, dataset.database, variants, batch_size,
                            prefix.view(model, dataset.database) if prefix else None, progress=progress, desc="database")
        q = describe_paths(model, dataset.queries, variants, batch_size,
                           prefix.view(model, dataset.queries) if prefix else None, progress=progress, desc="queries")
        fingerprints = {v: model_fingerprint(model, v) for v in variants}  # as evaluate records (it was null)
    return {v: score(dataset, q[v], db[v], ns, bootstrap, seed, v, fingerprints[v]) for v in variants}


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


# A training run's vocabulary cache (its config's ``vocabulary``) fitted on other images or settings.
TRAIN_HINT = "set vocabulary to another file for the new one, or delete it"


def vocabulary_from_prefix(model: MRNetVLAD, prefix: PrefixCache, paths: Sequence[Path], conf, progress: bool = True,
                           cache_file: str | Path | None = None) -> float | list[float]:
    """k-means vocabulary exactly like :func:`build_vocabulary`, its features from the prefix cache."""
    key = (f"prefix:{conf.key_fields()}:{model.config.scales}:{model.config.num_clusters}:{len(paths)}:"
           f"{model.config.weights_resolved or model.config.weights}:{images_digest(paths)}")  # which images: another
    # training set of as many images was given this vocabulary
    if model.config.scale_clusters is not None:  # shared-vocabulary keys unchanged
        key += f":scale_clusters={list(model.config.scale_clusters)}"
    alpha, _ = build_vocabulary(model, paths, conf, cache_file=cache_file, progress=progress,
                                level_batches=prefix_level_batches(model, prefix, conf.batch_size), cache_key=key,
                                hint=TRAIN_HINT)
    return alpha


def fit_vocabulary(model: MRNetVLAD, conf: TrainConfig, train_set: Dataset, prefix: PrefixCache | None, progress: bool = True) -> None:
    """Initialise the vocabulary on the training database (cached in ``conf.vocabulary``)."""
    if prefix is None:
        build_vocabulary(model, train_set.database, conf.cluster, cache_file=conf.vocabulary, progress=progress,
                         hint=TRAIN_HINT)
    else:
        vocabulary_from_prefix(model, prefix, train_set.database, conf.cluster, progress, cache_file=conf.vocabulary)


# -- the run ------------------------------------------------------------------------------------
def build_model(conf: TrainConfig) -> MRNetVLAD:
    """The model to train: encoder weights from ``conf.model.weights``, trainable layers set."""
    model = load_model(weights=conf.model.weights, config=conf.model, device=conf.device)
    conf.model = model.config  # the run records the model's config as resolved (weights, D, trainable)
    model.encoder.set_trainable(conf.model.trainable)
    model.set_precision(conf.precision)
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


def main(conf: TrainConfig | dict, out_dir: str | Path, resume: bool = False, progress: bool = True,
         dist: tuple[int, int] = (0, 1), step_callback=None) -> dict:
    """Run the whole chain of ``conf`` (a :class:`TrainConfig` or a dict of its fields); writes
    ``out_dir/{last,best}.pth``, ``history.json``, ``results.json``. ``resume``: continue from
    ``out_dir/last.pth``. Returns the results dict."""
    conf = from_dict(TrainConfig, conf)
    out_dir = Path(out_dir)
    if not resume:  # recorded absolute: fit-pca and --resume from another folder read the same images
        conf.dataset, conf.val_dataset, conf.test_dataset = (
            None if d is None else absolute_spec(d) for d in (conf.dataset, conf.val_dataset, conf.test_dataset))
        # the caches too: relative, a `--resume` from another folder fitted (and wrote) a second vocabulary there
        conf.vocabulary, conf.prefix_cache = (None if f is None else os.path.abspath(f)
                                              for f in (conf.vocabulary, conf.prefix_cache))
    if dist[0] != 0:  # DDP: the other ranks write nothing
        return _run(conf, out_dir, resume, progress, dist, step_callback)
    check_writable_dir(out_dir / "last.pth", "output folder")
    def busy(pid: str) -> str:
        return (f"output folder {out_dir}: another training (process {pid}) writes into it; wait for it to end, "
                "or give another --out")

    def wrote(folder: Path) -> bool:
        return any(p.name != "lock" for p in folder.iterdir())

    # two trainings into one folder overwrote each other's checkpoints
    with folder_lock(out_dir, f"output folder {out_dir}", busy, keep=wrote):
        if not resume and (out_dir / "last.pth").exists():  # a second `train --out R` replaced R's run
            raise MRNetVLADError(f"output folder {out_dir}: holds a training run (last.pth); continue it with "
                                 f"`mrnetvlad train --resume {out_dir}`, or give another --out")
        return _run(conf, out_dir, resume, progress, dist, step_callback)


def _run(conf: TrainConfig, out_dir: Path, resume: bool, progress: bool, dist: tuple[int, int],
         step_callback) -> dict:
    """:func:`main` once its output folder is this process's (rank 0 holds its lock)."""
    if conf.num_threads:
        torch.set_num_threads(conf.num_threads)
    seed_everything(conf.seed)
    t0 = time.perf_counter()
    train_set = load_split(conf.dataset, conf.frames)
    val_set = load_split(conf.val_dataset, conf.val_frames)
    test_set = load_split(conf.test_dataset, conf.test_frames)
    if conf.train:
        check_trainable(train_set, conf.mining)  # before the prefix cache and the k-means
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
                          progress, step_callback, extras=train_config_record(conf))
        if resume:
            trainer.load(out_dir / "last.pth")
        history = trainer.fit()
        best = out_dir / "best.pth"
        if best.is_file():
            model.load_state_dict(read_checkpoint(best)["state_dict"], strict=False)
    elif dist[0] == 0:
        save_checkpoint(model, out_dir / "best.pth", **train_config_record(conf))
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
    write_results(out_dir / "results.json", results)
    return results
