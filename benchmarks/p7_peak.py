"""P7: the encoder against the machine itself: VGG-16 to conv5_3 throughput (FLOP/s) as a
fraction of the GEMM peak measured in the same run, in fp32 (>= 0.5) and bf16 (>= 0.4).

The peak is the best of square matrix products of a few sizes (MKL/oneDNN, all threads); the
encoder's FLOPs are counted from its layers (2 x 9 x C_in x C_out x H x W per 3x3 conv). Both
sides are timed interleaved, so load on a shared machine hits both.
"""

from __future__ import annotations

import torch

from benchmarks.p2_multires import vgg_flops
from benchmarks.timing import (
    Context,
    Sizes,
    bf16_left_out,
    bf16_speed_not_applicable,
    entry,
    time_side_by_side,
)
from mrnetvlad.models.backbones.vgg16 import VGG16
from mrnetvlad.models.precision import encoder_precision

ID = "P7"
TARGETS = {"P7-fp32": (">=", 0.5), "P7-bf16": (">=", 0.4)}
MEASURE = "{p} VGG-16 encoder FLOP/s / {p} GEMM peak (same run)"


def run(sizes: Sizes, ctx: Context) -> list[dict]:
    """P7 in fp32 and bf16."""
    torch.manual_seed(0)
    device = ctx.device
    encoder = VGG16().eval().to(device)
    (w, h), batch = sizes.p7_image, sizes.p7_batch
    x = torch.rand(batch, 3, h, w, device=device).contiguous(memory_format=torch.channels_last)
    enc_flops = batch * vgg_flops(h, w)
    out = []
    left_out = bf16_left_out(sizes, ctx)
    for precision, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        if precision == "bf16" and left_out:
            out.append(entry("P7-bf16", TARGETS["P7-bf16"], MEASURE.format(p="bf16"), None, not_applicable=left_out))
            continue
        mats = {n: (torch.randn(n, n, device=device, dtype=dtype), torch.randn(n, n, device=device, dtype=dtype))
                for n in sizes.p7_gemm}

        def encode(precision: str = precision) -> None:
            with torch.inference_mode(), encoder_precision(precision, device):
                encoder(x)

        fns = {"encoder": encode, **{f"gemm{n}": (lambda a=a, b=b: a @ b) for n, (a, b) in mats.items()}}
        times = time_side_by_side(fns, sizes.repeats, device, warmup=ctx.warmup)
        gemm = {n: 2 * n**3 / min(times[f"gemm{n}"]) for n in sizes.p7_gemm}
        peak = max(gemm.values())
        achieved = enc_flops / min(times["encoder"])
        out.append(entry(f"P7-{precision}", TARGETS[f"P7-{precision}"],
                         MEASURE.format(p=precision), achieved / peak, "",
                         encoder_gflops=round(achieved / 1e9, 1), gemm_peak_gflops=round(peak / 1e9, 1),
                         gemm_gflops={str(n): round(g / 1e9, 1) for n, g in gemm.items()},
                         image=f"{w}x{h}", batch=batch,
                         not_applicable=bf16_speed_not_applicable(device) if precision == "bf16" else None))
    return out
