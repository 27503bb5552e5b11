"""P3: end-to-end ``extract`` throughput as a fraction of the bare encoder's (>= 0.85).

``extract`` runs on a checkpoint with a vocabulary and PCA (decode, resize, encode, aggregate,
whiten, write h5); the bare side only runs the encoder on the already decoded batch. Both come
from the loop P8 and P9 share (:mod:`benchmarks.extract_timing`); ``--bf16`` reports the bf16 pair.
"""

from __future__ import annotations

from benchmarks.extract_timing import extract_times
from benchmarks.timing import Context, Sizes, entry, ratio

ID = "P3"
TARGETS = {"P3": (">=", 0.85)}


def run(sizes: Sizes, ctx: Context) -> list[dict]:
    """P3: bare encoder throughput vs end-to-end ``extract`` (checkpoint with vocab + PCA)."""
    done = extract_times(sizes, ctx)
    side = "bf16" if ctx.bf16 else "fp32"
    r = ratio(done["times"], f"bare_{side}", side)
    return [entry("P3", TARGETS["P3"], "end-to-end extract throughput / bare encoder throughput", r["min_ratio"], "",
                  images=done["images"], resize=done["resize"], pca_dim=done["pca_dim"], precision=side, **r)]
