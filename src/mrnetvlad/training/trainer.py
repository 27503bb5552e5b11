"""Triplet training of MR-NetVLAD (paper section III-C / IV-B), resumable and DDP-ready.

One epoch: the trainable queries in a seeded random order (optionally capped at
``queries_per_epoch``); every ``cache_refresh`` queries the mining feature cache of every
training image is rebuilt with the current model; each batch of ``batch_queries`` queries is
mined (best positive, 10 hardest violating negatives of 1000 samples + the cached ones) and one
SGD step is taken on the triplet loss. After each epoch: StepLR, validation Recall@N, the
``last.pth`` checkpoint (everything to resume exactly: model, optimiser, scheduler, the
hard-negative cache, Python/numpy/torch RNG states, history, and what the run adds: its config)
and ``best.pth`` (by R@5).
"""

from __future__ import annotations

import json
import logging
import math
import random
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from mrnetvlad.config import check_at_least
from mrnetvlad.data.dataset import Dataset
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.checkpoint import read_checkpoint, save_checkpoint
from mrnetvlad.training.feature_cache import PrefixCache, TrainEncoder, refresh_descriptors
from mrnetvlad.training.loss import TripletLoss
from mrnetvlad.training.mining import HardNegativeCache, MiningConfig, Triplet, TripletMiner

log = logging.getLogger(__name__)


@dataclass
class TrainerConfig:
    """What the :class:`Trainer` reads: mining, optimiser, schedule, epochs, batches, seed.

    A training run's settings (datasets, vocabulary, PCA, test: ``pipelines.train.TrainConfig``)
    extend these; the YAML presets in ``mrnetvlad/presets`` hold both, at the top level.
    """

    mining: MiningConfig = field(default_factory=MiningConfig)
    lr: float = 1e-4
    momentum: float = 0.9
    weight_decay: float = 1e-3
    lr_step: int = 5
    lr_gamma: float = 0.5
    epochs: int = 35
    batch_queries: int = 4
    cache_refresh: int = 1000
    queries_per_epoch: int | None = None
    patience: int = 10
    seed: int = 123
    batch_size: int = 8
    random_resize: list[int] | None = None
    bf16: bool = False
    tensorboard: bool = False

    def validate(self) -> None:
        self.mining.validate()
        # patience 0 trained no epoch and reported success; queries_per_epoch -3 trained on all but 3
        check_at_least(self, epochs=1, batch_queries=1, cache_refresh=1, batch_size=1, lr_step=1, seed=0, patience=1,
                       queries_per_epoch=1)
        # torch's own checks came after k-means, as tracebacks (momentum -1), or never (lr NaN)
        for name, value, ok, want in (("lr", self.lr, self.lr > 0, "> 0"),
                                      ("momentum", self.momentum, self.momentum >= 0, ">= 0"),
                                      ("weight_decay", self.weight_decay, self.weight_decay >= 0, ">= 0"),
                                      ("lr_gamma", self.lr_gamma, self.lr_gamma > 0, "> 0")):
            if not (math.isfinite(value) and ok):
                raise MRNetVLADError(f"{name}: expected a finite number {want}, got {value}")
        if self.random_resize and any(int(f) < 1 for f in self.random_resize):
            raise MRNetVLADError("random_resize: factors must be >= 1")


# -- RNG state (weights_only-loadable) ---------------------------------------------------------
def rng_state(np_rng: np.random.Generator, torch_gen: torch.Generator) -> dict:
    """Python, numpy (global and the trainer's) and torch RNG states as plain, safe types."""
    py = random.getstate()
    return {
        "python": json.dumps([py[0], list(py[1]), py[2]]),
        "numpy_global": json.dumps(_np_legacy_state()),
        "numpy": json.dumps(np_rng.bit_generator.state),
        "torch": torch.get_rng_state(),
        "torch_generator": torch_gen.get_state(),
    }


def _np_legacy_state() -> list:
    s = np.random.get_state()  # noqa: NPY002 - saved so third-party use stays reproducible
    return [s[0], s[1].tolist(), int(s[2]), int(s[3]), float(s[4])]


def set_rng_state(state: dict, np_rng: np.random.Generator, torch_gen: torch.Generator) -> None:
    """Restore what :func:`rng_state` saved."""
    v, inner, gauss = json.loads(state["python"])
    random.setstate((v, tuple(inner), gauss))
    s = json.loads(state["numpy_global"])
    np.random.set_state((s[0], np.asarray(s[1], dtype=np.uint32), s[2], s[3], s[4]))  # noqa: NPY002
    np_rng.bit_generator.state = json.loads(state["numpy"])
    torch.set_rng_state(state["torch"])
    torch_gen.set_state(state["torch_generator"])


class _Describe(nn.Module):
    """The training forward as a module (so DDP can wrap it)."""

    def __init__(self, model: nn.Module, encoder: TrainEncoder) -> None:
        super().__init__()
        self.model = model
        self._encoder = encoder

    def forward(self, indices: list[int], generator: torch.Generator | None = None) -> torch.Tensor:
        return self._encoder.descriptors(indices, generator)


def check_trainable(train_set: Dataset, mining: MiningConfig, neg_cache: HardNegativeCache | None = None) -> TripletMiner:
    """The triplet miner of ``train_set`` (over ``neg_cache``), refused for a training set without
    positions, or one where no query has both a positive and a negative under ``mining`` (e.g.
    infinite radii): asked before the prefix cache and the k-means, which took two minutes
    before the refusal."""
    if train_set.query_positions is None or train_set.db_positions is None:
        raise MRNetVLADError(f"dataset '{train_set.name}': training needs query and database positions")
    miner = TripletMiner(train_set.query_positions, train_set.db_positions, mining,
                         HardNegativeCache() if neg_cache is None else neg_cache)  # an empty one is falsy
    if miner.trainable_queries().size == 0:
        raise MRNetVLADError(f"dataset '{train_set.name}': no query has both a positive and a negative "
                             f"(mining.pos_radius {mining.pos_radius}, neg_radius {mining.neg_radius})")
    return miner


class Trainer:
    """Trains ``model`` on ``train_set`` (its queries vs its database, positions required).

    Args:
        conf: :class:`TrainerConfig` (a run's config extends it).
        model: a :class:`~mrnetvlad.models.model.MRNetVLAD` with an initialised vocabulary.
        train_set: queries/database with ``query_positions``/``db_positions``.
        out_dir: where ``last.pth``, ``best.pth`` and ``history.json`` go (rank 0 only).
        val_fn: ``val_fn(model) -> {"1": r1, "5": r5, ...}`` run after each epoch (optional).
        prefix: a built :class:`PrefixCache` holding every training image (optional).
        dist: ``(rank, world_size)`` when running under torch.distributed.
        step_callback: called as ``step_callback(trainer, global_step)`` after each step (tests
            use it to simulate an interruption).
        extras: more checkpoint entries (weights_only-safe types), written into every
            checkpoint; the run records its config there (``train_config``).
    """

    def __init__(
        self,
        conf: TrainerConfig,
        model,
        train_set: Dataset,
        out_dir: str | Path | None,
        val_fn: Callable | None = None,
        prefix: PrefixCache | None = None,
        dist: tuple[int, int] = (0, 1),
        progress: bool = True,
        step_callback: Callable | None = None,
        extras: dict | None = None,
    ) -> None:
        conf.validate()
        self.neg_cache = HardNegativeCache()
        self.miner = check_trainable(train_set, conf.mining, self.neg_cache)  # the one miner, checked first
        self.conf, self.model, self.train_set = conf, model, train_set
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.val_fn, self.progress, self.step_callback = val_fn, progress, step_callback
        self.extras = dict(extras or {})
        self.rank, self.world_size = dist
        self.nq = train_set.num_queries
        self.paths = list(train_set.queries) + list(train_set.database)
        self.encoder = TrainEncoder(model, self.paths, prefix, conf.random_resize)
        self.loss_fn = TripletLoss(conf.mining.margin, conf.mining.distance)
        self.params = [p for p in model.parameters() if p.requires_grad]
        if not self.params:
            raise MRNetVLADError("train: no trainable parameters (model.trainable is 'none')")
        self.optimizer = torch.optim.SGD(self.params, lr=conf.lr, momentum=conf.momentum, weight_decay=conf.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, step_size=conf.lr_step, gamma=conf.lr_gamma)
        self.np_rng = np.random.default_rng(conf.seed)
        self.torch_gen = torch.Generator().manual_seed(conf.seed)
        self.epoch = 0
        self.global_step = 0
        self.best_r5 = -1.0
        self.best_epoch = -1
        self.bad_epochs = 0
        self.history: list[dict] = []
        self.forward: nn.Module = _Describe(model, self.encoder)
        if self.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel

            self.forward = DistributedDataParallel(self.forward, device_ids=None if model.device.type == "cpu" else [model.device])
        self.writer = self._tensorboard() if conf.tensorboard and self.rank == 0 else None

    # -- logging ----------------------------------------------------------------------------
    def _tensorboard(self):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            log.warning("tensorboard: not installed (pip install 'mrnetvlad[tensorboard]'); logging to stdout only")
            return None
        return SummaryWriter(str(self.out_dir / "tensorboard")) if self.out_dir else None

    def _log_scalar(self, name: str, value: float, step: int) -> None:
        if self.writer is not None:
            self.writer.add_scalar(name, value, step)

    # -- state ------------------------------------------------------------------------------
    def state_extras(self) -> dict:
        """The non-model part of a resumable checkpoint (weights_only-safe)."""
        return {
            "train_state": {
                "epoch": self.epoch,
                "global_step": self.global_step,
                "best_r5": self.best_r5,
                "best_epoch": self.best_epoch,
                "bad_epochs": self.bad_epochs,
                "history": json.dumps(self.history),
            },
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "negative_cache": self.neg_cache.state_dict(),
            "rng": rng_state(self.np_rng, self.torch_gen),
            **self.extras,
        }

    def save(self, name: str = "last.pth") -> Path | None:
        """Write a resumable checkpoint atomically (rank 0 only)."""
        if self.rank != 0 or self.out_dir is None:
            return None
        return save_checkpoint(self.model, self.out_dir / name, **self.state_extras())

    def load(self, path: str | Path) -> None:
        """Restore everything :meth:`save` wrote (``torch.load(weights_only=True)``)."""
        data = read_checkpoint(path)
        if "train_state" not in data:
            raise MRNetVLADError(f"checkpoint {path}: has no training state to resume from")
        self.model.load_state_dict(data["state_dict"], strict=False)
        self.optimizer.load_state_dict(data["optimizer"])
        self.scheduler.load_state_dict(data["scheduler"])
        self.neg_cache.load_state_dict(data["negative_cache"])
        set_rng_state(data["rng"], self.np_rng, self.torch_gen)
        st = data["train_state"]
        self.epoch, self.global_step = int(st["epoch"]), int(st["global_step"])
        self.best_r5, self.best_epoch, self.bad_epochs = float(st["best_r5"]), int(st["best_epoch"]), int(st["bad_epochs"])
        self.history = json.loads(st["history"])
        log.info("resumed from %s at epoch %d", path, self.epoch)

    # -- one step -----------------------------------------------------------------------------
    def refresh(self) -> tuple[np.ndarray, np.ndarray]:
        """Rebuild the mining cache; returns (query feats, db feats) float16."""
        feats = refresh_descriptors(self.encoder, None, self.conf.batch_size, self.progress and self.rank == 0,
                                    self.rank, self.world_size)
        return feats[: self.nq], feats[self.nq :]

    def mine(self, queries: np.ndarray, q_feats: np.ndarray, db_feats: np.ndarray) -> list[Triplet]:
        out = []
        for q in queries:
            t = self.miner.mine(int(q), q_feats, db_feats, self.np_rng)
            if t is not None:
                out.append(t)
        return out

    def step(self, triplets: list[Triplet]) -> float:
        """One SGD step on a batch of triplets (this rank's share under DDP); returns the loss."""
        total_neg = sum(len(t.negatives) for t in triplets)
        mine = triplets[self.rank :: self.world_size]
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        use_bf16 = self.conf.bf16 and self.model.device.type == "cuda"
        with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=use_bf16):
            if mine:
                n_neg = [len(t.negatives) for t in mine]
                idx = [t.query for t in mine] + [self.nq + t.positive for t in mine]
                idx += [self.nq + int(n) for t in mine for n in t.negatives]
                desc = self.forward(idx, self.torch_gen).float()
                b = len(mine)
                q, p, negs = desc[:b], desc[b : 2 * b], desc[2 * b :]
                rep = torch.repeat_interleave(torch.arange(b, device=desc.device), torch.tensor(n_neg, device=desc.device))
                loss = self.loss_fn(q[rep], p[rep], negs, normaliser=float(total_neg))
            else:  # nothing for this rank: a zero loss keeps DDP's all-reduce in step
                loss = self.forward([triplets[0].query], self.torch_gen).sum() * 0.0
        (loss * self.world_size).backward()  # DDP averages gradients over ranks
        self.optimizer.step()
        value = loss.detach()
        if self.world_size > 1:
            import torch.distributed as dist

            dist.all_reduce(value)
        return float(value)

    # -- loop ---------------------------------------------------------------------------------
    def train_epoch(self) -> dict:
        conf = self.conf
        queries = self.miner.trainable_queries()
        if queries.size == 0:
            raise MRNetVLADError(f"dataset '{self.train_set.name}': no query has both a positive and a negative")
        order = self.np_rng.permutation(queries)
        if conf.queries_per_epoch:
            order = order[: conf.queries_per_epoch]
        losses, skipped = [], 0
        bar = tqdm(total=len(order), desc=f"epoch {self.epoch + 1}", unit="q",
                   disable=not (self.progress and self.rank == 0) or None, leave=False)
        for start in range(0, len(order), conf.cache_refresh):
            chunk = order[start : start + conf.cache_refresh]
            q_feats, db_feats = self.refresh()
            for b in range(0, len(chunk), conf.batch_queries):
                batch = chunk[b : b + conf.batch_queries]
                triplets = self.mine(batch, q_feats, db_feats)
                skipped += len(batch) - len(triplets)
                bar.update(len(batch))
                if not triplets:
                    continue
                loss = self.step(triplets)
                losses.append(loss)
                self.global_step += 1
                self._log_scalar("train/loss", loss, self.global_step)
                if self.step_callback is not None:
                    self.step_callback(self, self.global_step)
        bar.close()
        return {"loss": float(np.mean(losses)) if losses else float("nan"), "steps": len(losses),
                "queries": int(len(order)), "skipped": int(skipped)}

    def fit(self) -> list[dict]:
        """Train until ``epochs`` or patience; returns the per-epoch history."""
        conf = self.conf
        if self.bad_epochs >= conf.patience:
            return self.history
        while self.epoch < conf.epochs:
            t0 = time.perf_counter()
            lr = self.optimizer.param_groups[0]["lr"]  # the epoch's own (it was read after the step: the next one's)
            stats = self.train_epoch()
            self.scheduler.step()
            self.epoch += 1
            stats.update(epoch=self.epoch, lr=lr, seconds=round(time.perf_counter() - t0, 1))
            improved, r5 = False, self.best_r5
            if self.val_fn is not None:
                recalls = self.val_fn(self.model)
                stats["val"] = recalls
                r5 = float(recalls.get("5", recalls.get(max(recalls, key=int))))
                for n, r in recalls.items():
                    self._log_scalar(f"val/R@{n}", r, self.epoch)
                improved = r5 > self.best_r5
            else:
                improved = True
            if improved:  # the recall compared (R@5, else the largest N asked): without a "5", every epoch was best
                self.best_r5 = r5
                self.best_epoch, self.bad_epochs = self.epoch, 0
            else:
                self.bad_epochs += 1
            self.history.append(stats)
            if self.rank == 0:
                log.info("epoch %d/%d: loss %.4f (%d steps, %d skipped) lr %.2g %s%.0fs", self.epoch, conf.epochs,
                         stats["loss"], stats["steps"], stats["skipped"], stats["lr"],
                         f"val {stats['val']} " if "val" in stats else "", stats["seconds"])
            self.save("last.pth")
            if improved and self.rank == 0 and self.out_dir is not None:
                shutil.copyfile(self.out_dir / "last.pth", self.out_dir / ".best.pth.tmp")
                (self.out_dir / ".best.pth.tmp").replace(self.out_dir / "best.pth")
            if self.rank == 0 and self.out_dir is not None:
                from mrnetvlad.io import write_json

                write_json(self.out_dir / "history.json", {"history": self.history, "best_epoch": self.best_epoch})
            if self.bad_epochs >= conf.patience:
                log.info("early stop: no R@5 improvement for %d epochs", self.bad_epochs)
                break
        if self.writer is not None:
            self.writer.close()
        return self.history
