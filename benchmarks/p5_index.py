"""P5: ``ivfpq-refine`` vs exact search on real BR+PCA descriptors plus 200k distractors.

Two figures: queries per second over exact search's (>= 20x) and the R@1 loss (<= 1 point).
``--p5-index NAME[@KEY=VALUE;...]`` (repeatable) times other indices on the same data; the first
is scored. ``--p5-whiten`` fits PCA-whitening instead of a plain PCA projection.
"""

from __future__ import annotations

import time

import faiss
import numpy as np
import torch

from benchmarks.timing import Context, Sizes, entry, time_side_by_side
from mrnetvlad.data.registry import load_dataset
from mrnetvlad.describe import describe_paths
from mrnetvlad.evaluation.recall import recall_at_n
from mrnetvlad.factory import load_model
from mrnetvlad.models.whitening import PCAWhitening
from mrnetvlad.pipelines.common import ensure_vocabulary
from mrnetvlad.retrieval.search import build_index, parse_index_spec, search_index
from mrnetvlad.training.clustering import ClusterConfig

ID = "P5"
TARGETS = {
    "P5-qps": (">=", 20.0),
    "P5-recall": ("<=", 1.0),
}


def gaussian_like(real: np.ndarray, count: int, seed: int = 0, chunk: int = 16384) -> np.ndarray:
    """``count`` unit vectors drawn from a Gaussian with the mean and covariance of ``real`` rows."""
    mean = real.mean(0, dtype=np.float64)
    cov = np.cov(real, rowvar=False, dtype=np.float64)
    evals, evecs = np.linalg.eigh(cov)
    root = (evecs * np.sqrt(np.clip(evals, 0, None))).T.astype(np.float32)  # z @ root has covariance cov
    rng = np.random.default_rng(seed)
    out = np.empty((count, real.shape[1]), dtype=np.float32)
    for s in range(0, count, chunk):
        block = rng.standard_normal((min(chunk, count - s), real.shape[1]), dtype=np.float32) @ root
        block += mean.astype(np.float32)
        out[s : s + len(block)] = block / np.linalg.norm(block, axis=1, keepdims=True)
    return out


def run(sizes: Sizes, ctx: Context) -> list[dict]:
    """P5: ``ivfpq-refine`` vs exact search on real BR+PCA descriptors padded with distractors.

    Real database: Corridor refs (native 160x120) and Nordland summer frames (upsampled to
    ``p5_nordland_resize``); queries: Corridor queries and Nordland winter frames. One ImageNet
    VGG-16 + k-means vocabulary (Corridor database), its encoder in ``auto`` precision, describes both; PCA (``p5_pca`` dims) is fitted
    on the real database; distractors are drawn from a Gaussian with the real descriptors' mean
    and covariance. The exact baseline is a faiss ``IndexFlatIP`` holding the database. The R@1 loss reported is the worse of the two
    query sets.
    """
    device, weights = ctx.device, ctx.weights
    k = 100
    corridor = load_dataset("corridor")
    nordland = load_dataset("nordland64")
    nc = sizes.p5_images or corridor.num_queries
    c_q, c_db = corridor.queries[:nc], corridor.database[:nc]
    c_pos = [p[p < nc] for p in corridor.positives[:nc]]
    step = sizes.p5_nordland_step
    nordland = nordland.subset(range(0, nordland.num_queries, step), range(0, nordland.num_database, step))
    model = load_model(weights=weights, config={"resize": None, "scales": "1"}, device=device)
    # the encoder in bf16 where it is native (what `auto` and the demo use): P5 times search, and
    # describing the 7374 images in fp32 was most of its run
    model.set_precision("auto")
    t0 = time.perf_counter()
    kept = ensure_vocabulary(model, c_db, conf=ClusterConfig(), keep_levels=True, progress=False)
    described = {
        "corridor_db": describe_paths(model, c_db, ["BR"], encoded=kept, progress=False)["BR"],
        "corridor_q": describe_paths(model, c_q, ["BR"], progress=False)["BR"],
    }
    model.config.resize = list(sizes.p5_nordland_resize) if sizes.p5_nordland_resize else None
    for name, ds_paths in (("nordland_db", nordland.database), ("nordland_q", nordland.queries)):
        # 64 frames of 128x64 per batch: batches of 8 such small images left the encoder idle on overheads
        described[name] = describe_paths(model, ds_paths, ["BR"], batch_size=64, progress=False)["BR"]
    describe_s = time.perf_counter() - t0
    real_db = np.concatenate([described["corridor_db"], described["nordland_db"]])
    queries_raw = np.concatenate([described["corridor_q"], described["nordland_q"]])
    sets = {"corridor": (slice(0, nc), c_pos),
            "nordland": (slice(nc, len(queries_raw)), [p + nc for p in nordland.positives])}
    pca = PCAWhitening.fit(real_db, min(sizes.p5_pca, len(real_db) - 1), whiten=sizes.p5_whiten)
    with torch.inference_mode():
        db_p, q_p = (pca(torch.from_numpy(x)).numpy() for x in (real_db, queries_raw))
    dim = db_p.shape[1]
    full_db = np.empty((len(db_p) + sizes.p5_distractors, dim), dtype=np.float32)
    full_db[: len(db_p)] = db_p
    full_db[len(db_p):] = gaussian_like(db_p, sizes.p5_distractors, seed=0)

    def score(idx: np.ndarray) -> dict[str, float]:
        return {name: 100 * recall_at_n(idx[sl], pos, ns=(1,))["1"] for name, (sl, pos) in sets.items()}

    # exact baseline: a faiss flat index holding the database (one BLAS pass). The library's
    # streamed exact search (P4's subject, no second copy of the database) was 1.4-2.3x slower
    # in every run (13.1 / 9.2 s, 21.4 / 9.5 s) and is no longer timed here.
    cpu = torch.device("cpu")
    flat_index = faiss.IndexFlatIP(dim)
    flat_index.add(full_db)
    flat_times = []
    for _ in range(max(1, min(2, sizes.repeats))):  # the first call also gives the exact neighbours
        t = time.perf_counter()
        _, exact_idx = flat_index.search(q_p, k)
        flat_times.append(time.perf_counter() - t)
    del flat_index
    flat_s = min(flat_times)
    exact_qps = len(q_p) / flat_s
    exact_r1 = score(exact_idx)
    tiled = np.tile(q_p, (sizes.p5_query_repeat, 1))
    compressed: dict[str, dict] = {}
    for spec in sizes.p5_indices:
        name, params = parse_index_spec(spec)
        t = time.perf_counter()
        fidx, cfg = build_index(full_db, index=name, index_params=params)
        build_s = time.perf_counter() - t
        _, idx = search_index(fidx, q_p, k)
        search_s = min(time_side_by_side({"search": lambda fidx=fidx: search_index(fidx, tiled, k)}, sizes.repeats,
                                         cpu, warmup=False)["search"])
        r1 = score(idx)
        compressed[spec] = {
            "qps": len(tiled) / search_s, "speedup": len(tiled) / search_s / exact_qps, "build_s": build_s,
            "r1": r1, "r1_loss": {s_: exact_r1[s_] - r1[s_] for s_ in sets},
            "top1_agreement": {s_: float(np.mean(idx[sl, 0] == exact_idx[sl, 0])) for s_, (sl, _) in sets.items()},
            "bytes_per_vector": fidx.sa_code_size(),  # a Refine index: both stages' codes
            **{key: cfg[key] for key in ("factory", "nprobe", "k_factor")},
        }
        del fidx
    best = compressed[sizes.p5_indices[0]]
    common = {
        "database": len(full_db), "real_database": len(db_p), "queries": {s_: len(p) for s_, (_, p) in sets.items()},
        "dim": dim, "pca": "whitening" if sizes.p5_whiten else "projection", "k": k, "weights": weights,
        "resize": {"corridor": "native 160x120", "nordland": "{}x{}".format(*sizes.p5_nordland_resize)},
        "nordland_step": sizes.p5_nordland_step, "describe_s": describe_s,
        "exact": {"qps": exact_qps, "faiss_flat_s": flat_s, "r1": exact_r1,
                  "bytes_per_vector": 4 * dim},
        "compressed": compressed,
    }
    return [
        entry("P5-qps", TARGETS["P5-qps"], f"{best['factory'].split(',Refine')[0]}+refine / exact queries per second",
              best["speedup"], "x", **common),
        entry("P5-recall", TARGETS["P5-recall"],
              "R@1 loss (exact - compressed), worse of Corridor / Nordland queries, points",
              max(best["r1_loss"].values()), "pt", **common),
    ]
