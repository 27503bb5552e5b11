"""Recall@1 of each precision on real data, for the precision targets (P8, P9).

ImageNet VGG-16 with a k-means vocabulary on each database (fitted once, in fp32: the model is
the same for every precision), Corridor at 320x240 and Nordland64 (every n-th frame) at 320x160,
the L=10 pyramid (full sizes; ``Sizes.p8_*``); BR and BR+MLR come from one encoder pass per image and precision. int8 runs
the graphs ``mrnetvlad export --int8-calibration`` makes (calibrated on the database images).
Results are kept for the process, so P8 and P9 share the fp32 runs.

A change of R@1 is a handful of queries (one Corridor query is 0.9 points, one Nordland64 query
0.45 at every 16th frame), so each run also says which way the queries went: gained and lost at
R@1, the exact McNemar p-value of those discordant queries and the paired bootstrap 95% interval
of the change (``mrnetvlad compare``'s statistics), to tell a real change from a few borderline
queries swapping places.
"""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.timing import Context, Sizes
from mrnetvlad.data.registry import load_dataset
from mrnetvlad.describe import describe_paths
from mrnetvlad.evaluation.intervals import paired_comparison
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
            precision: str) -> dict[tuple[str, str], np.ndarray]:
    """``{(dataset, variant): first-correct rank of each query}`` in ``precision`` (0: right at
    R@1, -1: never; ``sizes``: ((dataset, (W, H)), ...))."""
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
            out[(name, v)] = score_variant(ds, v, q[v], db[v], ev).ranks
    return out


def recall_changes(sizes: Sizes, ctx: Context, precision: str) -> list[dict]:
    """R@1 of fp32 and of ``precision`` per dataset and variant, the change in points, and how
    the queries went: ``gained``/``lost`` at R@1, ``mcnemar_p``, ``interval_points`` (95%)."""
    key = (sizes.p8_nordland_step, sizes.p8_corridor_images, ctx.weights, str(ctx.device), sizes.p8_scales,
           (("corridor", sizes.p8_corridor_resize), ("nordland64", sizes.p8_nordland_resize)), sizes.p9_calibration)
    base, other = recalls(*key, "fp32"), recalls(*key, precision)
    out = []
    for (d, v), ranks in base.items():
        before, after = ranks == 0, other[(d, v)] == 0
        paired = paired_comparison(other[(d, v)], ranks, ns=(1,))
        test, diff = paired["mcnemar_r1"], paired["difference"]["1"]
        out.append({"dataset": d, "variant": v, "queries": len(ranks), "fp32": round(100 * before.mean(), 2),
                    precision: round(100 * after.mean(), 2), "change_points": round(100 * diff["difference"], 2),
                    "gained": test["a_only"], "lost": test["b_only"], "mcnemar_p": round(test["p_value"], 4),
                    "interval_points": [round(100 * diff["low"], 2), round(100 * diff["high"], 2)]})
    return out


def worst_change(changes: list[dict]) -> tuple[float, str]:
    """The largest absolute R@1 change of ``changes`` and one line on how its queries went."""
    worst = max(changes, key=lambda c: abs(c["change_points"]))
    lo, hi = worst["interval_points"]
    return abs(worst["change_points"]), (
        f"{worst['dataset']} {worst['variant']} {worst['change_points']:+.2f} pt: {worst['gained']} queries gained, "
        f"{worst['lost']} lost of {worst['queries']} (exact McNemar p {worst['mcnemar_p']:.2g}; paired bootstrap 95% "
        f"interval {lo:+.2f} .. {hi:+.2f} pt)")

