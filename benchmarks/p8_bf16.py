"""P8: bf16 ``extract`` throughput / fp32 ``extract`` throughput (>= 4x on CPUs with AMX-BF16),
and the Recall@1 change it costs on Corridor and Nordland64 for BR and BR+MLR (<= 0.5 points),
plus P3 at bf16: end-to-end ``extract`` / bare bf16 encoder (>= 0.85).

Throughput: the same ``extract`` command (checkpoint with vocabulary, Corridor images) in each
precision, timed interleaved. Recall: ImageNet VGG-16 with a k-means vocabulary on each database,
both variants from one encoder pass per image and precision (:mod:`benchmarks.recall_runs`).
"""

from __future__ import annotations

import dataclasses

import torch

from benchmarks import recall_runs
from benchmarks.inputs import corridor_paths, load_batch, timing_model
from benchmarks.timing import Context, Sizes, entry, ratio, time_side_by_side
from benchmarks.workdir import extract_setup

ID = "P8"
TARGETS = {"P8": (">=", 4.0), "P8-recall": ("<=", 0.5), "P3-bf16": (">=", 0.85)}


def run(sizes: Sizes, ctx: Context) -> list[dict]:
    """P8 throughput and recall, and P3 at bf16."""
    device = ctx.device
    q, db = corridor_paths()
    paths = (q + db)[: sizes.p3_images]
    model = timing_model(sizes.p3_resize, device)
    out = []
    with extract_setup(model, paths, sizes, precision="fp32") as (run_extract, conf):
        bf16_conf = dataclasses.replace(conf, precision="bf16")
        batch = load_batch(paths, sizes.p3_resize).to(device)
        bs = conf.batch_size

        def bare_bf16() -> None:
            model.set_precision("bf16")
            with torch.inference_mode():
                for s in range(0, len(batch), bs):
                    model.encode_levels(batch[s : s + bs], multires=False)

        times = time_side_by_side({"fp32": lambda: run_extract(conf), "bf16": lambda: run_extract(bf16_conf),
                                   "bare_bf16": bare_bf16}, sizes.repeats, device, warmup=ctx.warmup)
    r = ratio(times, "fp32", "bf16")
    out.append(entry("P8", TARGETS["P8"], "bf16 / fp32 extract throughput", r["min_ratio"], "x",
                     images=len(paths), resize="{}x{}".format(*sizes.p3_resize), **r))
    r3 = ratio(times, "bare_bf16", "bf16")
    out.append(entry("P3-bf16", TARGETS["P3-bf16"], "end-to-end extract throughput / bare encoder throughput, bf16",
                     r3["min_ratio"], "", **r3))
    changes = recall_runs.recall_changes(sizes, ctx, "bf16")
    worst = max(abs(c["change_points"]) for c in changes)
    out.append(entry("P8-recall", TARGETS["P8-recall"], "R@1 change bf16 vs fp32, worst of Corridor/Nordland64 x BR/BR+MLR",
                     worst, "pt", runs=changes))
    return out
