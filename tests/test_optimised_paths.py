"""Each optimised path computes the same thing as the simple path.

Tolerances (float32):
* MR-NetVLAD descriptors (unit vectors of length K*D): max abs difference <= 1e-5 against the
  per-centre loop of ``mrnetvlad.models.reference`` and against the original per-level conv1d
  formulation (reordered float sums only; typically ~1e-8).
* soft-assignment via a batched matrix product vs the 1x1 conv: max abs diff <= 1e-6.
* ``encode_levels`` with contiguous level copies vs the strided views: <= 1e-4 absolute on
  conv5_3 maps whose values are O(1-10) (the convolution algorithm may change with the layout).
* ``describe_batch`` of BR+MLR vs aggregating the simple per-level encoder outputs: <= 1e-5.
* the encoder with channels-last kernels vs the same kernels contiguous: <= 1e-4 (as above).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.models.netvlad import MultiResNetVLAD
from mrnetvlad.models.pyramid import build_pyramid
from mrnetvlad.models.reference import reference_mrnetvlad

DESC_TOL = 1e-5


def _pool_and_levels(bias: bool = False, batch: int = 2, k: int = 8, d: int = 32):
    gen = torch.Generator().manual_seed(0)
    pool = MultiResNetVLAD(k, d, bias=bias)
    with torch.no_grad():
        pool.conv.weight.copy_(torch.randn(k, d, 1, 1, generator=gen) * 5)
        pool.centroids.copy_(F.normalize(torch.randn(k, d, generator=gen), dim=1))
        if bias:
            pool.conv.bias.copy_(torch.randn(k, generator=gen))
    levels = [torch.randn(batch, d, h, w, generator=gen).clamp_min(0) for h, w in [(6, 8), (3, 4), (2, 2), (1, 1)]]
    return pool, levels


def _per_level_conv1d(pool: MultiResNetVLAD, levels: list[torch.Tensor]) -> torch.Tensor:
    """The original formulation: conv1d assignment and a full residual term per level."""
    total = None
    for feat in levels:
        x = F.normalize(feat.flatten(2), p=2, dim=1)
        a = torch.softmax(F.conv1d(x, pool.conv.weight.flatten(2), pool.conv.bias), dim=1)
        part = torch.bmm(a, x.transpose(1, 2)) - a.sum(-1).unsqueeze(-1) * pool.centroids.unsqueeze(0)
        total = part if total is None else total + part
    return pool.normalize(total)


def test_mrnetvlad_matches_reference() -> None:
    for bias in (False, True):
        pool, levels = _pool_and_levels(bias)
        got = pool(levels)
        want = reference_mrnetvlad(levels, pool.conv.weight.flatten(1), pool.conv.bias, pool.centroids)
        assert (got - want).abs().max().item() <= DESC_TOL
        assert (got - _per_level_conv1d(pool, levels)).abs().max().item() <= DESC_TOL


def test_soft_assign_matches_conv() -> None:
    pool, levels = _pool_and_levels(bias=True)
    x = F.normalize(levels[0].flatten(2), dim=1)
    want = torch.softmax(F.conv1d(x, pool.conv.weight.flatten(2), pool.conv.bias), dim=1)
    assert (pool.soft_assign(x) - want).abs().max().item() <= 1e-6


def test_gradients_match_original() -> None:
    pool, levels = _pool_and_levels()
    levels = [lv.requires_grad_(True) for lv in levels]
    g1 = torch.autograd.grad(pool(levels).square().sum(), levels + [pool.centroids])
    g2 = torch.autograd.grad(_per_level_conv1d(pool, levels).square().sum(), levels + [pool.centroids])
    for a, b in zip(g1, g2):
        assert torch.allclose(a, b, atol=1e-5)


def test_aggregate_assigned_is_residual_sum() -> None:
    pool, levels = _pool_and_levels()
    x = F.normalize(levels[0].flatten(2), dim=1)
    a = pool.soft_assign(x)
    want = torch.einsum("bkn,bknd->bkd", a, x.transpose(1, 2).unsqueeze(1) - pool.centroids.view(1, -1, 1, x.shape[1]))
    assert torch.allclose(pool.aggregate_assigned(a, x), want, atol=1e-5)


def _tiny_model() -> MRNetVLAD:
    torch.manual_seed(0)
    model = MRNetVLAD({"num_clusters": 4, "scales": "1-3", "resize": None}).eval()
    with torch.no_grad():
        model.pool.conv.weight.mul_(10)
    model.pool.initialised.fill_(True)  # its random centres as test values: the paths are compared, not recalls
    return model


def test_encode_levels_matches_simple_path() -> None:
    model = _tiny_model()
    images = torch.rand(2, 3, 50, 66)
    with torch.inference_mode():
        got = model.encode_levels(images)
        x = model.normalize_input(images)
        want = [model.encoder(lv) for lv in build_pyramid(x, model.pyramid)]
        assert len(got) == len(want)
        for g, w in zip(got, want):
            assert g.shape == w.shape
            assert (g - w).abs().max().item() <= 1e-4
        desc = model.describe_batch(images, ("BR+MLR", "BR"))
        assert (desc["BR+MLR"] - model.pool(want)).abs().max().item() <= DESC_TOL
        assert (desc["BR"] - model.pool(want[0])).abs().max().item() <= DESC_TOL


def test_describe_batch_matches_reference_on_the_pyramid() -> None:
    # the whole idea, unoptimised: pyramid -> encoder per level -> one vocabulary -> summed residuals
    model = _tiny_model()
    images = torch.rand(2, 3, 50, 66)
    with torch.inference_mode():
        levels = [model.encoder(lv) for lv in build_pyramid(model.normalize_input(images), model.pyramid)]
        pool = model.pool
        want = reference_mrnetvlad(levels, pool.conv.weight.flatten(1), pool.conv.bias, pool.centroids)
        got = model.describe_batch(images, ("BR+MLR",))["BR+MLR"]
    assert len(levels) == 3 and got.shape == want.shape == (2, pool.output_dim)
    assert (got - want).abs().max().item() <= DESC_TOL


def test_encoder_kernels_channels_last_same_values_and_outputs() -> None:
    import copy

    from mrnetvlad.models.backbones.vgg16 import VGG16

    enc = VGG16()
    gen = torch.Generator().manual_seed(0)
    state = {f"features.{k}": torch.randn(v.shape, generator=gen) * 0.05 for k, v in enc.features.state_dict().items()}
    enc.load_features_state_dict(state, "test")
    for key, value in enc.features.state_dict().items():
        if value.dim() == 4:  # the layout is kept through load_state_dict, the values are the given ones
            assert value.is_contiguous(memory_format=torch.channels_last) and not value.is_contiguous()
        assert torch.equal(value, state[f"features.{key}"])
    plain = copy.deepcopy(enc)
    for p in plain.parameters():
        p.data = p.data.contiguous()
    x = torch.rand(2, 3, 40, 56).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        assert (enc(x) - plain(x)).abs().max().item() <= 1e-4
