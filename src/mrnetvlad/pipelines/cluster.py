"""``mrnetvlad cluster``: the k-means vocabulary of a training database, cached in an ``.npz``.

Features: the multi-resolution union (``model.encode_levels``) of the training *database*
images, a fixed number sampled per image, L2-normalised, faiss k-means (100 iterations), as in
the paper's code; see :mod:`mrnetvlad.training.clustering`. A cache file made with the same
settings is reused; the optional checkpoint holds the initialised (untrained) model.
"""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.factory import load_model
from mrnetvlad.models.checkpoint import save_checkpoint
from mrnetvlad.models.config import ModelConfig
from mrnetvlad.training.clustering import ClusterConfig, build_vocabulary


def main(dataset: str, out: str | Path, model_conf: ModelConfig, cluster: ClusterConfig | None = None,
         frames: list[int] | None = None, checkpoint_out: str | Path | None = None, progress: bool = True) -> dict:
    """Cluster the database of ``dataset`` (optionally ``frames``); writes the ``out`` npz cache."""
    from mrnetvlad.pipelines.train import load_split

    ds = load_split(dataset, frames)
    model = load_model(weights=model_conf.weights, config=model_conf)
    alpha, _ = build_vocabulary(model, ds.database, cluster or ClusterConfig(), cache_file=out, progress=progress)
    if checkpoint_out is not None:
        save_checkpoint(model, checkpoint_out)
    return {"vocabulary": str(out), "alpha": alpha, "num_images": ds.num_database, "checkpoint": str(checkpoint_out) if checkpoint_out else None}
