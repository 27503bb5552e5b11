"""The vectorised MR-NetVLAD layer against the naive per-centre loop oracle."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.config import ModelConfig
from mrnetvlad.models.netvlad import MultiResNetVLAD, spc_num_regions
from mrnetvlad.models.spc import SPC_REGION_RULES, spc_cells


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


# conv5 maps (rows, cols) of 640x480 and 320x240 images, and each side's cells per grid 1, 2, 4
SPC_CELLS = {
    ("cover", 30): [[(0, 30)], [(0, 15), (15, 30)], [(0, 8), (8, 15), (15, 23), (23, 30)]],
    ("cover", 40): [[(0, 40)], [(0, 20), (20, 40)], [(0, 10), (10, 20), (20, 30), (30, 40)]],
    ("cover", 15): [[(0, 15)], [(0, 8), (8, 15)], [(0, 4), (4, 8), (8, 12), (12, 15)]],
    ("cover", 20): [[(0, 20)], [(0, 10), (10, 20)], [(0, 5), (5, 10), (10, 15), (15, 20)]],
    # the authors' rule: int(size / g) per cell from 0; 640x480 drops rows 28-29 of the 4x4 grid,
    # 320x240 row 14 of the 2x2 grid (and rows 12-14 of the 4x4 grid)
    ("paper", 30): [[(0, 30)], [(0, 15), (15, 30)], [(0, 7), (7, 14), (14, 21), (21, 28)]],
    ("paper", 40): [[(0, 40)], [(0, 20), (20, 40)], [(0, 10), (10, 20), (20, 30), (30, 40)]],
    ("paper", 15): [[(0, 15)], [(0, 7), (7, 14)], [(0, 3), (3, 6), (6, 9), (9, 12)]],
    ("paper", 20): [[(0, 20)], [(0, 10), (10, 20)], [(0, 5), (5, 10), (10, 15), (15, 20)]],
}


@pytest.mark.parametrize("regions,size", sorted(SPC_CELLS))
def test_spc_cell_boundaries(regions, size):
    assert [spc_cells(size, g, regions) for g in (1, 2, 4)] == SPC_CELLS[(regions, size)]


@pytest.mark.parametrize("regions", ["cover", "paper"])
@pytest.mark.parametrize("hw", [(30, 40), (15, 20)])
def test_spc_regions_aggregate_exactly_their_cells(regions, hw):
    """Region r of grid g is the VLAD sum of the crop rows x cols of its cells (nothing else)."""
    layer = make_layer()
    feat = torch.randn(1, 16, *hw)
    sums = layer.spc_region_sums(feat, regions=regions)
    r = 0
    for i, g in enumerate((1, 2, 4)):
        for r0, r1 in SPC_CELLS[(regions, hw[0])][i]:
            for c0, c1 in SPC_CELLS[(regions, hw[1])][i]:
                crop = layer.residual_sums([feat[..., r0:r1, c0:c1]])
                assert torch.allclose(sums[:, r], crop, atol=1e-4), (g, r0, c0)
                r += 1
    assert r == sums.shape[1] == 21


def authors_spc_numpy(layer: MultiResNetVLAD, feat: np.ndarray, grids=(1, 2, 4)) -> np.ndarray:
    """The authors' SPC in NumPy: per grid g, blocks of int(H/g) x int(W/g) positions from 0
    (leftover rows/columns dropped); each block's VLAD intra-normalised; all concatenated, L2."""
    w = layer.conv.weight.detach().double().numpy()[:, :, 0, 0]  # (K, D)
    c = layer.centroids.detach().double().numpy()  # (K, D)
    x = feat.astype(np.float64)[0]  # (D, H, W)
    x = x / np.maximum(np.linalg.norm(x, axis=0, keepdims=True), 1e-12)
    _, h, wd = x.shape
    blocks = []
    for g in grids:
        bh, bw = h // g, wd // g
        for i in range(g):
            for j in range(g):
                part = x[:, i * bh : (i + 1) * bh, j * bw : (j + 1) * bw].reshape(x.shape[0], -1)  # (D, n)
                logits = w @ part
                a = np.exp(logits - logits.max(0))
                a /= a.sum(0)
                vlad = a @ part.T - a.sum(1)[:, None] * c  # (K, D)
                blocks.append(vlad / np.maximum(np.linalg.norm(vlad, axis=1, keepdims=True), 1e-12))
    out = np.concatenate(blocks).reshape(-1)
    return out / np.linalg.norm(out)


@pytest.mark.parametrize("hw", [(30, 40), (15, 20)])
def test_spc_paper_equals_the_authors_rule(hw):
    layer = make_layer()
    feat = torch.randn(1, 16, *hw)
    ours = layer.spc(feat, regions="paper")[0].detach().double().numpy()
    ref = authors_spc_numpy(layer, feat.numpy())
    assert np.abs(ours - ref).max() < 1e-5
    cover = layer.spc(feat)[0].detach().double().numpy()
    assert np.abs(cover - ref).max() > 1e-3  # the default keeps the rows "paper" drops


def test_spc_regions_setting():
    assert set(SPC_REGION_RULES) == {"cover", "paper"}
    for name in SPC_REGION_RULES:  # the model config accepts exactly the registered rules
        ModelConfig(spc_regions=name).validate()
    assert ModelConfig().spc_regions == "cover"
    with pytest.raises(MRNetVLADError, match="spc_regions"):
        ModelConfig(spc_regions="floor").validate()
    with pytest.raises(MRNetVLADError, match="spc_regions"):
        make_layer().spc(torch.randn(1, 16, 4, 4), regions="floor")


def test_model_passes_spc_regions():
    from mrnetvlad.models.model import MRNetVLAD

    torch.manual_seed(0)
    cover = MRNetVLAD({"num_clusters": 4, "scales": "1", "resize": [80, 48], "weights": "random"}).eval()
    paper = MRNetVLAD({"num_clusters": 4, "scales": "1", "resize": [80, 48], "weights": "random", "spc_regions": "paper"})
    cover.pool.initialised.fill_(True)  # random centres as test values: the two region rules are compared
    paper.load_state_dict(cover.state_dict())
    x = torch.rand(1, 3, 48, 80)  # a 3x5 conv5 map: "paper" drops row 2 of the 2x2 grid
    with torch.inference_mode():
        base = cover.encode_levels(x)[0]
        got = paper.eval()(x, "BR+SPC")
        assert torch.allclose(got, cover.pool.spc(base, regions="paper"), atol=1e-6)
        assert not torch.allclose(got, cover(x, "BR+SPC"), atol=1e-4)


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
