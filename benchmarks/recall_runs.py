"""Recall@1 of each precision on real data, for the precision targets (P8, P9).

ImageNet VGG-16 with a k-means vocabulary on each database (fitted once, in fp32: the model is
the same for every precision), Corridor at 320x240 and Nordland64 (every n-th frame) at 320x160,
the L=10 pyramid (full sizes; ``Sizes.p8_*``); BR and BR+MLR come from one encoder pass per image and precision. int8 runs
the graphs ``mrnetvlad export --int8-calibration`` makes (calibrated on the database images).
Results are kept for the process, so P8 and P9 share the fp32 runs.
"""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

from benchmarks.timing import Context, Sizes
from mrnetvlad.data.registry import load_dataset
from mrnetvlad.describe import describe_paths
from mrnetvlad.models.checkpoint import save_checkpoint
from mrnetvlad.pipelines import export
from mrnetvlad.pipelines.common import ensure_vocabulary, make_model, seed_everything
from mrnetvlad.pipelines.evaluate import EvaluateConfig
from mrnetvlad.pipelines.score import score_variant

VARIANTS = ("BR", "BR+MLR")
# checkpoints and int8 graphs of the recall runs; removed when the process ends
_SCRATCH = tempfile.TemporaryDirectory(prefix="mrnetvlad-bench-recall-")


@functools.cache
def _datasets(step: int, corridor_images: int) -> dict:
    out = {}
    for name in ("corridor", "nordland64"):
        ds = load_dataset(name)
        n = step if name == "nordland64" else 1
        q = range(0, ds.num_queries if name != "corridor" or not corridor_images else corridor_images, n)
        d = range(0, ds.num_database if name != "corridor" or not corridor_images else corridor_images, n)
        out[name] = ds.subset(q, d, name=name)
    return out


@functools.cache
def _models(step: int, corridor_images: int, weights: str, device: str, scales: str, sizes: tuple) -> dict:
    """One model per dataset (vocabulary fitted on its database), saved as a checkpoint, and the
    database's fp32 feature maps of that fitting pass: ``{dataset: (checkpoint, kept maps)}``."""
    tmp = Path(_SCRATCH.name)
    out = {}
    for name, ds in _datasets(step, corridor_images).items():
        seed_everything(0)
        model = make_model(weights, None, scales, "{}x{}".format(*dict(sizes)[name]))
        kept = ensure_vocabulary(model, ds.database, keep_levels=True, progress=False)
        out[name] = (save_checkpoint(model.to(device), tmp / f"{name}.pth"), kept)
    return out


@functools.cache
def recalls(step: int, corridor_images: int, weights: str, device: str, scales: str, sizes: tuple, calibration: int,
            precision: str) -> dict[tuple[str, str], float]:
    """``{(dataset, variant): R@1}`` in ``precision`` (``sizes``: ((dataset, (W, H)), ...))."""
    out = {}
    for name, ds in _datasets(step, corridor_images).items():
        ckpt, kept = _models(step, corridor_images, weights, device, scales, sizes)[name]
        size = dict(sizes)[name]
        # int8: the BR+MLR graph, which outputs BR too (one pass per image for both variants)
        if precision == "int8" and not export.int8_path(export.default_out(ckpt, "BR+MLR", size)).is_file():
            export.main({"checkpoint": str(ckpt), "variant": "BR+MLR", "resize": "{}x{}".format(*size),
                         "int8_calibration": str(Path(ds.database[0]).parent), "calibration_images": calibration})
        model = make_model(None, ckpt, None, "{}x{}".format(*size), precision=precision).to(device)
        q = describe_paths(model, ds.queries, VARIANTS, progress=False)
        # one encoder pass per image: fp32 reuses the vocabulary pass's maps (what extract does)
        db = describe_paths(model, ds.database, VARIANTS, encoded=kept if precision == "fp32" else None, progress=False)
        ev = EvaluateConfig(top_k=20, bootstrap=0)
        for v in VARIANTS:
            out[(name, v)] = score_variant(ds, v, q[v], db[v], ev).recalls["1"]
    return out


def recall_changes(sizes: Sizes, ctx: Context, precision: str) -> list[dict]:
    """R@1 of fp32 and of ``precision`` per dataset and variant, and the change in points."""
    key = (sizes.p8_nordland_step, sizes.p8_corridor_images, ctx.weights, str(ctx.device), sizes.p8_scales,
           (("corridor", sizes.p8_corridor_resize), ("nordland64", sizes.p8_nordland_resize)), sizes.p9_calibration)
    base, other = recalls(*key, "fp32"), recalls(*key, precision)
    return [{"dataset": d, "variant": v, "fp32": round(100 * base[(d, v)], 2), precision: round(100 * other[(d, v)], 2),
             "change_points": round(100 * (other[(d, v)] - base[(d, v)]), 2)} for (d, v) in base]

