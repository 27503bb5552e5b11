"""P9: int8 ``extract`` throughput / fp32 ``extract`` throughput (>= 6x), with its Recall@1
change on Corridor and Nordland64 for BR and BR+MLR (<= 1 point).

int8 is the OpenVINO graph of the whole descriptor with NNCF-quantised convolutions
(``mrnetvlad export --int8-calibration``), run by ``extract --precision int8``; its timing comes
from the loop P3 and P8 share (:mod:`benchmarks.extract_timing`).
"""

from __future__ import annotations

from benchmarks import recall_runs
from benchmarks.extract_timing import extract_times, int8_available
from benchmarks.timing import Context, Sizes, entry, ratio
from mrnetvlad.errors import MRNetVLADError

ID = "P9"
TARGETS = {"P9": (">=", 6.0), "P9-recall": ("<=", 1.0)}


def run(sizes: Sizes, ctx: Context) -> list[dict]:
    """P9 throughput and recall."""
    if not int8_available():
        raise MRNetVLADError("P9: needs OpenVINO and NNCF: pip install 'mrnetvlad[int8]' (or leave P9 out of --only)")
    done = extract_times(sizes, ctx)
    r = ratio(done["times"], "fp32", "int8")
    changes = recall_runs.recall_changes(sizes, ctx, "int8")
    worst, how = recall_runs.worst_change(changes)
    return [entry("P9", TARGETS["P9"], "int8 (OpenVINO) / fp32 extract throughput", r["min_ratio"], "x",
                  images=done["images"], resize=done["resize"], **r),
            entry("P9-recall", TARGETS["P9-recall"], "R@1 change int8 vs fp32, worst of Corridor/Nordland64 x BR/BR+MLR",
                  worst, "pt", note=how, runs=changes)]
