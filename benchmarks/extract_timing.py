"""The ``extract`` timings that P3, P8 and P9 share: one interleaved loop, run once per process.

The real ``extract`` command (checkpoint with a vocabulary and a 255-D PCA; decode, resize,
encoder, VLAD, PCA, h5 parts + finalise) over Corridor JPEGs in fp32, bf16 and int8 (the
OpenVINO graph ``mrnetvlad export --int8-calibration`` makes, when OpenVINO and NNCF are
installed), beside the bare encoder on the already decoded batch in fp32 and bf16. Timing them
in one loop gives every ratio its two sides from the same repeats, and times fp32 ``extract``
(the longest side) once instead of once per target.
"""

from __future__ import annotations

import dataclasses
import importlib.util

import numpy as np
import torch

from benchmarks.inputs import corridor_paths, load_batch, timing_model
from benchmarks.timing import Context, Sizes, bf16_left_out, time_side_by_side
from benchmarks.workdir import extract_setup
from mrnetvlad.models.whitening import PCAWhitening
from mrnetvlad.pipelines import export

_DONE: dict[tuple, dict] = {}


def int8_available() -> bool:
    """Whether the int8 side can run (OpenVINO and NNCF importable)."""
    return all(importlib.util.find_spec(m) for m in ("openvino", "nncf"))


def extract_times(sizes: Sizes, ctx: Context) -> dict:
    """``{"times": {side: [s, ...]}, "images": n, "resize": "WxH", "pca_dim": 255}`` (cached)."""
    key = (repr(sizes), str(ctx.device), ctx.warmup)
    if key not in _DONE:
        _DONE[key] = _measure(sizes, ctx)
    return _DONE[key]


def _measure(sizes: Sizes, ctx: Context) -> dict:
    device = ctx.device
    q, db = corridor_paths()
    paths = (q + db)[: sizes.p3_images]
    model = timing_model(sizes.p3_resize, device)
    rng = np.random.default_rng(0)
    model.set_whitening("BR", PCAWhitening.fit(rng.standard_normal((256, model.pool.output_dim)).astype(np.float32), 255))
    batch = load_batch(paths, sizes.p3_resize).to(device)
    with extract_setup(model, paths, sizes, precision="fp32") as (run_extract, conf):
        bs = conf.batch_size

        def bare(precision: str) -> None:
            model.set_precision(precision)
            with torch.inference_mode():
                for s in range(0, len(batch), bs):
                    model.encode_levels(batch[s : s + bs], multires=False)

        sides = {"fp32": lambda: run_extract(conf), "bare_fp32": lambda: bare("fp32")}
        if not bf16_left_out(sizes, ctx):
            sides["bf16"] = lambda: run_extract(dataclasses.replace(conf, precision="bf16"))
            sides["bare_bf16"] = lambda: bare("bf16")
        if int8_available():
            export.main({"checkpoint": conf.checkpoint, "variant": conf.variant, "resize": conf.resize,
                         "int8_calibration": str(paths[0].parent), "calibration_images": sizes.p9_calibration})
            sides["int8"] = lambda: run_extract(dataclasses.replace(conf, precision="int8"))
        times = time_side_by_side(sides, sizes.repeats, device, warmup=ctx.warmup)
    return {"times": times, "images": len(paths), "resize": "{}x{}".format(*sizes.p3_resize), "pca_dim": 255}
