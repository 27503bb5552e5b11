"""P10: place maps. A ``map query`` of one image / bare describe of it (<= 1.1), ``map add`` of one
image - its describe time (<= 50 ms), p50/p99 latency per query image (in process and over HTTP),
and the bytes per image of exact and ``ivfpq-refine`` maps.

The map holds Corridor's 111 references described by the timing model; the model and index
stay loaded, as in the service. Each query or add is one image on both sides.
"""

from __future__ import annotations

import itertools
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.inputs import corridor_paths, timing_model
from benchmarks.timing import Context, Sizes, entry, ratio, time_side_by_side
from mrnetvlad.describe import describe_paths
from mrnetvlad.maps import create_map, map_info, open_map
from mrnetvlad.pipelines.maps import add_images

ID = "P10"
TARGETS = {"P10-query": ("<=", 1.1), "P10-add": ("<=", 50.0)}
#: per mode: (input size, map images (0: all 111), latency samples, images of the memory measurement)
# (the bytes-per-image figures are information, not a target: building the ivfpq-refine map of
# 5000 descriptors took 123 s, of 2000 17 s)
P10_SIZES = {"full": ((640, 480), 0, 20, 2_000), "quick": ((320, 240), 0, 20, 2_000),
             "smoke": ((160, 120), 8, 4, 500)}


def _percentiles(values: list[float]) -> dict:
    arr = np.asarray(values) * 1000
    return {"p50_ms": round(float(np.percentile(arr, 50)), 2), "p99_ms": round(float(np.percentile(arr, 99)), 2),
            "samples": len(values)}


def _http_latencies(m, paths: list[Path], samples: int) -> dict | None:
    """Per-image /query latency over loopback (None without the service extra)."""
    try:
        import uvicorn

        from mrnetvlad.client import Client
        from mrnetvlad.service import create_app
    except ImportError:
        return None
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(m), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        while not server.started:
            time.sleep(0.05)
        c = Client(f"http://127.0.0.1:{port}")
        c.query([paths[0]])  # warm-up
        times = []
        for p in itertools.islice(itertools.cycle(paths), samples):
            t0 = time.perf_counter()
            c.query([p], top_k=5)
            times.append(time.perf_counter() - t0)
        return _percentiles(times)
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def _memory_per_image(tmp: Path, num: int, device) -> dict:
    """Bytes per image of an exact and an ivfpq-refine map of ``num`` 4096-D descriptors (K=8)."""
    import faiss

    from mrnetvlad.factory import load_model

    model = load_model(weights="random", config={"num_clusters": 8, "resize": [160, 120], "scales": "1"}, device=device)
    rng = np.random.default_rng(0)
    feats = rng.standard_normal((512, model.pool.dim)).astype(np.float32)
    model.pool.init_from_clusters(feats[:8], feats)
    desc = rng.standard_normal((num, model.descriptor_dim("BR"))).astype(np.float32)
    out = {"dim": int(desc.shape[1]), "images": num}
    for index in ("flat", "ivfpq-refine"):
        m = create_map(tmp / f"mem-{index}", model, "BR", [f"{i}.jpg" for i in range(num)], desc, index=index)
        info = map_info(m)
        # what a loaded map keeps in RAM to answer queries: its faiss index (exact maps: an
        # IndexFlatIP of float32 vectors); the descriptor file is memory-mapped
        ram = faiss.serialize_index(m.search_index()).nbytes / num
        out[index] = {"disk_bytes_per_image": info["bytes_per_image"], "index_ram_bytes_per_image": round(ram, 1),
                      "factory": info["index"]["factory"]}
    return out


def run(sizes: Sizes, ctx: Context) -> list[dict]:
    """P10: map query / bare describe, map add - describe, latency percentiles, bytes per image."""
    resize, map_images, samples, mem_images = P10_SIZES.get(sizes.mode, P10_SIZES["full"])
    queries, refs = corridor_paths(map_images)
    model = timing_model(resize, ctx.device)
    tmp = Path(tempfile.mkdtemp(prefix="mrnetvlad-bench-"))
    try:
        # the map's descriptors are described in `auto` precision (their values do not change
        # the timings; in fp32 at 640x480 this alone took ~85 s); the map and its timings are fp32
        model.set_precision("auto")
        desc = describe_paths(model, refs, ("BR",), sizes.batch_size, progress=False)["BR"]
        model.set_precision("fp32")
        create_map(tmp / "map", model, "BR", [p.name for p in refs], desc, image_root=refs[0].parent)
        m = open_map(tmp / "map", device=str(ctx.device))
        one = queries[0]
        counter = itertools.count()

        def bare() -> None:
            describe_paths(m.model, [one], ("BR",), 1, progress=False)

        def query() -> None:
            m.document(m.match(m.describe([one], 1), [one.name], 5), 5)

        def add() -> None:
            with m.writer():
                add_images(m, [one], [f"added/{next(counter)}.jpg"], batch_size=1)

        times = time_side_by_side({"query": query, "bare": bare, "add": add}, sizes.repeats + 2, ctx.device,
                                  warmup=ctx.warmup)
        latencies = []
        for p in itertools.islice(itertools.cycle(queries), samples):
            t0 = time.perf_counter()
            m.match(m.describe([p], 1), [p.name], 5)
            latencies.append(time.perf_counter() - t0)
        http = _http_latencies(m, queries, samples)
        memory = _memory_per_image(tmp, mem_images, ctx.device)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    r = ratio(times, "query", "bare")
    add_over = (min(times["add"]) - min(times["bare"])) * 1000
    common = {"resize": "{}x{}".format(*resize), "map_images": len(refs), "dim": int(desc.shape[1])}
    return [
        entry("P10-query", TARGETS["P10-query"], "map query of one image / bare describe of it", r["min_ratio"], "x",
              **common, **r, latency_in_process=_percentiles(latencies), latency_http=http, memory=memory),
        entry("P10-add", TARGETS["P10-add"], "map add of one image - its describe time", add_over, "ms",
              **common, add_min_s=min(times["add"]), bare_min_s=min(times["bare"]),
              add_median_s=float(np.median(times["add"]))),
    ]
