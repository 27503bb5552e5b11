"""``mrnetvlad cluster``: the k-means vocabulary of a training database, cached in an ``.npz``.

Features: the multi-resolution union (``model.encode_levels``) of the training *database*
images, a fixed number sampled per image, L2-normalised, faiss k-means (100 iterations), as in
the paper's code; see :mod:`mrnetvlad.training.clustering`. A cache file made with the same
settings is reused; the optional checkpoint holds the initialised (untrained) model, and is
never replaced by another model.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

from mrnetvlad.config import from_dict
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.factory import load_model
from mrnetvlad.models.checkpoint import save_checkpoint
from mrnetvlad.models.config import ModelConfig
from mrnetvlad.models.fingerprint import model_fingerprint
from mrnetvlad.models.precision import check_feature_precision
from mrnetvlad.pipelines.common import seed_everything
from mrnetvlad.training.clustering import ClusterConfig, build_vocabulary

log = logging.getLogger(__name__)


@dataclass
class ClusterRunConfig:
    """Settings of ``cluster``: the training set, the model whose features are clustered, k-means."""

    dataset: str = ""
    frames: list[int] | None = None  # [start, stop] or [start, stop, step] of the database rows
    model: ModelConfig = field(default_factory=ModelConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    # the encoder's arithmetic while its features are sampled: fp32, bf16 or auto (None: fp32)
    precision: str | None = None


def main(conf: ClusterRunConfig | dict, out: str | Path, checkpoint_out: str | Path | None = None,
         progress: bool = True) -> dict:
    """Cluster the database of ``conf.dataset`` (optionally ``conf.frames``); writes the ``out``
    npz cache (and the initialised model to ``checkpoint_out``)."""
    conf = from_dict(ClusterRunConfig, conf)
    dataset, frames, model_conf, cluster = conf.dataset, conf.frames, conf.model, conf.cluster
    if checkpoint_out is not None and Path(checkpoint_out).absolute() == Path(out).absolute():
        raise MRNetVLADError(f"checkpoint-out {checkpoint_out}: is the vocabulary file --out; give another name")
    if checkpoint_out is not None and Path(checkpoint_out).exists() and not Path(out).exists():
        # a new vocabulary makes a new model: the checkpoint (and every file made with it) would be replaced
        raise MRNetVLADError(f"checkpoint-out {checkpoint_out}: exists, and {out} is a new vocabulary; write the new "
                             "model to another --checkpoint-out, or delete it")
    check_feature_precision(conf.precision, "cluster samples encoder features")
    from mrnetvlad.pipelines.train import load_split

    ds = load_split(dataset, frames)
    # random weights (--weights random) from seed 0, as extract and evaluate draw them by default:
    # unseeded, a re-run reusing the cached vocabulary paired it with another random encoder
    seed_everything(0)
    model = load_model(weights=model_conf.weights, config=model_conf)
    model.set_precision(conf.precision)
    reused = Path(out).is_file()
    alpha, _ = build_vocabulary(model, ds.database, cluster or ClusterConfig(), cache_file=out, progress=progress,
                                hint="write the new one to another --out, or delete it")
    if checkpoint_out is not None:
        _write_checkpoint(model, Path(checkpoint_out))
    return {"vocabulary": str(out), "reused": reused, "alpha": alpha, "num_images": ds.num_database, "precision": model.precision,
            "checkpoint": str(checkpoint_out) if checkpoint_out else None}


def _write_checkpoint(model, path: Path) -> None:
    """Save the model, unless ``path`` holds it already; a file of another model (other weights,
    resize or scales with the same vocabulary) is never replaced."""
    if path.exists():
        held = load_model(weights=None, checkpoint=path)
        if model_fingerprint(held) == model_fingerprint(model):
            log.info("checkpoint %s: holds this model already (left as it is)", path)
            return
        raise MRNetVLADError(f"checkpoint-out {path}: holds another model (fingerprint {model_fingerprint(held)}, "
                             f"this one {model_fingerprint(model)}); write to another --checkpoint-out, or delete it")
    save_checkpoint(model, path, vocabulary_precision=model.precision)
