"""P11: sequence search time on a 3576 x 3576 similarity matrix (<= 5 s on this CPU).

What ``evaluate --sequence 20`` adds per variant on the full Nordland64 traverse: SeqSLAM
(distances, local contrast enhancement over +-10 database frames, straight trajectories of 20
frames at velocities 0.8, 1, 1.25) and the top-100 of the scores, timed as a whole; SeqMatch
(velocity 1, no enhancement) beside it. The matrix is random: the work does not depend on the
values. Reduced modes use a smaller matrix (the figure is then not the target's).
"""

from __future__ import annotations

import statistics

import numpy as np

from benchmarks.timing import Context, Sizes, entry, time_side_by_side
from mrnetvlad.evaluation.sequence import sequence_scores, top_k

ID = "P11"
TARGETS = {"P11": ("<=", 5.0)}
#: matrix side per benchmark mode (full: Nordland64's 3576 frames)
FRAMES = {"full": 3576, "quick": 1500, "smoke": 200}
LENGTH = 20


def run(sizes: Sizes, ctx: Context) -> list[dict]:
    """P11: seconds of the sequence search (median of the repeats)."""
    n = FRAMES.get(sizes.mode, FRAMES["full"])
    sim = np.random.default_rng(0).uniform(0.2, 0.9, (n, n)).astype(np.float32)

    def search(method: str):
        return lambda: top_k(sequence_scores(sim, LENGTH, method), 100)

    times = time_side_by_side({"seqslam": search("seqslam"), "seqmatch": search("seqmatch")},
                              max(1, min(sizes.repeats, 3)), ctx.device, warmup=ctx.warmup)
    med = {k: statistics.median(v) for k, v in times.items()}
    return [entry("P11", TARGETS["P11"], f"seqslam sequence search (L={LENGTH}, 3 velocities, top-100), {n} x {n}",
                  med["seqslam"], "s", frames=n, length=LENGTH, seqslam_s=times["seqslam"], seqmatch_s=times["seqmatch"],
                  seqmatch_median_s=med["seqmatch"])]
