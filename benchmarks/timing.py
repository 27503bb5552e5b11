"""What every target shares: sizes, interleaved timing, result entries, the table, the JSON.

Every figure is a ratio of two things timed *interleaved in one run* (each repeat runs the
candidate and its reference, the order alternating), and the ratio of the minima counts: on a
shared machine noise only ever adds time. The median ratio is recorded beside it.
"""

from __future__ import annotations

import logging
import os
import platform
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import torch

from mrnetvlad.io import write_json
from mrnetvlad.models.precision import native_bf16

Target = tuple[str, float]  # (">=" or "<=", value)


@dataclass
class Sizes:
    """Problem sizes of one benchmark mode (``full``, ``quick`` or ``smoke``)."""

    mode: str
    repeats: int = 5
    p1_batch: int = 4
    p1_image: tuple[int, int] = (640, 480)  # (W, H) whose L=10 pyramid gives the positions
    p2_sizes: list[tuple[int, int]] = field(default_factory=lambda: [(640, 480), (320, 240)])
    # images per batch at each size: 4 at 640x480 (8 doubled P2's 210 s), 8 at 320x240 (with 4
    # the small levels' share rose: 1.65-1.66 against 1.54 with 8)
    p2_images: list[int] = field(default_factory=lambda: [4, 8])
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
    # the first is P5's; others (e.g. plain "ivfpq", whose build alone took 95 s) only when asked
    p5_indices: list[str] = field(default_factory=lambda: ["ivfpq-refine"])
    p5_query_repeat: int = 5  # the queries are tiled to time the compressed search stably
    p6_images: int = 8  # 16 took 127 s of the suite's 15 min
    p6_extra_repeats: int = 2
    p6_resize: tuple[int, int] = (320, 240)
    p7_image: tuple[int, int] = (640, 480)
    p7_batch: int = 4
    p7_gemm: list[int] = field(default_factory=lambda: [1024, 2048, 4096])
    p8_nordland_step: int = 16  # Nordland64 every n-th frame (224 + 224) for the precision recall checks
    p8_corridor_images: int = 0  # Corridor queries / refs for them (0: all 111)
    p8_corridor_resize: tuple[int, int] = (320, 240)
    p8_nordland_resize: tuple[int, int] = (320, 160)
    p8_scales: str = "1-10"
    p9_calibration: int = 64  # int8 calibration images (database images)
    batch_size: int = 4


SIZES = {
    "full": Sizes("full"),
    "quick": Sizes(
        "quick", repeats=3, p2_sizes=[(640, 480), (320, 240)], p2_images=[4, 4], p3_images=8, p4_database=20_000,
        p4_queries=2_000, p5_nordland_step=8, p5_distractors=50_000, p5_pca=512, p5_indices=["ivfpq-refine"],
        p5_query_repeat=10, p6_images=8, p6_extra_repeats=2, p7_gemm=[2048], p8_nordland_step=48,
    ),
    "smoke": Sizes(
        "smoke", repeats=1, p1_batch=1, p1_image=(320, 240), p2_sizes=[(160, 160)], p2_images=[1], p3_images=2,
        p3_resize=(64, 64), p4_database=2_000, p4_queries=200, p4_dim=256, p5_images=16, p5_nordland_step=600,
        p5_nordland_resize=(64, 32), p5_distractors=2_000, p5_pca=8, p5_query_repeat=2, p6_images=2,
        p6_extra_repeats=0, p6_resize=(160, 160), p7_image=(160, 128), p7_batch=1, p7_gemm=[256],
        p8_nordland_step=300, p8_corridor_images=8, p8_corridor_resize=(64, 48), p8_nordland_resize=(64, 32),
        p8_scales="1", p9_calibration=4, batch_size=2,
    ),
}


@dataclass(frozen=True)
class Context:
    """How the targets run: the device, bf16 autocast, P5's weights, the untimed warm-up call."""

    device: torch.device
    bf16: bool = False
    weights: str = "auto"
    warmup: bool = True  # one untimed call of each timed function first (off in smoke mode)

    def autocast(self) -> AbstractContextManager:
        """bf16 autocast on the device when asked, else nothing."""
        return torch.autocast(self.device.type, dtype=torch.bfloat16) if self.bf16 else nullcontext()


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
        "native_bf16": native_bf16(device),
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
                      warmup: bool = True) -> dict[str, list[float]]:
    """Wall times of each function, interleaved ``repeats`` times (after one warm-up call each).

    The order alternates between repeats (A B, B A, ...) so that neither function always runs
    right after the other (warm caches, a neighbour's burst) on a shared machine.
    """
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


def entry(tid: str, target: Target, measure: str, measured: float | None, unit: str = "",
          not_applicable: str | None = None, note: str | None = None, **details) -> dict:
    """One JSON result: measured figure, target, pass/fail and details. ``not_applicable``: why
    the target does not hold on this machine (``pass`` is then None); ``measured`` None: it was
    not run here (``not_applicable`` then says why); ``note``: one line the table prints below."""
    if measured is None and not not_applicable:
        raise ValueError(f"{tid}: a result not measured needs the reason (not_applicable)")
    op, value = target
    ok = measured is not None and (measured >= value if op == ">=" else measured <= value)
    out = {"id": tid, "measure": measure, "measured": None if measured is None else float(measured), "unit": unit,
           "target": f"{op} {value:g}", "target_value": value, "pass": None if not_applicable else bool(ok),
           "details": details}
    if not_applicable:
        out["not_applicable"] = not_applicable
    if note:
        out["note"] = note
    return out


def bf16_left_out(sizes: Sizes, ctx: Context) -> str | None:
    """Why bf16 is not run at all: emulated (no native bf16) at full or quick sizes, where it
    would take hours (an AVX2 CPU: 16.6 s for VGG-16 on 4 images at 320x240 against 2.35 s in
    fp32, and the bf16 GEMMs slower still); ``--smoke`` runs its code paths, ``--bf16`` asks for it."""
    why = bf16_speed_not_applicable(ctx.device)
    if why is None or sizes.mode == "smoke" or ctx.bf16:
        return None
    return f"{why}; not run at {sizes.mode} sizes (--smoke runs its code)"


def bf16_speed_not_applicable(device: torch.device) -> str | None:
    """Why a target on bf16 *speed* (P3-bf16, P7-bf16, P8) does not hold on ``device``: None
    where bf16 is native; elsewhere bf16 is emulated (an AVX2 CPU: ~7x slower than fp32)."""
    if native_bf16(device):
        return None
    return f"no native bf16 on this {device.type} (AMX-BF16, AVX512-BF16 or a bf16 GPU): bf16 runs emulated"


def format_table(results: list[dict]) -> str:
    """A Markdown table of the results."""
    lines = ["| id | measure | measured | target | pass |", "|---|---|---|---|---|"]
    for r in results:
        m = r["measured"]
        val = "-" if m is None else f"{m:.3g}" if abs(m) >= 1e-3 or m == 0 else f"{m:.2e}"
        verdict = "n/a" if r["pass"] is None else "yes" if r["pass"] else "NO"
        lines.append(f"| {r['id']} | {r['measure']} | {val} {r['unit']} | {r['target']} | {verdict} |")
    lines += sorted({f"n/a: {r['not_applicable']}" for r in results if r.get("not_applicable")})
    lines += [f"{r['id']}: {r['note']}" for r in results if r.get("note")]
    return "\n".join(lines)


def write_results(path: Path, doc: dict) -> Path:
    """Write the suite's JSON document (atomically, like every JSON file of the project)."""
    return write_json(path, doc)


@contextmanager
def quiet() -> Iterator[None]:
    """The package's progress messages off (warnings stay) while the targets run."""
    logger = logging.getLogger("mrnetvlad")
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(level)
