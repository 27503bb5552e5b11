"""Figures that need the model: base-resolution sensitivity (paper Fig. 3) and
cluster-assignment maps (supplementary figure).

* :func:`resolution_sensitivity` — Recall@N of BR and BR+MLR as the test-time base resolution is
  scaled by a set of factors (queries and database alike). The vocabulary is fitted once, at the
  unscaled resolution, and kept: only the test-time resolution changes.
* :func:`cluster_assignments` — for one image, the hard assignment of every pyramid level's
  conv5_3 features to the VLAD centres, drawn over the image, with per-centre histograms of which
  level contributes.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from mrnetvlad.config import parse_resize, to_dict
from mrnetvlad.data.images import load_tensor
from mrnetvlad.data.registry import load_dataset
from mrnetvlad.describe import describe_paths
from mrnetvlad.errors import MRNetVLADError, UnusedSetting
from mrnetvlad.evaluation.plots import (
    check_png_name,
    plot_base_resolution_sensitivity,
    plot_cluster_assignments,
)
from mrnetvlad.io import check_writable_dir, write_json
from mrnetvlad.models.precision import check_feature_precision
from mrnetvlad.pipelines.common import (
    ModelSettings,
    check_pyramid_fits,
    ensure_vocabulary,
    make_model,
    seed_everything,
)
from mrnetvlad.pipelines.evaluate import EvaluateConfig
from mrnetvlad.pipelines.score import score_variant

log = logging.getLogger(__name__)


@dataclass
class SensitivityConfig(ModelSettings):
    """Settings of the base-resolution sensitivity sweep (320x240, small levels skipped; the rest
    of the model's as :class:`ModelSettings`)."""

    dataset: str = "corridor"
    resize: str = "320x240"
    factors: list[float] = field(default_factory=lambda: [0.5, 0.625, 0.75, 0.875, 1.0, 1.25])
    variants: list[str] = field(default_factory=lambda: ["BR", "BR+MLR"])
    skip_small_levels: bool = True  # small factors drop the pyramid levels that no longer fit


def _is_sweep(path: Path) -> bool:
    """Whether ``path`` holds the numbers of an earlier sensitivity sweep (which a new one replaces)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and {"factors", "sizes", "recall_at_1"} <= set(doc)


def resolution_sensitivity(conf: SensitivityConfig, out: Path, progress: bool = True) -> dict:
    """Run the sweep; writes ``out`` (PNG) and ``out`` with suffix ``.json``; returns the results."""
    if not conf.factors or any(f <= 0 for f in conf.factors):
        raise MRNetVLADError(f"factors: expected positive numbers, got {conf.factors}")
    base = parse_resize(conf.resize)
    if base is None:
        raise MRNetVLADError("resize: the sensitivity sweep needs a base resolution WxH")
    out = check_png_name(out)  # before the sweep (--out sweep.json was refused after it)
    check_writable_dir(out, "figure")
    twin = out.with_suffix(".json")
    check_writable_dir(twin, "figure's numbers")
    if twin.is_file() and not _is_sweep(twin):  # `--out r1/run.png` replaced the run's results r1/run.json
        raise MRNetVLADError(f"--out {out}: its numbers go to {twin}, which holds something else (not an earlier "
                             "sweep); give another --out")
    seed_everything(conf.seed)
    dataset = load_dataset(conf.dataset)
    model = conf.build_model()
    ensure_vocabulary(model, dataset.database, progress=progress)
    ev = EvaluateConfig(dataset=conf.dataset, variants=list(conf.variants), bootstrap=0, seed=conf.seed)
    recalls: dict[str, list[float]] = {v: [] for v in conf.variants}
    sizes = []
    for f in conf.factors:
        size = [max(16, round(base[0] * f)), max(16, round(base[1] * f))]
        model.config.resize = size
        sizes.append(size)
        db = describe_paths(model, dataset.database, conf.variants, conf.batch_size, progress=progress, desc=f"database x{f}")
        q = describe_paths(model, dataset.queries, conf.variants, conf.batch_size, progress=progress, desc=f"queries x{f}")
        for v in conf.variants:
            recalls[v].append(score_variant(dataset, v, q[v], db[v], ev).recalls["1"])
        log.info("x%.3g (%dx%d): %s", f, size[0], size[1], {v: round(r[-1], 3) for v, r in recalls.items()})
    plot_base_resolution_sensitivity(conf.factors, recalls, out, n=1, dataset=dataset.name)
    result = {"dataset": dataset.name, "factors": list(conf.factors), "sizes": sizes, "recall_at_1": recalls,
              "config": to_dict(conf)}
    write_json(out.with_suffix(".json"), result)
    return result


@torch.inference_mode()
def cluster_assignments(image: Path, database: Sequence[Path] | None, out: Path, resize: str = "320x240",
                        scales: str | None = None, weights: str = "auto", checkpoint: str | None = None,
                        progress: bool = True, backbone: str | None = None, precision: str | None = None,
                        skip_small_levels: bool = False) -> Path:
    """Draw the hard centre assignment of each level's features of ``image`` (vocabulary from the
    checkpoint, or k-means on ``database`` images)."""
    check_feature_precision(precision, "the cluster plot draws encoder features")
    out = check_png_name(out)
    check_writable_dir(out, "figure")
    model = make_model(weights, checkpoint, scales, resize, skip_small_levels=skip_small_levels, backbone=backbone,
                       precision=precision).eval()
    if bool(model.pool.initialised) and database:  # refused, not dropped
        raise UnusedSetting("database", f"checkpoint {checkpoint} holds its vocabulary", "--database")
    check_pyramid_fits(model, ["BR+MLR"])  # every level is drawn: a pyramid too deep is refused before k-means
    if not bool(model.pool.initialised):
        if not database:
            raise MRNetVLADError("cluster plot: no trained vocabulary; give --checkpoint or --database DIR to fit one")
        ensure_vocabulary(model, list(database), progress=progress)
    x = load_tensor(image, model.config.resize).unsqueeze(0)
    levels = model.encode_levels(x, multires=True, source=f"image {image}")
    maps, names = [], []
    k = model.pool.num_clusters
    hist = np.zeros((k, len(levels)), dtype=np.int64)
    factors = model.pyramid.factors if model.pyramid.mode == "stride" else range(len(levels))
    for li, (feat, f) in enumerate(zip(levels, factors)):
        h, w = feat.shape[-2:]
        a = model.pool.soft_assign(model.pool._flatten(feat))[0]  # (K, N)
        hard = a.argmax(0).view(h, w).cpu().numpy().astype(np.int64)
        maps.append(hard)
        names.append(f"l={f}" if model.pyramid.mode == "stride" else f"level {li}")
        hist[:, li] = np.bincount(hard.ravel(), minlength=k)
    return plot_cluster_assignments(str(image), maps, out, num_clusters=k, level_names=names, level_histograms=hist)
