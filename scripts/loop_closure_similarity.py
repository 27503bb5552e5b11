"""Query x database similarity matrices of several variants from ONE encoder pass per image.

For the loop-closure measurements of ``docs/loop_closure.md``: the model (ImageNet VGG-16,
k-means vocabulary on the database, as ``evaluate`` builds it) describes the database and the
queries once for every variant asked, and writes ``OUT/S_<VARIANT>.npy`` (float32, queries x
database) plus ``OUT/info.json``. Descriptors are never all held in memory at full precision:
images are described in chunks; a variant whose database would exceed ``--max-db-bytes`` in
float32 (BR+SPC, 688128-D) keeps its database descriptors in float16 (multiplied by sqrt(dim)
first, so entries stay in float16's normal range), and query rows are multiplied against it
in float32 chunk by chunk. Resumable: each chunk's database descriptors and query rows are
saved in ``OUT/parts/`` as they are made (and the vocabulary in ``OUT/vocabulary.npz``), so a
killed run re-started with the same arguments skips what it has. Usage::

    MRNETVLAD_DATA=../shared/data python scripts/loop_closure_similarity.py --dataset nordland64 \
        --radius 2 --resize 320x160 --precision bf16 --variant BR --out outputs/lc/br [--frames 0:1200]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from mrnetvlad.data.registry import load_dataset
from mrnetvlad.describe import describe_paths
from mrnetvlad.models.fingerprint import model_fingerprint
from mrnetvlad.pipelines.common import ensure_vocabulary, make_model, seed_everything


def similarity_rows(q: np.ndarray, db: np.ndarray, scale: float, block: int = 256) -> np.ndarray:
    """``q @ db.T / scale`` in float32, ``db`` (float16 or float32) converted a block of rows at a time."""
    qt = torch.from_numpy(np.ascontiguousarray(q, dtype=np.float32))
    out = np.empty((len(q), len(db)), dtype=np.float32)
    for s in range(0, len(db), block):
        d = torch.from_numpy(np.asarray(db[s:s + block], dtype=np.float32))
        out[:, s:s + block] = (qt @ d.T).numpy() / scale
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="nordland64")
    ap.add_argument("--radius", type=float, default=None)
    ap.add_argument("--resize", default="320x160")
    ap.add_argument("--precision", default="bf16")
    ap.add_argument("--weights", default="auto")
    ap.add_argument("--variant", dest="variants", action="append", required=True)
    ap.add_argument("--frames", default=None, help="START:STOP, the same frame range on both sides")
    ap.add_argument("--chunk", type=int, default=256, help="images described per chunk")
    ap.add_argument("--max-db-bytes", type=int, default=2 * 1024**3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    ds = load_dataset(args.dataset, radius=args.radius)
    if args.frames:
        a, b = (int(x) for x in args.frames.split(":"))
        ds = ds.subset(range(a, b), range(a, b), name=f"{ds.name}/frames{a}-{b}", meta={"frames": [a, b]})
    args.out.mkdir(parents=True, exist_ok=True)
    parts = args.out / "parts"
    parts.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    seed_everything(args.seed)
    model = make_model(args.weights, None, None, args.resize, precision=args.precision)
    seed_everything(args.seed)
    kept = ensure_vocabulary(model, ds.database, args.out / "vocabulary.npz", None, keep_levels=True)
    dims = {v: model.descriptor_dim(v) for v in args.variants}
    half = {v: ds.num_database * dims[v] * 4 > args.max_db_bytes for v in args.variants}
    scale = {v: float(np.sqrt(dims[v])) if half[v] else 1.0 for v in args.variants}
    tag = {v: v.replace("+", "_") for v in args.variants}

    def save(path: Path, arr: np.ndarray) -> None:
        tmp = path.with_name(path.name + ".tmp.npy")
        np.save(tmp, arr)
        tmp.replace(path)  # a chunk file exists only whole

    db = {v: np.zeros((ds.num_database, dims[v]), dtype=np.float16 if half[v] else np.float32) for v in args.variants}
    for s in range(0, ds.num_database, args.chunk):
        idx = list(range(s, min(s + args.chunk, ds.num_database)))
        files = {v: parts / f"db_{tag[v]}_{s}.npy" for v in args.variants}
        if all(f.is_file() for f in files.values()):
            for v in args.variants:
                db[v][idx] = np.load(files[v])
            continue
        enc = kept.subset(idx) if kept is not None else None
        out = describe_paths(model, [ds.database[i] for i in idx], args.variants, 8, enc, desc=f"database {s}")
        for v in args.variants:
            db[v][idx] = out[v] * scale[v]
            save(files[v], db[v][idx])
    kept = None
    sims = {v: np.zeros((ds.num_queries, ds.num_database), dtype=np.float32) for v in args.variants}
    for s in range(0, ds.num_queries, args.chunk):
        idx = slice(s, min(s + args.chunk, ds.num_queries))
        files = {v: parts / f"S_{tag[v]}_{s}.npy" for v in args.variants}
        if all(f.is_file() for f in files.values()):
            for v in args.variants:
                sims[v][idx] = np.load(files[v])
            continue
        out = describe_paths(model, ds.queries[idx], args.variants, 8, desc=f"queries {s}")
        for v in args.variants:
            sims[v][idx] = similarity_rows(out[v], db[v], scale[v])
            save(files[v], sims[v][idx])
    wall = round(time.perf_counter() - t0, 1)
    for v in args.variants:
        np.save(args.out / f"S_{v.replace('+', '_')}.npy", sims[v])
    info = {"dataset": ds.name, "spec": args.dataset, "radius": args.radius, "num_queries": ds.num_queries,
            "num_database": ds.num_database, "resize": args.resize, "precision": model.precision,
            "variants": args.variants, "descriptor_dim": dims, "float16_database": half,
            "fingerprints": {v: model_fingerprint(model, v) for v in args.variants}, "wall_seconds": wall,
            "frames": args.frames, "torch_threads": torch.get_num_threads(),
            "note": "wall_seconds of the last (possibly resumed) run only"}
    (args.out / "info.json").write_text(json.dumps(info, indent=2) + "\n")
    print(json.dumps(info))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
