"""P12: patch re-ranking cost — seconds per query to re-rank the top K=100 at 640x480 from cached
patch descriptors (<= 1 s), and the patch storage per image (float16, PCA 128: <= 1 MB).

Real Corridor images are encoded at 640x480 (the suite's timing model: ``--weights`` encoder, a
fixed vocabulary), their patches (sizes 2, 5, 8, stride 1, base level: Patch-NetVLAD's defaults)
PCA-reduced and written to a patch file through ``mrnetvlad.io.features``; the file is read back
as ``evaluate --rerank`` reads it, and the first images, as queries, are re-ranked against K
candidates drawn in turn from the other images (the products do not depend on which images they
are, only on their patch counts; RANSAC's work grows with the mutual matches).
Absolute figures, not ratios: the target is the issue's budget on this 2-core CPU.

The details split the time: the same queries with ``scoring=rapid`` (products and mutual
nearest neighbours; rapid scoring itself is negligible) and, by difference, RANSAC; and the
default settings again with ``matmul_dtype=float32`` (the products without bfloat16).
"""

from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.inputs import corridor_paths, timing_model
from benchmarks.timing import Context, Sizes, entry
from mrnetvlad.pipelines.patch_files import load_or_describe
from mrnetvlad.pipelines.rerank import rerank_predictions
from mrnetvlad.pipelines.rerank_settings import RerankSettings

ID = "P12"
TARGETS = {"P12": ("<=", 1.0), "P12-bytes": ("<=", 1.0e6)}
#: mode -> (resize, images encoded, K, queries timed, rerank settings)
MODES = {
    "full": ((640, 480), 8, 100, 4, {}),
    "quick": ((640, 480), 4, 100, 2, {}),
    "smoke": ((160, 128), 2, 4, 1, {"sizes": [2, 5], "pca_samples": 64, "dim": 16}),
}


def run(sizes: Sizes, ctx: Context) -> list[dict]:
    """P12: re-ranking seconds per query (K candidates, cached patches) and patch bytes per image."""
    resize, n_img, k, n_query, over = MODES.get(sizes.mode, MODES["full"])
    q, db = corridor_paths()
    paths = (db + q)[:: max(1, len(db + q) // n_img)][:n_img]
    model = timing_model(resize, ctx.device, weights=ctx.weights)
    model.set_precision("auto")  # describing the patches is not what P12 times
    settings = replace(RerankSettings(k=k), **over)
    with tempfile.TemporaryDirectory(prefix="mrnetvlad-p12-") as tmp:
        cache = Path(tmp) / "patches.h5"
        names = {f"img{i}": p for i, p in enumerate(paths)}
        # write the patch file as evaluate does (describe with the model), then read it back
        load_or_describe(settings, "bench", names, list(names), model, cache, "bench", batch_size=2, progress=False)
        file_bytes = cache.stat().st_size
        store = load_or_describe(settings, "bench", names, list(names), None, cache, "bench", progress=False)
    img_names = list(names)
    # queries are never among their candidates (as in retrieval): an image matched with itself has
    # every patch a mutual match, ~10x the RANSAC work of two different places
    others = img_names[n_query:]
    store.patches.update({f"cand{j}": store.patches[others[j % len(others)]] for j in range(k)})
    q_names = img_names[:n_query]
    db_names = [f"cand{j}" for j in range(k)]
    preds = np.tile(np.arange(k), (n_query, 1))
    sims = np.tile(np.linspace(1.0, 0.5, k, dtype=np.float32), (n_query, 1))

    def per_query(s: RerankSettings) -> float:
        return rerank_predictions(store, q_names, db_names, preds, sims, s, progress=False)[2]

    seconds = per_query(settings)
    rapid = per_query(replace(settings, scoring="rapid"))
    fp32 = per_query(replace(settings, matmul_dtype="float32"))
    per_image = store.bytes_per_image()
    n_patches = float(np.mean([len(store.patches[n]) for n in img_names]))
    res = "{}x{}".format(*resize)
    return [
        entry("P12", TARGETS["P12"], f"patch re-ranking seconds per query, K={k}, {res}, cached patches",
              seconds, "s", k=k, resize=res, queries=n_query, scoring=settings.scoring, sizes=settings.sizes,
              dim=settings.dim, patches_per_image=n_patches, matmul_dtype=settings.matmul_dtype,
              rapid_seconds=rapid, ransac_seconds=max(seconds - rapid, 0.0), float32_products_seconds=fp32),
        entry("P12-bytes", TARGETS["P12-bytes"], f"patch storage bytes per image ({res}, float16, dim {settings.dim})",
              per_image, "B", patches_per_image=n_patches, h5_file_bytes_per_image=file_bytes / n_img,
              images=n_img),
    ]
