"""P1: the MR-NetVLAD aggregation against the per-centre loop and against the one-bmm floor.

K=64, D=512, batch 4, ReLU-like random conv5_3 maps with the shapes of a 640x480 L=10 pyramid
(1837 positions), a vocabulary-initialised layer. Four figures: speed-up over the loop
(``mrnetvlad.models.reference.reference_mrnetvlad``, >= 20x), the residual-sum step over one bmm
(<= 1.5x), peak tensor memory over the loop's (<= 1), max abs difference of the descriptors
(<= 1e-5).

Peak memory is counted in tensor bytes: a ``TorchDispatchMode`` sees every tensor an operator
returns, adds its storage's bytes the first time that storage is seen and subtracts them when
the last tensor on it is freed (``tracemalloc`` does not see torch's allocator).
"""

from __future__ import annotations

import weakref
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode

from benchmarks.timing import Context, Sizes, entry, ratio, time_side_by_side
from mrnetvlad.models.netvlad import MultiResNetVLAD
from mrnetvlad.models.pyramid import level_size, parse_scales
from mrnetvlad.models.reference import reference_assign, reference_mrnetvlad

ID = "P1"
TARGETS = {
    "P1-speedup": (">=", 20.0),
    "P1-floor": ("<=", 1.5),
    "P1-memory": ("<=", 1.0),
    "P1-diff": ("<=", 1e-5),
}


def pyramid_map_sizes(width: int, height: int, scales: str = "1-10") -> list[tuple[int, int]]:
    """conv5_3 (h, w) of each level of a stride pyramid of a ``width`` x ``height`` image."""
    spec = parse_scales(scales)
    out = []
    for i in range(spec.num_levels):
        h, w = level_size(height, width, spec, i)
        for _ in range(4):  # four 2x2 max-pools before conv5_3 (floor)
            h, w = h // 2, w // 2
        if h > 0 and w > 0:
            out.append((h, w))
    return out


def loop_reusing_buffer(levels: list[torch.Tensor], weight: torch.Tensor, bias: torch.Tensor | None,
                        centroids: torch.Tensor) -> torch.Tensor:
    """The reference's per-centre loop writing every residual into one buffer.

    The same loop and memory traffic as ``reference_mrnetvlad`` without the allocation (and page
    faults) of K fresh (B, N, D) tensors: the fastest the loop gets, the strictest reference.
    Its ``out=`` ops need autograd off (the benchmark times it under ``inference_mode``).
    """
    x, soft = reference_assign(levels, weight, bias)
    xt = x.transpose(1, 2)  # (B, N, D)
    vlad = x.new_empty(x.shape[0], centroids.shape[0], x.shape[1])  # (B, K, D)
    residual = torch.empty_like(xt)
    for k in range(centroids.shape[0]):
        torch.sub(xt, centroids[k], out=residual)
        residual.mul_(soft[:, k, :].unsqueeze(-1))
        torch.sum(residual, dim=1, out=vlad[:, k])
    vlad = F.normalize(vlad, p=2, dim=-1)
    return F.normalize(vlad.flatten(1), p=2, dim=1)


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


def make_inputs(sizes: Sizes, device: torch.device, seed: int = 0) -> tuple[MultiResNetVLAD, list[torch.Tensor]]:
    """A vocabulary-initialised MR-NetVLAD layer and ReLU-like conv5_3 levels."""
    gen = torch.Generator().manual_seed(seed)
    pool = MultiResNetVLAD(64, 512)
    shapes = pyramid_map_sizes(*sizes.p1_image)
    levels = [torch.randn(sizes.p1_batch, 512, h, w, generator=gen).clamp_min_(0) for h, w in shapes]
    sample = torch.cat([F.normalize(lv.flatten(2), dim=1) for lv in levels], 2).transpose(1, 2).reshape(-1, 512)
    pick = sample[torch.randperm(sample.shape[0], generator=gen)[:64]]
    pool.init_from_clusters(pick.numpy(), sample.numpy())
    pool = pool.to(device).eval()
    return pool, [lv.to(device) for lv in levels]


def run(sizes: Sizes, ctx: Context) -> list[dict]:
    """P1: optimised aggregation vs the per-centre loop, vs the bmm floor; memory; accuracy."""
    device = ctx.device
    pool, levels = make_inputs(sizes, device)
    n = sum(lv.shape[-1] * lv.shape[-2] for lv in levels)
    weight = pool.conv.weight.flatten(1)
    bias = pool.conv.bias
    with torch.inference_mode():
        x = torch.cat([F.normalize(lv.flatten(2), p=2, dim=1) for lv in levels], dim=2)
        a = pool.soft_assign(x)
        xt = x.transpose(1, 2).contiguous()
        c = pool.centroids

        def optimised() -> torch.Tensor:
            return pool(levels)

        def oracle() -> torch.Tensor:
            return reference_mrnetvlad(levels, weight, bias, c)

        def oracle_buffered() -> torch.Tensor:
            return loop_reusing_buffer(levels, weight, bias, c)

        def floor() -> torch.Tensor:  # the one matrix product the aggregation cannot avoid
            return torch.bmm(a, xt)

        def aggregate_step() -> torch.Tensor:  # the optimised path's residual sum, assignment given
            return pool.aggregate_assigned(a, x)

        def assign_floor() -> torch.Tensor:  # floor of the whole layer: assignment + aggregation
            return torch.bmm(a, xt), torch.einsum("kd,bdn->bkn", weight, x)

        times = time_side_by_side(
            {"optimised": optimised, "floor": floor, "aggregate": aggregate_step, "layer_floor": assign_floor},
            max(5, 12 * sizes.repeats), device, warmup=ctx.warmup,  # ms-long calls: many repeats, ~1 s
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
        entry("P1-speedup", TARGETS["P1-speedup"], "loop oracle time / optimised MR-NetVLAD forward",
              speed["min_ratio"], "x", **speed,
              vs_loop_reusing_buffer={**strict, "max_abs_diff_to_oracle": buffered_diff}, **common),
        entry("P1-floor", TARGETS["P1-floor"], "optimised residual-sum step / one bmm (B,K,N)x(B,N,D)",
              fl["min_ratio"], "x", **fl, whole_layer_vs_two_products=whole, **common),
        entry("P1-memory", TARGETS["P1-memory"], "peak tensor bytes optimised / loop oracle", mem_opt / mem_loop,
              "x", optimised_bytes=mem_opt, loop_bytes=mem_loop, method="TorchDispatchMode storage bytes",
              **common),
        entry("P1-diff", TARGETS["P1-diff"], "max abs diff, normalised descriptors, optimised vs loop", diff, "",
              **common),
    ]
