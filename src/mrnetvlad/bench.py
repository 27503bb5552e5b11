"""Performance benchmark suite: ``python -m mrnetvlad.bench [--quick] [--json FILE]``.

Every target (issue 5) is a *ratio measured side by side in one run*, so it holds on a noisy
shared machine: the candidate and its reference are timed interleaved, ``repeats`` times, and the
ratio of the minima is reported (the median ratio is recorded too). See ``docs/performance.md``
for what each figure means and ``benchmarks/README.md`` for how to run it.

=====  ==========================================================================  ===============
id     measure                                                                     target
=====  ==========================================================================  ===============
P1     MR-NetVLAD aggregation (K=64, D=512, B=4, ~1840 positions of a 640x480      >= 20x loop,
       L=10 pyramid) vs a per-centre loop oracle and vs the one-bmm floor; peak     <= 1.5x floor,
       tensor memory; max abs diff of the normalised descriptors                    mem <= loop,
                                                                                    diff <= 1e-5
P2     BR+MLR (L=10) / BR extraction time on real (upsampled) images               <= 1.65
P3     bare encoder throughput / end-to-end ``extract`` throughput (as a fraction) >= 0.85
P4     peak RSS of evaluating a 100k x 4096 float32 database with 10k queries      <= 2.5 GB
P5     ``ivfpq-refine`` index vs exact search, real BR+PCA descriptors + 200k       >= 20x, <= 1 pt
       distractors: queries/s ratio and R@1 loss
P6     feature-cache refresh time / bare multi-res extraction of the same images   <= 1.1
=====  ==========================================================================  ===============

Peak memory (P1) is measured by counting tensor bytes: a ``TorchDispatchMode`` sees every
tensor an operator returns, adds its storage's bytes the first time that storage is seen and
subtracts them when the last tensor on it is freed (``tracemalloc`` does not see torch's
allocator). P4 runs in a subprocess and reads its own peak RSS (``VmHWM``, see ``peak_rss_bytes``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import weakref
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode


def data_root() -> Path:
    """The real data folder ($MRNETVLAD_DATA), with a clear error when it is not set."""
    root = os.environ.get("MRNETVLAD_DATA")
    if not root:
        raise SystemExit("bench: MRNETVLAD_DATA is not set: point it at the folder holding corridor/ and nordland64/ (real images for P2, P3, P5, P6)")
    return Path(root)


WARMUP = True  # one untimed call of each function first (off in --smoke)


# ------------------------------------------------------------------------------------------
# sizes
# ------------------------------------------------------------------------------------------
@dataclass
class Sizes:
    """Problem sizes of one benchmark mode (``full``, ``quick`` or ``smoke``)."""

    mode: str
    repeats: int = 5
    p1_batch: int = 4
    p1_image: tuple[int, int] = (640, 480)  # (W, H) whose L=10 pyramid gives the positions
    p2_sizes: list[tuple[int, int]] = field(default_factory=lambda: [(640, 480), (320, 240)])
    p2_images: int = 8  # one batch of the default extraction batch size (describe_many, extract)
    p3_images: int = 32
    p3_resize: tuple[int, int] = (320, 240)
    p4_database: int = 100_000
    p4_queries: int = 10_000
    p4_dim: int = 4096
    p5_images: int = 0  # Corridor queries / refs (0: all 111)
    p5_nordland_step: int = 1  # every n-th Nordland frame (3576 summer refs, 3576 winter queries)
    p5_nordland_resize: tuple[int, int] = (128, 64)
    p5_distractors: int = 200_000
    p5_pca: int = 1024
    p5_whiten: bool = False
    p5_indices: list[str] = field(default_factory=lambda: ["ivfpq-refine", "ivfpq"])  # the first is P5's
    p5_query_repeat: int = 10  # the queries are tiled to time the compressed search stably
    p6_images: int = 16
    p6_extra_repeats: int = 4
    p6_resize: tuple[int, int] = (320, 240)
    batch_size: int = 4


SIZES = {
    "full": Sizes("full"),
    "quick": Sizes(
        "quick", repeats=3, p2_sizes=[(640, 480), (320, 240)], p2_images=4, p3_images=8, p4_database=20_000,
        p4_queries=2_000, p5_nordland_step=8, p5_distractors=50_000, p5_pca=512, p5_indices=["ivfpq-refine"],
        p5_query_repeat=10, p6_images=8, p6_extra_repeats=2,
    ),
    "smoke": Sizes(
        "smoke", repeats=1, p1_batch=1, p1_image=(320, 240), p2_sizes=[(160, 160)], p2_images=1, p3_images=2,
        p3_resize=(160, 160), p4_database=2_000, p4_queries=200, p4_dim=256, p5_images=16, p5_nordland_step=600,
        p5_nordland_resize=(64, 32), p5_distractors=2_000, p5_pca=8, p5_query_repeat=2, p6_images=2, p6_extra_repeats=0, p6_resize=(160, 160), batch_size=2,
    ),
}

TARGETS = {
    "P1-speedup": (">=", 20.0),
    "P1-floor": ("<=", 1.5),
    "P1-memory": ("<=", 1.0),
    "P1-diff": ("<=", 1e-5),
    "P2": ("<=", 1.65),
    "P3": (">=", 0.85),
    "P4": ("<=", 2.5),
    "P5-qps": (">=", 20.0),
    "P5-recall": ("<=", 1.0),
    "P6": ("<=", 1.1),
}


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------
def machine_info(device: torch.device) -> dict:
    """CPU model, cores, torch/faiss versions, threads and the device used."""
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    info = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "device": str(device),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    try:
        import faiss

        info["faiss"] = faiss.__version__
    except ImportError:  # pragma: no cover - faiss is a dependency
        pass
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_side_by_side(fns: dict[str, Callable[[], object]], repeats: int, device: torch.device,
                      warmup: bool | None = None) -> dict[str, list[float]]:
    """Wall times of each function, interleaved ``repeats`` times (one warm-up call each).

    The order alternates between repeats (A B, B A, ...) so that neither function always runs
    right after the other (warm caches, a neighbour's burst) on a shared machine.
    """
    if warmup is None:
        warmup = WARMUP
    if warmup:
        for f in fns.values():
            f()
        _sync(device)
    times: dict[str, list[float]] = {k: [] for k in fns}
    for r in range(repeats):
        order = list(fns.items())
        for k, f in order if r % 2 == 0 else order[::-1]:
            _sync(device)
            start = time.perf_counter()
            f()
            _sync(device)
            times[k].append(time.perf_counter() - start)
    return times


def ratio(times: dict[str, list[float]], num: str, den: str) -> dict[str, float]:
    """``num / den`` of the minima (primary) and of the medians."""
    return {
        "min_ratio": min(times[num]) / min(times[den]),
        "median_ratio": statistics.median(times[num]) / statistics.median(times[den]),
        f"{num}_min_s": min(times[num]),
        f"{den}_min_s": min(times[den]),
    }


def entry(tid: str, measure: str, measured: float, unit: str = "", **details) -> dict:
    """One JSON result: measured figure, target, pass/fail and details."""
    op, value = TARGETS[tid]
    ok = measured >= value if op == ">=" else measured <= value
    return {"id": tid, "measure": measure, "measured": float(measured), "unit": unit,
            "target": f"{op} {value:g}", "target_value": value, "pass": bool(ok), "details": details}


class TensorMemoryTracker(TorchDispatchMode):
    """Peak bytes of live tensor storages created by operators inside the mode.

    Storages are counted once (views share them) and released when the last tensor returned on
    them is garbage collected. Inputs that existed before the mode are not counted.
    """

    def __init__(self) -> None:
        super().__init__()
        self.live = 0
        self.peak = 0
        self._refs: dict[int, list[int]] = {}  # storage ptr -> [tensor count, bytes]

    def _release(self, ptr: int) -> None:
        rec = self._refs.get(ptr)
        if rec is None:
            return
        rec[0] -= 1
        if rec[0] == 0:
            self.live -= rec[1]
            del self._refs[ptr]

    def _track(self, t: torch.Tensor) -> None:
        storage = t.untyped_storage()
        ptr = storage.data_ptr()
        if ptr == 0:
            return
        rec = self._refs.get(ptr)
        if rec is None:
            rec = self._refs[ptr] = [0, storage.nbytes()]
            self.live += rec[1]
            self.peak = max(self.peak, self.live)
        rec[0] += 1
        weakref.finalize(t, self._release, ptr)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001 - torch API
        out = func(*args, **(kwargs or {}))
        for t in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(t, torch.Tensor):
                self._track(t)
        return out


def peak_tensor_bytes(fn: Callable[[], object]) -> int:
    """Peak live tensor bytes allocated while ``fn`` runs (its result is dropped)."""
    tracker = TensorMemoryTracker()
    with tracker:
        result = fn()
        peak = tracker.peak
        del result
    return peak


# ------------------------------------------------------------------------------------------
# P1: aggregation
# ------------------------------------------------------------------------------------------
def pyramid_map_sizes(width: int, height: int, scales: str = "1-10") -> list[tuple[int, int]]:
    """conv5_3 (h, w) of each level of a stride pyramid of a ``width`` x ``height`` image."""
    from mrnetvlad.models.pyramid import level_size, parse_scales

    spec = parse_scales(scales)
    out = []
    for i in range(spec.num_levels):
        h, w = level_size(height, width, spec, i)
        for _ in range(4):  # four 2x2 max-pools before conv5_3 (floor)
            h, w = h // 2, w // 2
        if h > 0 and w > 0:
            out.append((h, w))
    return out


def loop_oracle(levels: list[torch.Tensor], weight: torch.Tensor, bias: torch.Tensor | None,
                centroids: torch.Tensor, reuse_buffer: bool = False) -> torch.Tensor:
    """MR-NetVLAD the simple way: union of normalised features, softmax, one loop per centre.

    ``weight`` (K, D), ``centroids`` (K, D). Returns the normalised (B, K*D) descriptor. Each
    centre forms its (B, N, D) residual tensor; ``reuse_buffer`` writes every centre's residual
    into one buffer instead: the same loop and memory traffic without the allocation (and page
    faults) of K fresh tensors, the fastest the loop gets and the strictest reference (its
    ``out=`` ops need autograd off: the benchmark times it under ``inference_mode``).
    """
    x = torch.cat([F.normalize(lv.flatten(2), p=2, dim=1) for lv in levels], dim=2)  # (B, D, N)
    logits = torch.einsum("kd,bdn->bkn", weight, x)
    if bias is not None:
        logits = logits + bias.view(1, -1, 1)
    a = torch.softmax(logits, dim=1)
    xt = x.transpose(1, 2)  # (B, N, D)
    vlad = x.new_empty(x.shape[0], centroids.shape[0], x.shape[1])  # (B, K, D)
    residual = torch.empty_like(xt) if reuse_buffer else None
    for k in range(centroids.shape[0]):
        if residual is None:
            vlad[:, k] = ((xt - centroids[k].view(1, 1, -1)) * a[:, k, :].unsqueeze(-1)).sum(dim=1)
        else:
            torch.sub(xt, centroids[k], out=residual)
            residual.mul_(a[:, k, :].unsqueeze(-1))
            torch.sum(residual, dim=1, out=vlad[:, k])
    vlad = F.normalize(vlad, p=2, dim=-1)
    return F.normalize(vlad.flatten(1), p=2, dim=1)


def make_p1_inputs(sizes: Sizes, device: torch.device, seed: int = 0):
    """A vocabulary-initialised MR-NetVLAD layer and ReLU-like conv5_3 levels."""
    from mrnetvlad.models.netvlad import MultiResNetVLAD

    gen = torch.Generator().manual_seed(seed)
    pool = MultiResNetVLAD(64, 512)
    shapes = pyramid_map_sizes(*sizes.p1_image)
    levels = [torch.randn(sizes.p1_batch, 512, h, w, generator=gen).clamp_min_(0) for h, w in shapes]
    sample = torch.cat([F.normalize(lv.flatten(2), dim=1) for lv in levels], 2).transpose(1, 2).reshape(-1, 512)
    pick = sample[torch.randperm(sample.shape[0], generator=gen)[:64]]
    pool.init_from_clusters(pick.numpy(), sample.numpy())
    pool = pool.to(device).eval()
    return pool, [lv.to(device) for lv in levels]


def bench_p1(sizes: Sizes, device: torch.device) -> list[dict]:
    """P1: optimised aggregation vs the per-centre loop, vs the bmm floor; memory; accuracy."""
    pool, levels = make_p1_inputs(sizes, device)
    n = sum(lv.shape[-1] * lv.shape[-2] for lv in levels)
    weight = pool.conv.weight.flatten(1)
    bias = pool.conv.bias
    with torch.inference_mode():
        x = torch.cat([pool._flatten(lv) for lv in levels], dim=2)
        a = pool.soft_assign(x)
        xt = x.transpose(1, 2).contiguous()
        c = pool.centroids

        def optimised() -> torch.Tensor:
            return pool(levels)

        def oracle() -> torch.Tensor:
            return loop_oracle(levels, weight, bias, c)

        def oracle_buffered() -> torch.Tensor:
            return loop_oracle(levels, weight, bias, c, reuse_buffer=True)

        def floor() -> torch.Tensor:  # the one matrix product the aggregation cannot avoid
            return torch.bmm(a, xt)

        def aggregate_step() -> torch.Tensor:  # the optimised path's residual sum, assignment given
            return pool.aggregate_assigned(a, x)

        def assign_floor() -> torch.Tensor:  # floor of the whole layer: assignment + aggregation
            return torch.bmm(a, xt), torch.einsum("kd,bdn->bkn", weight, x)

        times = time_side_by_side(
            {"optimised": optimised, "floor": floor, "aggregate": aggregate_step, "layer_floor": assign_floor},
            max(5, 4 * sizes.repeats), device,
        )
        # each repeat interleaved with the optimised path. The oracle's time varies 3x between
        # repeats (0.12-0.5 s at full size: its 64 x 15 MB temporaries page-fault or not,
        # depending on the allocator's state), so it gets 2 * repeats + 2 repeats: its minimum
        # is the loop at its best, the reference. The buffered loop (no allocations) is the
        # stricter reference the JSON also reports.
        slow = time_side_by_side({"oracle": oracle, "optimised": optimised, "oracle_buffered": oracle_buffered},
                                 2 * sizes.repeats + 2, device, warmup=False)
        for key in ("oracle", "oracle_buffered"):
            times[key] = slow[key]
        times["optimised"] += slow["optimised"]
        diff = float((optimised() - oracle()).abs().max())
        buffered_diff = float((oracle_buffered() - oracle()).abs().max())
    mem_opt = peak_tensor_bytes(lambda: torch.inference_mode()(optimised)())
    mem_loop = peak_tensor_bytes(lambda: torch.inference_mode()(oracle)())
    common = {"positions": n, "batch": sizes.p1_batch, "K": 64, "D": 512, "image": list(sizes.p1_image)}
    speed = ratio(times, "oracle", "optimised")
    strict = ratio(times, "oracle_buffered", "optimised")
    fl = ratio(times, "aggregate", "floor")
    whole = ratio(times, "optimised", "layer_floor")
    return [
        entry("P1-speedup", "loop oracle time / optimised MR-NetVLAD forward", speed["min_ratio"], "x", **speed,
              vs_loop_reusing_buffer={**strict, "max_abs_diff_to_oracle": buffered_diff}, **common),
        entry("P1-floor", "optimised residual-sum step / one bmm (B,K,N)x(B,N,D)", fl["min_ratio"], "x", **fl,
              whole_layer_vs_two_products=whole, **common),
        entry("P1-memory", "peak tensor bytes optimised / loop oracle", mem_opt / mem_loop, "x",
              optimised_bytes=mem_opt, loop_bytes=mem_loop, method="TorchDispatchMode storage bytes", **common),
        entry("P1-diff", "max abs diff, normalised descriptors, optimised vs loop", diff, "", **common),
    ]


# ------------------------------------------------------------------------------------------
# models and images
# ------------------------------------------------------------------------------------------
def corridor_paths(limit: int = 0) -> tuple[list[Path], list[Path]]:
    """(queries, database) image paths of Corridor, ``limit`` of each when > 0."""
    root = data_root() / "corridor"
    q = sorted((root / "query").glob("*.jpg"))
    db = sorted((root / "ref").glob("*.jpg"))
    if not q or not db:
        raise SystemExit(f"bench: Corridor images not found under {root} (set MRNETVLAD_DATA)")
    return (q[:limit], db[:limit]) if limit else (q, db)


def timing_model(resize: tuple[int, int] | None, device: torch.device, weights: str = "random"):
    """A model with an initialised (random) vocabulary: timing does not depend on the weights."""
    from mrnetvlad.models.model import load_model

    torch.manual_seed(0)
    model = load_model(weights=weights, config={"resize": list(resize) if resize else None}, device=device)
    k, d = model.pool.num_clusters, model.pool.dim
    gen = np.random.default_rng(0)
    feats = gen.standard_normal((2048, d)).astype(np.float32)
    feats /= np.linalg.norm(feats, axis=1, keepdims=True)
    model.pool.init_from_clusters(feats[:k], feats)
    return model.eval()


def load_batch(paths: list[Path], resize: tuple[int, int] | None) -> torch.Tensor:
    from mrnetvlad.data.images import load_tensor

    return torch.stack([load_tensor(p, resize) for p in paths])


def vgg_flops(height: int, width: int) -> float:
    """Multiply-adds x2 of VGG-16 to conv5_3 on one ``height`` x ``width`` image."""
    from mrnetvlad.models.encoder import VGG16_LAYOUT

    h, w, c, total = height, width, 3, 0.0
    for item in VGG16_LAYOUT:
        if item == "M":
            h, w = h // 2, w // 2
        else:
            total += 2.0 * h * w * c * item * 9
            c = item
    return total


def bench_p2(sizes: Sizes, device: torch.device, autocast: Callable) -> list[dict]:
    """P2: BR+MLR / BR extraction time (describe_batch) on the same upsampled real images."""
    from mrnetvlad.models.pyramid import level_size, parse_scales

    q, _ = corridor_paths()
    out = []
    spec = parse_scales("1-10")
    largest = max(w * h for w, h in sizes.p2_sizes)
    for w, h in sizes.p2_sizes:
        model = timing_model((w, h), device)
        batch = load_batch(q[: sizes.p2_images], (w, h)).to(device)
        # a smaller size gets more repeats (up to 3x, ~ its share of the pixels): each size is
        # then timed over a similar stretch of wall time, so one slow phase of a shared
        # machine weighs on it no more than on the largest size
        repeats = sizes.repeats * min(3, max(1, round(largest / (w * h))))
        with torch.inference_mode(), autocast():
            times = time_side_by_side(
                {"mlr": lambda m=model, b=batch: m.describe_batch(b, ("BR+MLR",)),
                 "br": lambda m=model, b=batch: m.describe_batch(b, ("BR",))},
                repeats, device,
            )
        flops = [vgg_flops(*level_size(h, w, spec, i)) for i in range(spec.num_levels)]
        r = ratio(times, "mlr", "br")
        out.append(entry("P2", f"BR+MLR(L=10) / BR extraction time at {w}x{h}", r["min_ratio"], "x", size=f"{w}x{h}",
                         images=sizes.p2_images, repeats=repeats, flop_floor=sum(flops) / flops[0], **r))
    return out


def bench_p3(sizes: Sizes, device: torch.device, autocast: Callable) -> list[dict]:
    """P3: bare encoder throughput vs end-to-end ``extract`` (checkpoint with vocab + PCA)."""
    from mrnetvlad.models.checkpoint import save_checkpoint
    from mrnetvlad.models.whitening import PCAWhitening
    from mrnetvlad.pipelines import extract

    q, db = corridor_paths()
    paths = (q + db)[: sizes.p3_images]
    model = timing_model(sizes.p3_resize, device)
    rng = np.random.default_rng(0)
    model.set_whitening("BR", PCAWhitening.fit(rng.standard_normal((256, model.pool.output_dim)).astype(np.float32), 255))
    tmp = Path(tempfile.mkdtemp(prefix="mrnetvlad-bench-"))
    try:
        img_dir = tmp / "images"
        img_dir.mkdir()
        for i, p in enumerate(paths):
            shutil.copy(p, img_dir / f"{i:05d}{p.suffix}")
        ckpt = save_checkpoint(model, tmp / "model.pt")
        batch = load_batch(paths, sizes.p3_resize).to(device)
        bs = sizes.batch_size * 2
        conf = extract.ExtractConfig(variant="BR", checkpoint=str(ckpt), resize="{}x{}".format(*sizes.p3_resize),
                                     batch_size=bs)
        run_no = [0]

        def e2e() -> None:
            run_no[0] += 1
            with autocast():
                extract.main(conf, img_dir, tmp / f"out{run_no[0]}.h5", progress=False)

        def bare() -> None:
            with torch.inference_mode(), autocast():
                for s in range(0, len(batch), bs):
                    model.encode_levels(batch[s : s + bs], multires=False)

        times = time_side_by_side({"e2e": e2e, "bare": bare}, sizes.repeats, device)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    r = ratio(times, "bare", "e2e")
    return [entry("P3", "end-to-end extract throughput / bare encoder throughput", r["min_ratio"], "",
                  images=len(paths), resize="{}x{}".format(*sizes.p3_resize), pca_dim=255, **r)]


# ------------------------------------------------------------------------------------------
# P4: evaluation memory (subprocess)
# ------------------------------------------------------------------------------------------
def peak_rss_bytes() -> int:
    """This process's peak resident memory: ``VmHWM`` of ``/proc/self/status`` on Linux.

    Not ``ru_maxrss``: Linux carries it across ``fork`` + ``exec``, so a child started from a
    2.5 GB benchmark process reports at least 2.5 GB whatever it allocates itself. ``VmHWM``
    belongs to the process's own address space. Elsewhere ``ru_maxrss`` (bytes on macOS).
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024  # kB
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024


def p4_child(n_db: int, n_q: int, dim: int) -> dict:
    """Evaluate synthetic unit vectors the way ``evaluate`` does; report peak RSS."""
    from mrnetvlad.evaluation.recall import recall_at_n
    from mrnetvlad.retrieval.search import search_with_info

    rng = np.random.default_rng(0)
    base_rss = peak_rss_bytes()
    database = np.empty((n_db, dim), dtype=np.float32)
    for s in range(0, n_db, 8192):
        chunk = rng.standard_normal((min(8192, n_db - s), dim), dtype=np.float32)
        database[s : s + len(chunk)] = chunk / np.linalg.norm(chunk, axis=1, keepdims=True)
    truth = rng.integers(0, n_db, n_q)
    queries = database[truth]  # a copy; perturbed in place, block by block (no full-size temporaries)
    for s in range(0, n_q, 8192):
        queries[s : s + 8192] += 0.05 * rng.standard_normal((min(8192, n_q - s), dim), dtype=np.float32)
    start = time.perf_counter()
    _, idx, info = search_with_info(database, queries, k=100)
    rec = recall_at_n(idx, [np.array([t]) for t in truth], ns=(1, 5, 10))
    peak = peak_rss_bytes()
    return {"peak_rss_bytes": peak, "rss_after_imports_bytes": base_rss, "method": "VmHWM",
            "matrix_bytes": database.nbytes + queries.nbytes, "search_s": time.perf_counter() - start,
            "recall": rec, "index": info["factory"]}


def bench_p4(sizes: Sizes) -> list[dict]:
    """P4: peak RSS of the evaluation path on a synthetic database, in a fresh process."""
    cmd = [sys.executable, "-m", "mrnetvlad.bench", "--p4-child",
           f"{sizes.p4_database},{sizes.p4_queries},{sizes.p4_dim}"]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"P4 child failed: {res.stderr.strip().splitlines()[-1:]}")
    data = json.loads(res.stdout.strip().splitlines()[-1])
    scale = sizes.p4_database * sizes.p4_dim / (100_000 * 4096)
    return [entry("P4", f"peak RSS, {sizes.p4_database}x{sizes.p4_dim} db, {sizes.p4_queries} queries",
                  data["peak_rss_bytes"] / 1e9, "GB", reduced_sizes=scale < 1, **data)]


# ------------------------------------------------------------------------------------------
# P5: compressed index
# ------------------------------------------------------------------------------------------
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


def bench_p5(sizes: Sizes, device: torch.device, weights: str) -> list[dict]:
    """P5: ``ivfpq-refine`` vs exact search on real BR+PCA descriptors padded with distractors.

    Real database: Corridor refs (native 160x120) and Nordland summer frames (upsampled to
    ``p5_nordland_resize``); queries: Corridor queries and Nordland winter frames. One ImageNet
    VGG-16 + k-means vocabulary (Corridor database) describes both; PCA (``p5_pca`` dims) is fitted
    on the real database; distractors are drawn from a Gaussian with the real descriptors' mean
    and covariance. The exact baseline is the faster of the library's streamed exact search and a
    faiss ``IndexFlatIP`` holding the database. The R@1 loss reported is the worse of the two
    query sets.
    """
    import faiss

    from mrnetvlad.data.registry import load_dataset
    from mrnetvlad.evaluation.recall import recall_at_n
    from mrnetvlad.models.model import load_model
    from mrnetvlad.models.whitening import PCAWhitening
    from mrnetvlad.pipelines.common import describe_images, ensure_vocabulary
    from mrnetvlad.pipelines.table import subsample_dataset
    from mrnetvlad.retrieval.search import (
        build_index,
        parse_index_spec,
        search_index,
        search_with_info,
    )
    from mrnetvlad.training.clustering import ClusterConfig

    k = 100
    corridor = load_dataset("corridor", data_root=data_root())
    nordland = load_dataset("nordland64", data_root=data_root())
    nc = sizes.p5_images or corridor.num_queries
    c_q, c_db = corridor.queries[:nc], corridor.database[:nc]
    c_pos = [p[p < nc] for p in corridor.positives[:nc]]
    nordland = subsample_dataset(nordland, sizes.p5_nordland_step)
    model = load_model(weights=weights, config={"resize": None, "scales": "1"}, device=device)
    t0 = time.perf_counter()
    kept = ensure_vocabulary(model, c_db, conf=ClusterConfig(), keep_levels=True, progress=False)
    described = {
        "corridor_db": describe_images(model, c_db, ["BR"], encoded=kept, progress=False)["BR"],
        "corridor_q": describe_images(model, c_q, ["BR"], progress=False)["BR"],
    }
    with torch.inference_mode():
        for name, ds_paths in (("nordland_db", nordland.database), ("nordland_q", nordland.queries)):
            described[name] = model.describe_many(ds_paths, ["BR"], batch_size=sizes.batch_size * 2, progress=False,
                                                  resize=sizes.p5_nordland_resize)["BR"]
    describe_s = time.perf_counter() - t0
    real_db = np.concatenate([described["corridor_db"], described["nordland_db"]])
    queries_raw = np.concatenate([described["corridor_q"], described["nordland_q"]])
    sets = {"corridor": (slice(0, nc), c_pos), "nordland": (slice(nc, len(queries_raw)), [p + nc for p in nordland.positives])}
    pca = PCAWhitening.fit(real_db, min(sizes.p5_pca, len(real_db) - 1), whiten=sizes.p5_whiten)
    with torch.inference_mode():
        db_p, q_p = (pca(torch.from_numpy(x)).numpy() for x in (real_db, queries_raw))
    dim = db_p.shape[1]
    full_db = np.empty((len(db_p) + sizes.p5_distractors, dim), dtype=np.float32)
    full_db[: len(db_p)] = db_p
    full_db[len(db_p):] = gaussian_like(db_p, sizes.p5_distractors, seed=0)

    def score(idx: np.ndarray) -> dict[str, float]:
        return {name: 100 * recall_at_n(idx[sl], pos, ns=(1,))["1"] for name, (sl, pos) in sets.items()}

    # exact: the library's streamed search and a faiss flat index; the faster is the baseline
    cpu = torch.device("cpu")
    _, exact_idx, _ = search_with_info(full_db, q_p, k, index="flat")
    flat_index = faiss.IndexFlatIP(dim)
    flat_index.add(full_db)
    exact_times = time_side_by_side(
        {"streamed": lambda: search_with_info(full_db, q_p, k, index="flat"),
         "faiss_flat": lambda index=flat_index: index.search(q_p, k)},
        max(1, min(2, sizes.repeats)), cpu, warmup=False,
    )
    del flat_index
    streamed_s, flat_s = min(exact_times["streamed"]), min(exact_times["faiss_flat"])
    exact_qps = len(q_p) / min(streamed_s, flat_s)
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
        "exact": {"qps": exact_qps, "streamed_s": streamed_s, "faiss_flat_s": flat_s, "r1": exact_r1,
                  "bytes_per_vector": 4 * dim},
        "compressed": compressed,
    }
    return [
        entry("P5-qps", f"{best['factory'].split(',Refine')[0]}+refine / exact queries per second",
              best["speedup"], "x", **common),
        entry("P5-recall", "R@1 loss (exact - compressed), worse of Corridor / Nordland queries, points",
              max(best["r1_loss"].values()), "pt", **common),
    ]


# ------------------------------------------------------------------------------------------
# P6: feature-cache refresh
# ------------------------------------------------------------------------------------------
def cache_refresh_function(model, paths: list[Path], batch_size: int) -> tuple[Callable[[], object], str]:
    """The training feature-cache refresh if the training code has one, else ``describe_images``."""
    try:
        from mrnetvlad.training.feature_cache import TrainEncoder, refresh_descriptors
    except ImportError:  # the training code is not there: the cache path is describe_images
        pass
    else:
        enc = TrainEncoder(model, paths)
        return (lambda: refresh_descriptors(enc, batch_size=batch_size, progress=False),
                "mrnetvlad.training.feature_cache.refresh_descriptors")
    from mrnetvlad.pipelines.common import describe_images

    return (lambda: describe_images(model, paths, ["BR+MLR"], batch_size=batch_size, progress=False),
            "mrnetvlad.pipelines.common.describe_images (no training feature cache yet)")


def bench_p6(sizes: Sizes, device: torch.device, autocast: Callable) -> list[dict]:
    """P6: cache refresh (decode + multi-res encode + aggregate) / bare multi-res encoding."""
    q, db = corridor_paths()
    paths = (db + q)[: sizes.p6_images]
    model = timing_model(sizes.p6_resize, device)
    batch = load_batch(paths, sizes.p6_resize).to(device)
    bs = sizes.batch_size * 2
    refresh, what = cache_refresh_function(model, paths, bs)

    def bare() -> None:
        with torch.inference_mode(), autocast():
            for s in range(0, len(batch), bs):
                model.encode_levels(batch[s : s + bs])

    def cached() -> None:
        with autocast():
            refresh()

    # the two sides differ by a few per cent and each run varies by ~7% on a shared 2-core
    # machine: more repeats than elsewhere, so both minima are reached
    times = time_side_by_side({"refresh": cached, "bare": bare}, sizes.repeats + sizes.p6_extra_repeats, device)
    r = ratio(times, "refresh", "bare")
    return [entry("P6", "feature-cache refresh / bare multi-res extraction", r["min_ratio"], "x", path=what,
                  images=len(paths), resize="{}x{}".format(*sizes.p6_resize), **r)]


# ------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------
def format_table(results: list[dict]) -> str:
    """A Markdown table of the results."""
    lines = ["| id | measure | measured | target | pass |", "|---|---|---|---|---|"]
    for r in results:
        val = f"{r['measured']:.3g}" if abs(r["measured"]) >= 1e-3 or r["measured"] == 0 else f"{r['measured']:.2e}"
        lines.append(f"| {r['id']} | {r['measure']} | {val} {r['unit']} | {r['target']} | "
                     f"{'yes' if r['pass'] else 'NO'} |")
    return "\n".join(lines)


@contextmanager
def _quiet() -> Iterator[None]:
    import logging

    level = logging.getLogger("mrnetvlad").level
    logging.getLogger("mrnetvlad").setLevel(logging.WARNING)
    try:
        yield
    finally:
        logging.getLogger("mrnetvlad").setLevel(level)


def run(sizes: Sizes, device: torch.device, bf16: bool = False, only: list[str] | None = None,
        weights: str = "auto") -> dict:
    """Run the suite (or the ``only`` targets: P1..P6) and return the JSON document."""

    def autocast():
        return torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else nullcontext()

    start = time.perf_counter()
    results: list[dict] = []
    durations: dict[str, float] = {}
    benches: dict[str, Callable[[], list[dict]]] = {
        "P1": lambda: bench_p1(sizes, device),
        "P2": lambda: bench_p2(sizes, device, autocast),
        "P3": lambda: bench_p3(sizes, device, autocast),
        "P4": lambda: bench_p4(sizes),
        "P5": lambda: bench_p5(sizes, device, weights),
        "P6": lambda: bench_p6(sizes, device, autocast),
    }
    with _quiet():
        for name, fn in benches.items():
            if only and name not in only:
                continue
            t0 = time.perf_counter()
            got = fn()
            durations[name] = time.perf_counter() - t0
            results.extend(got)
            print(f"[bench] {name} done in {durations[name]:.1f} s", file=sys.stderr, flush=True)
    return {
        "mode": sizes.mode,
        "reduced_sizes": sizes.mode != "full",
        "bf16": bf16,
        "machine": machine_info(device),
        "sizes": asdict(sizes),
        "results": results,
        "durations_s": durations,
        "elapsed_s": time.perf_counter() - start,
    }


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(prog="python -m mrnetvlad.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller sizes (<= 3 min on 2 cores); says so")
    parser.add_argument("--smoke", action="store_true", help="smallest sizes (CI smoke test; figures meaningless)")
    parser.add_argument("--json", type=Path, help="write the results JSON here")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast for the encoder timings")
    parser.add_argument("--only", default=None, help="comma-separated subset, e.g. P1,P2")
    parser.add_argument("--repeats", type=int, default=None, help="override the number of timed repeats")
    parser.add_argument("--weights", default="auto", help="encoder weights for P5 (auto or random)")
    parser.add_argument("--p5-whiten", action="store_true", help="P5 on PCA-whitened descriptors (default: plain PCA)")
    parser.add_argument("--p5-index", action="append", default=None, metavar="NAME[@KEY=VALUE;...]",
                        help="P5 index to time against exact search, repeatable; the first is scored "
                        "(default: ivfpq-refine, then ivfpq), e.g. 'ivfpq-refine@nprobe=48;refine=SQ8'")
    parser.add_argument("--p4-child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.p4_child:
        n_db, n_q, dim = (int(v) for v in args.p4_child.split(","))
        print(json.dumps(p4_child(n_db, n_q, dim)))
        return 0
    sizes = SIZES["smoke" if args.smoke else "quick" if args.quick else "full"]
    global WARMUP
    WARMUP = not args.smoke
    if args.repeats:
        sizes.repeats = args.repeats
    sizes.p5_whiten = args.p5_whiten
    if args.p5_index:
        from mrnetvlad.retrieval.search import parse_index_spec

        for spec in args.p5_index:
            parse_index_spec(spec)  # a malformed spec fails here, before any work
        sizes.p5_indices = args.p5_index
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    only = [s.strip().upper() for s in args.only.split(",")] if args.only else None
    doc = run(sizes, device, bf16=args.bf16, only=only, weights=args.weights)
    if doc["reduced_sizes"]:
        print(f"NOTE: {sizes.mode} mode uses reduced sizes (see 'sizes' in the JSON); targets are for the full run.")
    print(format_table(doc["results"]))
    print(f"machine: {doc['machine']['cpu']}, {doc['machine']['cores']} cores, torch {doc['machine']['torch']}, "
          f"device {doc['machine']['device']}; elapsed {doc['elapsed_s']:.0f} s")
    if args.json:
        from mrnetvlad.io import write_json

        write_json(args.json, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
