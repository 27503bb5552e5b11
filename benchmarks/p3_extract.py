"""P3: end-to-end ``extract`` throughput as a fraction of the bare encoder's (>= 0.85).

``extract`` runs on a checkpoint with a vocabulary and PCA (decode, resize, encode, aggregate,
whiten, write h5); the bare side only runs the encoder on the already decoded batch.
"""

from __future__ import annotations

import numpy as np
import torch

from benchmarks.inputs import corridor_paths, load_batch, timing_model
from benchmarks.timing import Context, Sizes, entry, ratio, time_side_by_side
from benchmarks.workdir import extract_setup
from mrnetvlad.models.whitening import PCAWhitening

ID = "P3"
TARGETS = {"P3": (">=", 0.85)}


def run(sizes: Sizes, ctx: Context) -> list[dict]:
    """P3: bare encoder throughput vs end-to-end ``extract`` (checkpoint with vocab + PCA)."""
    device = ctx.device
    q, db = corridor_paths()
    paths = (q + db)[: sizes.p3_images]
    model = timing_model(sizes.p3_resize, device)
    rng = np.random.default_rng(0)
    model.set_whitening("BR", PCAWhitening.fit(rng.standard_normal((256, model.pool.output_dim)).astype(np.float32), 255))
    batch = load_batch(paths, sizes.p3_resize).to(device)
    with extract_setup(model, paths, sizes) as (run_extract, conf):
        bs = conf.batch_size

        def e2e() -> None:
            with ctx.autocast():
                run_extract(conf)

        def bare() -> None:
            with torch.inference_mode(), ctx.autocast():
                for s in range(0, len(batch), bs):
                    model.encode_levels(batch[s : s + bs], multires=False)

        times = time_side_by_side({"e2e": e2e, "bare": bare}, sizes.repeats, device, warmup=ctx.warmup)
    r = ratio(times, "bare", "e2e")
    return [entry("P3", TARGETS["P3"], "end-to-end extract throughput / bare encoder throughput", r["min_ratio"], "",
                  images=len(paths), resize="{}x{}".format(*sizes.p3_resize), pca_dim=255, **r)]
