"""P8: bf16 ``extract`` throughput / fp32 ``extract`` throughput (>= 4x on CPUs with AMX-BF16),
and the Recall@1 change it costs on Corridor and Nordland64 for BR and BR+MLR (<= 0.5 points),
plus P3 at bf16: end-to-end ``extract`` / bare bf16 encoder (>= 0.85).

Throughput: the same ``extract`` command (checkpoint with vocabulary and PCA, Corridor images)
in each precision, timed interleaved (:mod:`benchmarks.extract_timing`). Recall: ImageNet VGG-16
with a k-means vocabulary on each database, both variants from one encoder pass per image and
precision (:mod:`benchmarks.recall_runs`). Where bf16 is not native (an AVX2 CPU) the speed
targets are measured but marked not applicable at smoke sizes and left out at full and quick
sizes (emulated bf16 would take hours there); the recall change holds everywhere.
"""

from __future__ import annotations

from benchmarks import recall_runs
from benchmarks.extract_timing import extract_times
from benchmarks.timing import Context, Sizes, bf16_left_out, bf16_speed_not_applicable, entry, ratio

ID = "P8"
TARGETS = {"P8": (">=", 4.0), "P8-recall": ("<=", 0.5), "P3-bf16": (">=", 0.85)}
MEASURES = {"P8": "bf16 / fp32 extract throughput",
            "P3-bf16": "end-to-end extract throughput / bare encoder throughput, bf16",
            "P8-recall": "R@1 change bf16 vs fp32, worst of Corridor/Nordland64 x BR/BR+MLR"}


def run(sizes: Sizes, ctx: Context) -> list[dict]:
    """P8 throughput and recall, and P3 at bf16."""
    left_out = bf16_left_out(sizes, ctx)
    if left_out:
        return [entry(tid, TARGETS[tid], MEASURES[tid], None, unit, not_applicable=left_out)
                for tid, unit in (("P8", "x"), ("P3-bf16", ""), ("P8-recall", "pt"))]
    done = extract_times(sizes, ctx)
    times = done["times"]
    r = ratio(times, "fp32", "bf16")
    emulated = bf16_speed_not_applicable(ctx.device)
    out = [entry("P8", TARGETS["P8"], MEASURES["P8"], r["min_ratio"], "x", not_applicable=emulated,
                 images=done["images"], resize=done["resize"], **r)]
    r3 = ratio(times, "bare_bf16", "bf16")
    out.append(entry("P3-bf16", TARGETS["P3-bf16"], MEASURES["P3-bf16"], r3["min_ratio"], "", not_applicable=emulated, **r3))
    changes = recall_runs.recall_changes(sizes, ctx, "bf16")
    worst, how = recall_runs.worst_change(changes)
    out.append(entry("P8-recall", TARGETS["P8-recall"], MEASURES["P8-recall"], worst, "pt", note=how, runs=changes))
    return out
