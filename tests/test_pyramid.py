"""The one pyramid implementation: stride and Gaussian modes, scale parsing, size checks."""

from __future__ import annotations

import math

import pytest
import torch

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.pyramid import (
    build_pyramid,
    check_image_size,
    effective_sigmas,
    largest_usable_factor,
    parse_scales,
)


@pytest.mark.parametrize(
    "spec,factors",
    [("1-10", tuple(range(1, 11))), ("1,2,4", (1, 2, 4)), ("1,2,4,6,8,10", (1, 2, 4, 6, 8, 10)), ("1,3,5", (1, 3, 5)), (3, (1, 2, 3)), ([1, 2], (1, 2))],
)
def test_parse_scales(spec, factors):
    s = parse_scales(spec)
    assert s.mode == "stride" and s.factors == factors and s.num_levels == len(factors)


@pytest.mark.parametrize("bad", ["0", "-1,2", "1,1", "1.5", "a", "", "3-1", 0])
def test_invalid_scales_are_refused(bad):
    with pytest.raises(MRNetVLADError, match="scales"):
        parse_scales(bad)


def test_stride_levels_are_every_lth_pixel():
    x = torch.arange(2 * 3 * 20 * 30, dtype=torch.float32).view(2, 3, 20, 30)
    levels = build_pyramid(x, parse_scales("1-10"))
    assert len(levels) == 10
    for lv, f in zip(levels, range(1, 11)):
        assert lv.shape[-2:] == (math.ceil(20 / f), math.ceil(30 / f))
        assert torch.equal(lv, x[..., ::f, ::f])
    assert levels[0].data_ptr() == x.data_ptr()  # views, not copies


@pytest.mark.parametrize("fac,levels", [("2", 4), ("sqrt2", 7)])
def test_gaussian_pyramid_down_to_one_eighth(fac, levels):
    spec = parse_scales(f"gaussian:{fac}")
    assert spec.num_levels == levels
    x = torch.rand(1, 3, 480, 640)
    out = build_pyramid(x, spec)
    assert out[-1].shape[-2:] == (60, 80)  # 1/8 of the base: a 5x4 conv5_3 map (paper)
    assert torch.equal(out[0], x)
    # blurring keeps a constant image constant
    const = torch.full((1, 3, 64, 64), 0.3)
    assert all(torch.allclose(lv, torch.full_like(lv, 0.3), atol=1e-6) for lv in build_pyramid(const, spec))


def test_effective_sigma_recursion():
    sig = effective_sigmas(parse_scales("gaussian:2"))
    assert sig[0] is None and sig[1] == pytest.approx(2.0) and sig[2] == pytest.approx(2 * math.sqrt(5))


def test_too_small_image_error_names_size_and_largest_factor():
    with pytest.raises(MRNetVLADError) as err:
        check_image_size(120, 160, parse_scales("1-10"), 16, source="image a.jpg")
    msg = str(err.value)
    assert "a.jpg" in msg and "160x120" in msg and "largest usable stride factor at this size is 7" in msg
    check_image_size(240, 320, parse_scales("1-10"), 16)  # fits
    assert largest_usable_factor(120, 160, 16) == 7 and largest_usable_factor(240, 320, 16) == 15
    assert largest_usable_factor(10, 10, 16) == 0


@pytest.mark.parametrize("spec,need", [("gaussian:2", 124), ("gaussian:sqrt2", 125)])
def test_too_small_for_a_gaussian_pyramid_says_the_size_it_needs(spec, need):
    """A Gaussian pyramid always goes down to 1/8: no stride factor to suggest, only a size."""
    with pytest.raises(MRNetVLADError) as err:
        check_image_size(need - 1, 200, parse_scales(spec), 16)
    assert f"needs >= {need} px per side" in str(err.value) and "stride factor" not in str(err.value)
    check_image_size(need, need, parse_scales(spec), 16)  # the size it names fits
