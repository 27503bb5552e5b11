"""``mrnetvlad cluster``: the k-means vocabulary of a training database, cached in an ``.npz``.

Features: the multi-resolution union (``model.encode_levels``) of the training *database*
images, a fixed number sampled per image, L2-normalised, faiss k-means (100 iterations), as in
the paper's code; see :mod:`mrnetvlad.training.clustering`. A cache file made with the same
settings is reused; the optional checkpoint holds the initialised (untrained) model.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from mrnetvlad.config import from_dict
from mrnetvlad.factory import load_model
from mrnetvlad.models.checkpoint import save_checkpoint
from mrnetvlad.models.config import ModelConfig
from mrnetvlad.models.precision import check_feature_precision
from mrnetvlad.training.clustering import ClusterConfig, build_vocabulary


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
    check_feature_precision(conf.precision, "cluster samples encoder features")
    from mrnetvlad.pipelines.train import load_split

    ds = load_split(dataset, frames)
    model = load_model(weights=model_conf.weights, config=model_conf)
    model.set_precision(conf.precision)
    alpha, _ = build_vocabulary(model, ds.database, cluster or ClusterConfig(), cache_file=out, progress=progress,
                                hint="write the new one to another --out, or delete it")
    if checkpoint_out is not None:
        save_checkpoint(model, checkpoint_out, vocabulary_precision=model.precision)
    return {"vocabulary": str(out), "alpha": alpha, "num_images": ds.num_database, "precision": model.precision,
            "checkpoint": str(checkpoint_out) if checkpoint_out else None}
