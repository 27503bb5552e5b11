"""P6: feature-cache refresh time / bare multi-res extraction of the same images (<= 1.1).

The refresh is training's own (decode + multi-res encode + aggregate); the bare side only
encodes the already decoded batch at every pyramid level.
"""

from __future__ import annotations

import torch

from benchmarks.inputs import corridor_paths, load_batch, timing_model
from benchmarks.timing import Context, Sizes, entry, ratio, time_side_by_side
from mrnetvlad.training.feature_cache import TrainEncoder, refresh_descriptors

ID = "P6"
TARGETS = {"P6": ("<=", 1.1)}


def run(sizes: Sizes, ctx: Context) -> list[dict]:
    """P6: cache refresh (decode + multi-res encode + aggregate) / bare multi-res encoding."""
    device = ctx.device
    q, db = corridor_paths()
    paths = (db + q)[: sizes.p6_images]
    model = timing_model(sizes.p6_resize, device)
    batch = load_batch(paths, sizes.p6_resize).to(device)
    bs = sizes.batch_size * 2
    enc = TrainEncoder(model, paths)

    def bare() -> None:
        with torch.inference_mode(), ctx.autocast():
            for s in range(0, len(batch), bs):
                model.encode_levels(batch[s : s + bs])

    def cached() -> None:
        with ctx.autocast():
            refresh_descriptors(enc, batch_size=bs, progress=False)

    # the two sides differ by a few per cent and each run varies by ~7% on a shared 2-core
    # machine: more repeats than elsewhere, so both minima are reached
    times = time_side_by_side({"refresh": cached, "bare": bare}, sizes.repeats + sizes.p6_extra_repeats, device,
                              warmup=ctx.warmup)
    r = ratio(times, "refresh", "bare")
    return [entry("P6", TARGETS["P6"], "feature-cache refresh / bare multi-res extraction", r["min_ratio"], "x",
                  path="mrnetvlad.training.feature_cache.refresh_descriptors", images=len(paths),
                  resize="{}x{}".format(*sizes.p6_resize), **r)]
