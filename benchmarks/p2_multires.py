"""P2: BR+MLR (L=10) / BR extraction time on the same real images, upsampled (<= 1.65).

``describe_batch`` on one batch of Corridor queries at each size; the FLOP floor of the
pyramid (VGG-16 multiply-adds of every level over the base level's) is recorded beside it.
"""

from __future__ import annotations

import torch

from benchmarks.inputs import corridor_paths, load_batch, timing_model
from benchmarks.timing import Context, Sizes, entry, ratio, time_side_by_side
from mrnetvlad.models.backbones.vgg16 import VGG16_LAYOUT
from mrnetvlad.models.pyramid import level_size, parse_scales

ID = "P2"
TARGETS = {"P2": ("<=", 1.65)}


def vgg_flops(height: int, width: int) -> float:
    """Multiply-adds x2 of VGG-16 to conv5_3 on one ``height`` x ``width`` image."""
    h, w, c, total = height, width, 3, 0.0
    for item in VGG16_LAYOUT:
        if item == "M":
            h, w = h // 2, w // 2
        else:
            total += 2.0 * h * w * c * item * 9
            c = item
    return total


def run(sizes: Sizes, ctx: Context) -> list[dict]:
    """P2: BR+MLR / BR extraction time (describe_batch) on the same upsampled real images."""
    device = ctx.device
    q, _ = corridor_paths()
    out = []
    spec = parse_scales("1-10")
    largest = max(w * h for w, h in sizes.p2_sizes)
    for (w, h), images in zip(sizes.p2_sizes, sizes.p2_images, strict=True):
        model = timing_model((w, h), device)
        batch = load_batch(q[:images], (w, h)).to(device)
        # a smaller size gets more repeats (up to 2x, ~ its share of the pixels): each size is
        # then timed over a similar stretch of wall time, so one slow phase of a shared
        # machine weighs on it no more than on the largest size
        repeats = sizes.repeats * min(2, max(1, round(largest / (w * h))))
        with torch.inference_mode(), ctx.autocast():
            times = time_side_by_side(
                {"mlr": lambda m=model, b=batch: m.describe_batch(b, ("BR+MLR",)),
                 "br": lambda m=model, b=batch: m.describe_batch(b, ("BR",))},
                repeats, device, warmup=ctx.warmup,
            )
        flops = [vgg_flops(*level_size(h, w, spec, i)) for i in range(spec.num_levels)]
        r = ratio(times, "mlr", "br")
        out.append(entry("P2", TARGETS["P2"], f"BR+MLR(L=10) / BR extraction time at {w}x{h}", r["min_ratio"], "x",
                         size=f"{w}x{h}", images=images, repeats=repeats,
                         flop_floor=sum(flops) / flops[0], **r))
    return out
