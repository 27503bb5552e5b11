"""P9: int8 ``extract`` throughput / fp32 ``extract`` throughput (>= 6x), with its Recall@1
change on Corridor and Nordland64 for BR and BR+MLR (<= 1 point).

int8 is the OpenVINO graph of the whole descriptor with NNCF-quantised convolutions
(``mrnetvlad export --int8-calibration``), run by ``extract --precision int8``.
"""

from __future__ import annotations

import dataclasses

from benchmarks import recall_runs
from benchmarks.inputs import corridor_paths, timing_model
from benchmarks.timing import Context, Sizes, entry, ratio, time_side_by_side
from benchmarks.workdir import extract_setup
from mrnetvlad.pipelines import export

ID = "P9"
TARGETS = {"P9": (">=", 6.0), "P9-recall": ("<=", 1.0)}


def run(sizes: Sizes, ctx: Context) -> list[dict]:
    """P9 throughput and recall."""
    q, db = corridor_paths()
    paths = (q + db)[: sizes.p3_images]
    model = timing_model(sizes.p3_resize, ctx.device)
    with extract_setup(model, paths, sizes, precision="fp32") as (run_extract, conf):
        export.main({"checkpoint": conf.checkpoint, "variant": conf.variant, "resize": conf.resize,
                     "int8_calibration": str(paths[0].parent), "calibration_images": sizes.p9_calibration})
        int8_conf = dataclasses.replace(conf, precision="int8")
        times = time_side_by_side({"fp32": lambda: run_extract(conf), "int8": lambda: run_extract(int8_conf)},
                                  sizes.repeats, ctx.device, warmup=ctx.warmup)
    r = ratio(times, "fp32", "int8")
    changes = recall_runs.recall_changes(sizes, ctx, "int8")
    worst = max(abs(c["change_points"]) for c in changes)
    return [entry("P9", TARGETS["P9"], "int8 (OpenVINO) / fp32 extract throughput", r["min_ratio"], "x",
                  images=len(paths), resize=conf.resize, **r),
            entry("P9-recall", TARGETS["P9-recall"], "R@1 change int8 vs fp32, worst of Corridor/Nordland64 x BR/BR+MLR",
                  worst, "pt", runs=changes)]
