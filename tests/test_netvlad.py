"""The vectorised MR-NetVLAD layer against the naive per-centre loop oracle."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mrnetvlad.models.netvlad import MultiResNetVLAD, spc_num_regions


def loop_oracle(layer: MultiResNetVLAD, levels: list[torch.Tensor]) -> torch.Tensor:
    """Eq. 5-6 written naively: per centre, per level, sum of weighted residuals."""
    k, d = layer.num_clusters, layer.dim
    b = levels[0].shape[0]
    vlad = torch.zeros(b, k, d, dtype=torch.float64)
    for feat in levels:
        x = F.normalize(feat.double().flatten(2), dim=1)  # (B, D, N)
        w = layer.conv.weight.double().flatten(1)  # (K, D)
        logits = torch.einsum("kd,bdn->bkn", w, x)
        if layer.conv.bias is not None:
            logits = logits + layer.conv.bias.double()[None, :, None]
        a = torch.softmax(logits, dim=1)
        for c in range(k):
            resid = x - layer.centroids.double()[c][None, :, None]
            vlad[:, c] += (resid * a[:, c : c + 1]).sum(-1)
    vlad = F.normalize(vlad, dim=2)
    return F.normalize(vlad.flatten(1), dim=1)


def make_layer(k=8, d=16, bias=False):
    layer = MultiResNetVLAD(k, d, bias=bias)
    with torch.no_grad():
        layer.conv.weight.normal_()
        if bias:
            layer.conv.bias.normal_()
        layer.centroids.normal_()
    return layer


@pytest.mark.parametrize(
    "shapes",
    [
        [(2, 7, 5)],
        [(3, 6, 6), (3, 3, 3), (3, 2, 2), (3, 1, 2)],
        [(1, 15, 20), (1, 8, 10), (1, 5, 7), (1, 4, 5), (1, 3, 4), (1, 3, 4), (1, 2, 3), (1, 2, 3), (1, 2, 2), (1, 2, 2)],
    ],
)
@pytest.mark.parametrize("bias", [False, True])
def test_vectorised_equals_loop_oracle(shapes, bias):
    layer = make_layer(k=8, d=16, bias=bias)
    levels = [torch.randn(b, 16, h, w) for b, h, w in shapes]
    fast = layer(levels).double()
    slow = loop_oracle(layer, levels)
    assert fast.shape == (shapes[0][0], 8 * 16)
    assert torch.allclose(fast, slow, atol=1e-5), (fast - slow).abs().max()


def test_real_sizes_k64_d512():
    layer = make_layer(k=64, d=512)
    levels = [torch.randn(2, 512, 15, 20), torch.randn(2, 512, 7, 10), torch.randn(2, 512, 1, 2)]
    assert (layer(levels).double() - loop_oracle(layer, levels)).abs().max() < 1e-5


@pytest.mark.parametrize("num_levels", [1, 2, 3, 6, 10])
def test_output_size_is_kd_for_every_l(num_levels):
    layer = make_layer(k=8, d=16)
    levels = [torch.randn(2, 16, max(1, 10 // (i + 1)), max(1, 12 // (i + 1))) for i in range(num_levels)]
    out = layer(levels)
    assert out.shape == (2, 8 * 16)
    assert torch.allclose(out.norm(dim=1), torch.ones(2), atol=1e-5)


def test_invariant_to_level_order():
    layer = make_layer()
    levels = [torch.randn(2, 16, 6, 8), torch.randn(2, 16, 3, 4), torch.randn(2, 16, 2, 2)]
    a = layer(levels)
    b = layer(levels[::-1])
    c = layer([levels[1], levels[0], levels[2]])
    assert torch.allclose(a, b, atol=1e-6) and torch.allclose(a, c, atol=1e-6)


def test_multires_differs_from_single_level():
    layer = make_layer()
    levels = [torch.randn(1, 16, 6, 8), torch.randn(1, 16, 3, 4)]
    assert not torch.allclose(layer(levels), layer(levels[:1]), atol=1e-4)


@pytest.mark.parametrize("hw", [(15, 20), (8, 8), (7, 5), (4, 4), (3, 5)])
def test_spc_region_sums_add_up_to_whole_image(hw):
    layer = make_layer()
    feat = torch.randn(2, 16, *hw)
    regions = layer.spc_region_sums(feat)  # (B, 21, K, D)
    assert regions.shape == (2, spc_num_regions(), 8, 16) and spc_num_regions() == 21
    whole = layer.residual_sums([feat])
    assert torch.allclose(regions[:, 0], whole, atol=1e-5)
    assert torch.allclose(regions[:, 1:5].sum(1), whole, atol=1e-5)
    assert torch.allclose(regions[:, 5:21].sum(1), whole, atol=1e-5)


def test_spc_regions_match_cropped_maps():
    """Each 2x2 region's sum equals the VLAD sum of that crop of the map."""
    layer = make_layer()
    feat = torch.randn(1, 16, 6, 8)
    regions = layer.spc_region_sums(feat)
    top_left = layer.residual_sums([feat[..., :3, :4]])
    bottom_right = layer.residual_sums([feat[..., 3:, 4:]])
    assert torch.allclose(regions[:, 1], top_left, atol=1e-5)
    assert torch.allclose(regions[:, 4], bottom_right, atol=1e-5)


def test_spc_descriptor_normalised():
    layer = make_layer()
    out = layer.spc(torch.randn(3, 16, 6, 8))
    assert out.shape == (3, 21 * 8 * 16)
    assert torch.allclose(out.norm(dim=1), torch.ones(3), atol=1e-5)


def test_vladv1_init_alpha():
    layer = MultiResNetVLAD(4, 8)
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(500, 8)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    cents = rng.normal(size=(4, 8)).astype(np.float32)
    alpha = layer.init_from_clusters(cents, desc)
    unit = cents / np.linalg.norm(cents, axis=1, keepdims=True)
    dots = np.sort(desc @ unit.T, axis=1)[:, ::-1]
    expected = -np.log(0.01) / np.mean(dots[:, 0] - dots[:, 1])
    assert alpha == pytest.approx(expected, rel=1e-5)
    assert np.allclose(layer.conv.weight.detach().numpy()[:, :, 0, 0], alpha * unit, atol=1e-5)
    assert np.allclose(layer.centroids.detach().numpy(), cents)
    assert bool(layer.initialised)


def test_gradients_flow_through_aggregation():
    layer = make_layer()
    feat = torch.randn(2, 16, 4, 4, requires_grad=True)
    layer([feat, feat[..., ::2, ::2]]).sum().backward()
    assert feat.grad is not None and feat.grad.abs().sum() > 0
    assert layer.centroids.grad is not None and layer.conv.weight.grad is not None


def test_gradients_equal_the_loop_oracle_and_in_place_inference_path(monkeypatch):
    import mrnetvlad.models.netvlad as netvlad

    # two large levels (> 256 positions: separate blocks, accumulated) and two small ones; norm
    # blocks of 5 channels, not a divisor of 16, so the blocked sum of squares has a remainder
    monkeypatch.setattr(netvlad, "NORM_CHANNELS", 5)
    layer = make_layer(k=8, d=16, bias=True)
    shapes = [(20, 16), (18, 15), (3, 4), (2, 2)]
    levels = [torch.randn(2, 16, h, w, dtype=torch.float64) for h, w in shapes]
    layer = layer.double()
    probe = torch.randn(2, 8 * 16, dtype=torch.float64)

    def grads(fn):
        inputs = [lv.clone().requires_grad_(True) for lv in levels]
        layer.zero_grad()
        (fn(inputs) * probe).sum().backward()
        return [i.grad for i in inputs] + [layer.conv.weight.grad.clone(), layer.conv.bias.grad.clone(),
                                           layer.centroids.grad.clone()]

    for fast, slow in zip(grads(layer), grads(lambda lv: loop_oracle(layer, lv))):
        assert torch.allclose(fast, slow, atol=1e-9), (fast - slow).abs().max()
    # without a graph the logits and assignments are scaled in place: same values
    recorded = layer(levels)
    with torch.inference_mode():
        in_place = layer(levels)
    assert torch.allclose(in_place, recorded.detach(), atol=1e-12)
    assert torch.allclose(in_place, loop_oracle(layer, levels), atol=1e-12)


def test_unnormalised_input_path_and_level_grouping(monkeypatch):
    import mrnetvlad.models.netvlad as netvlad

    on = make_layer(k=8, d=16)
    off = MultiResNetVLAD(8, 16, normalize_input=False)
    off.load_state_dict(on.state_dict())
    levels = [torch.randn(2, 16, 20, 16), torch.randn(2, 16, 10, 8), torch.randn(2, 16, 3, 4), torch.randn(2, 16, 2, 2)]
    unit = [F.normalize(lv, dim=1) for lv in levels]
    # normalize_input=False skips only the per-position normalisation
    assert torch.allclose(off(unit), on(unit), atol=1e-6)
    assert not torch.allclose(off(levels), on(levels), atol=1e-3)
    # grouping the small levels into one block (320 > 256 positions stays alone) changes nothing
    grouped = on(levels)
    monkeypatch.setattr(netvlad, "SMALL_LEVEL_POSITIONS", 0)
    assert torch.allclose(on(levels), grouped, atol=1e-6)
    assert torch.allclose(grouped.double(), loop_oracle(on, levels), atol=1e-5)
