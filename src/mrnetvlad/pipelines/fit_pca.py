"""``mrnetvlad fit-pca``: PCA-whitening on the *training* database, appended to a checkpoint.

The training set is the one recorded in the checkpoint's training config (``dataset`` and
``frames``), unless ``dataset`` is given; the test set is never looked at.
"""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from mrnetvlad.config import ScalesText, check_at_least, from_dict
from mrnetvlad.errors import MRNetVLADError, UnusedSetting
from mrnetvlad.factory import load_checkpoint
from mrnetvlad.io.locks import update_lock
from mrnetvlad.models.checkpoint import check_replaceable, read_checkpoint
from mrnetvlad.training.pca import append_pca, fit_pca


@dataclass
class FitPCAConfig:
    """Settings of ``fit-pca``; ``dataset`` / ``frames`` None: the checkpoint's training set."""

    dataset: str | None = None
    frames: list[int] | None = None
    dim: int = 4096
    variants: list[str] = field(default_factory=lambda: ["BR", "BR+MLR"])
    scales: ScalesText | None = None  # pyramid for BR+MLR (default: the checkpoint's test scales)
    batch_size: int = 8


def main(conf: FitPCAConfig | dict | None, checkpoint: str | Path, out: str | Path | None = None,
         progress: bool = True) -> dict:
    """Fit PCA per variant on the training database; writes ``out`` (default: in place)."""
    conf = from_dict(FitPCAConfig, conf)
    check_at_least(conf, dim=1, batch_size=1)  # dim 0 wrote an empty PCA (then a ZeroDivisionError)
    dataset, frames, dim, variants, scales, batch_size = (
        conf.dataset, conf.frames, conf.dim, tuple(conf.variants), conf.scales, conf.batch_size)
    from mrnetvlad.pipelines.train import load_split

    if scales is not None and "BR+MLR" not in variants:  # refused, not dropped
        raise UnusedSetting("scales", f"only {', '.join(variants)} is fitted (one resolution)", f"--scales {scales}")
    data = read_checkpoint(checkpoint)
    if dataset is None:
        tc = data.get("train_config")
        if not isinstance(tc, str):
            raise MRNetVLADError(f"checkpoint {checkpoint}: records no training set; pass --dataset (a training set)")
        tc = json.loads(tc)
        # --frames picks rows of the checkpoint's training dataset (it was once replaced by the recorded frames)
        dataset, frames = tc["dataset"], frames if frames is not None else tc.get("frames")
        scales = scales or tc.get("test_scales")
    train_set = load_split(dataset, frames)
    in_place = out is None or Path(out).resolve() == Path(checkpoint).resolve()
    # two fits into one checkpoint at once: the second's write dropped the first's whitening
    busy = f"checkpoint {checkpoint}: another process is writing into it (a second fit-pca?); wait for it to end"
    with update_lock(checkpoint, busy) if in_place else contextlib.nullcontext():
        model = load_checkpoint(checkpoint)
        dims = fit_pca(model, train_set.database, variants, dim, scales, None, batch_size, progress)
        if out is not None and os.path.realpath(out) != os.path.realpath(checkpoint):
            check_replaceable(out, model, "--out")  # in place is the checkpoint itself, rewritten with its PCA
        path = append_pca(checkpoint, model, out)
    return {"checkpoint": str(path), "dims": dims, "train_database": train_set.num_database, "dataset": dataset}
