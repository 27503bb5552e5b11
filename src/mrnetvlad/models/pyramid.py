"""The low-resolution image pyramid: the one implementation every stage uses.

Two modes, both working on the *normalised* image tensor (B, 3, H, W):

* ``stride`` — the paper's pyramid (eq. 1): level ``l`` keeps every l-th pixel,
  ``x[..., ::l, ::l]``, for a set of integer factors (``1-10`` is the paper's L=10).
* ``gaussian`` — the supplementary section's Gaussian pyramid: from the base, repeatedly blur
  with a 5x5, sigma=1 kernel and resize by 1/F (bilinear), F = 2 or sqrt(2), down to 1/8 of the
  base resolution.

Normalisation is an affine map per channel and both blur and subsampling are linear with weights
summing to one, so building the pyramid after normalising equals normalising each level.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from mrnetvlad.errors import MRNetVLADError

_GAUSSIAN_FACTORS = {"2": 2.0, "sqrt2": math.sqrt(2.0), "1.414": math.sqrt(2.0)}


@dataclass(frozen=True)
class PyramidSpec:
    """A parsed pyramid specification.

    Attributes:
        mode: ``"stride"`` or ``"gaussian"``.
        factors: stride mode: the integer subsampling factors, in the given order.
        gaussian_factor: gaussian mode: the per-level downscale factor F.
        lowest_scale: gaussian mode: the smallest level relative to the base (1/8).
    """

    mode: str
    factors: tuple[int, ...] = (1,)
    gaussian_factor: float = 2.0
    lowest_scale: float = 1.0 / 8.0

    @property
    def num_levels(self) -> int:
        if self.mode == "stride":
            return len(self.factors)
        return 1 + round(math.log(1.0 / self.lowest_scale) / math.log(self.gaussian_factor))

    def relative_scales(self) -> list[float]:
        """Each level's linear size relative to the base."""
        if self.mode == "stride":
            return [1.0 / f for f in self.factors]
        return [self.gaussian_factor**-i for i in range(self.num_levels)]

    def __str__(self) -> str:
        if self.mode == "stride":
            return ",".join(str(f) for f in self.factors)
        name = "sqrt2" if abs(self.gaussian_factor - math.sqrt(2)) < 1e-6 else f"{self.gaussian_factor:g}"
        return f"gaussian:{name}"


#: The base resolution alone (BR and BR+SPC describe it; the one level every image must fit).
BASE = PyramidSpec("stride", (1,))


def parse_scales(spec: str | int | list | tuple | PyramidSpec) -> PyramidSpec:
    """Parse a scale specification.

    Accepted forms: ``"1-10"`` (a range), ``"1,2,4"`` (a list), an int L (meaning 1..L), a list of
    ints, ``"gaussian:2"`` or ``"gaussian:sqrt2"``. Factors must be positive, distinct integers.

    Raises:
        MRNetVLADError: naming the field ``scales`` and what was expected.
    """
    if isinstance(spec, PyramidSpec):
        return spec
    expected = "expected e.g. '1-10', '1,2,4', 'gaussian:2' or 'gaussian:sqrt2'"
    if isinstance(spec, bool):
        raise MRNetVLADError(f"scales: got {spec!r}, {expected}")
    if isinstance(spec, int):
        if spec < 1:
            raise MRNetVLADError(f"scales: L must be >= 1, got {spec}")
        return PyramidSpec("stride", tuple(range(1, spec + 1)))
    if isinstance(spec, (list, tuple)):
        items = [str(s) for s in spec]
    else:
        text = str(spec).strip().lower()
        if text.startswith("gaussian"):
            _, _, fac = text.partition(":")
            fac = fac or "2"
            if fac not in _GAUSSIAN_FACTORS:
                raise MRNetVLADError(f"scales: unknown Gaussian factor {fac!r}, expected 2 or sqrt2")
            return PyramidSpec("gaussian", (1,), _GAUSSIAN_FACTORS[fac])
        m = re.fullmatch(r"(\d+)\s*-\s*(\d+)", text)
        if m:
            lo, hi = int(m.group(1)), int(m.group(2))
            if lo < 1 or hi < lo:
                raise MRNetVLADError(f"scales: bad range {text!r}, {expected}")
            return PyramidSpec("stride", tuple(range(lo, hi + 1)))
        items = [s for s in re.split(r"[,\s]+", text) if s]
    factors: list[int] = []
    for item in items:
        if not re.fullmatch(r"[+-]?\d+", item.strip()):
            raise MRNetVLADError(
                f"scales: {item!r} is not an integer subsampling factor, {expected}"
            )
        value = int(item)
        if value < 1:
            raise MRNetVLADError(f"scales: factors must be >= 1, got {value}")
        if value in factors:
            raise MRNetVLADError(f"scales: factor {value} appears twice")
        factors.append(value)
    if not factors:
        raise MRNetVLADError(f"scales: empty, {expected}")
    return PyramidSpec("stride", tuple(factors))


def level_size(height: int, width: int, spec: PyramidSpec, level: int) -> tuple[int, int]:
    """The (height, width) of pyramid level ``level`` for a base image of the given size."""
    if spec.mode == "stride":
        f = spec.factors[level]
        return -(-height // f), -(-width // f)
    s = spec.relative_scales()[level]
    return max(1, round(height * s)), max(1, round(width * s))


def check_image_size(height: int, width: int, spec: PyramidSpec, stride: int, source: str = "image") -> None:
    """Refuse an image whose coarsest pyramid level would give an empty feature map.

    ``stride``: the backbone's total downsampling (16 for VGG-16 conv5_3 and ResNet-50 layer3).
    """
    for level in range(spec.num_levels):
        h, w = level_size(height, width, spec, level)
        if h < stride or w < stride:
            if spec.mode == "stride":
                name = spec.factors[level]
                usable = largest_usable_factor(height, width, stride)
                hint = (f"the largest usable stride factor at this size is {usable}; use --resize to enlarge or "
                        "fewer --scales" if usable else "no level fits, even the base one; use --resize to enlarge")
            else:  # a Gaussian pyramid always goes down to its lowest scale: only the size can change
                name = f"1/{1 / spec.relative_scales()[level]:.3g}"
                need = math.ceil((stride - 0.5) / spec.relative_scales()[-1])
                hint = (f"{spec} goes down to {1 / spec.relative_scales()[-1]:.3g}x smaller, so it needs >= {need} px "
                        "per side; use --resize to enlarge or a stride pyramid (--scales 1-L)")
            raise MRNetVLADError(
                f"{source}: {width}x{height} is too small for pyramid level {name} (its feature map "
                f"would be empty: levels need >= {stride} px per side); {hint}"
            )


def largest_usable_factor(height: int, width: int, stride: int) -> int:
    """The largest stride factor l for which ceil(min(H, W) / l) >= ``stride`` (0 if none)."""
    short = min(height, width)
    if short < stride:
        return 0
    # ceil(short / l) >= s  <=>  short > (s - 1) * l  <=>  l <= (short - 1) // (s - 1)
    return (short - 1) // (stride - 1) if stride > 1 else short


def _gaussian_kernel(sigma: float = 1.0, size: int = 5) -> torch.Tensor:
    ax = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
    g = torch.exp(-(ax**2) / (2 * sigma**2))
    g = g / g.sum()
    return g


def gaussian_blur(x: torch.Tensor, sigma: float = 1.0, size: int = 5) -> torch.Tensor:
    """Separable 5x5 Gaussian blur (reflect padding) of a (B, C, H, W) tensor."""
    g = _gaussian_kernel(sigma, size).to(x)
    c = x.shape[1]
    pad = size // 2
    mode = "reflect" if min(x.shape[-2:]) > pad else "replicate"
    y = F.pad(x, (pad, pad, 0, 0), mode=mode)
    y = F.conv2d(y, g.view(1, 1, 1, size).expand(c, 1, 1, size), groups=c)
    y = F.pad(y, (0, 0, pad, pad), mode=mode)
    return F.conv2d(y, g.view(1, 1, size, 1).expand(c, 1, size, 1), groups=c)


def build_pyramid(x: torch.Tensor, spec: PyramidSpec) -> list[torch.Tensor]:
    """All levels of the pyramid of a normalised (B, 3, H, W) batch, in the spec's order.

    Stride levels are views (no copy); Gaussian levels are computed one from the previous.
    """
    if spec.mode == "stride":
        return [x if f == 1 else x[..., ::f, ::f] for f in spec.factors]
    levels = [x]
    h, w = x.shape[-2:]
    for i in range(1, spec.num_levels):
        size = level_size(h, w, spec, i)
        blurred = gaussian_blur(levels[-1])
        levels.append(F.interpolate(blurred, size=size, mode="bilinear", align_corners=False))
    return levels


def effective_sigmas(spec: PyramidSpec, sigma: float = 1.0) -> list[float | None]:
    """sigma_eff per level (supplementary eq.): None for the base, then F*sqrt(prev^2 + sigma^2)."""
    if spec.mode != "gaussian":
        return [None] * spec.num_levels
    out: list[float | None] = [None]
    prev = 0.0
    for _ in range(1, spec.num_levels):
        prev = spec.gaussian_factor * math.sqrt(prev**2 + sigma**2)
        out.append(prev)
    return out
