"""Patch descriptors: the vectorised windows equal the model's NetVLAD of each window taken one
by one; the chunked PCA path equals the PCA of the full descriptors; centres and bad settings."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.netvlad import MultiResNetVLAD
from mrnetvlad.models.patches import (
    PatchSpec,
    image_patches,
    patch_vlads,
    project_patches,
    window_centres,
    window_netvlad_loop,
)
from mrnetvlad.models.whitening import PCAWhitening


def _pool(k: int = 5, d: int = 8, seed: int = 0) -> MultiResNetVLAD:
    pool = MultiResNetVLAD(k, d)
    rng = np.random.default_rng(seed)
    feats = rng.standard_normal((200, d)).astype(np.float32)
    feats /= np.linalg.norm(feats, axis=1, keepdims=True)
    pool.init_from_clusters(feats[:k] * 0.8, feats)
    return pool.eval()


@pytest.mark.parametrize(("size", "stride"), [(1, 1), (2, 1), (3, 2), (6, 1)])
def test_vectorised_windows_equal_the_direct_loop(size: int, stride: int) -> None:
    pool = _pool()
    feat = torch.randn(1, 8, 6, 7, generator=torch.Generator().manual_seed(size))
    with torch.no_grad():
        fast = patch_vlads(pool, feat, size, stride)
        slow = window_netvlad_loop(pool, feat, size, stride)
    assert fast.shape == slow.shape == (len(range(0, 6 - size + 1, stride)) * len(range(0, 7 - size + 1, stride)), 40)
    assert torch.allclose(fast, slow, atol=1e-6)
    # a chosen subset of windows is the same rows
    sel = np.array([0, fast.shape[0] - 1])
    assert torch.allclose(patch_vlads(pool, feat, size, stride, windows=sel), slow[sel], atol=1e-6)


@pytest.mark.parametrize("whiten", [True, False])
def test_projected_patches_equal_the_pca_of_the_full_descriptors(whiten: bool) -> None:
    pool = _pool()
    feat = torch.randn(1, 8, 7, 6, generator=torch.Generator().manual_seed(3))
    sizes, strides = (2, 3), (1, 2)
    with torch.no_grad():
        full = [patch_vlads(pool, feat, s, st) for s, st in zip(sizes, strides)]
        pca = PCAWhitening.fit(torch.cat(full).numpy(), dim=12, whiten=whiten)
        fast = project_patches(pool, feat, sizes, strides, pca)
        for f, p in zip(full, fast):
            assert p.shape == (f.shape[0], 12)
            assert torch.allclose(pca(f), p, atol=1e-5)


def test_window_centres_are_receptive_field_centres_in_base_pixels() -> None:
    c = window_centres(3, 4, 2, 1, level=1, cell=16)
    # VGG-16 conv5_3 cell j is centred on 16 j + 7.5; a 2-cell window from j on 16 j + 15.5
    assert c.shape == (2 * 3, 2)  # 2 window rows x 3 window columns, row-major
    assert c[0].tolist() == [15.5, 15.5] and c[1].tolist() == [31.5, 15.5] and c[3].tolist() == [15.5, 31.5]
    c2 = window_centres(3, 4, 2, 1, level=2, cell=16)  # level 2: the image subsampled by 2
    assert np.allclose(c2, 2 * c)


def test_image_patches_of_two_levels() -> None:
    pool = _pool()
    maps = [torch.randn(1, 8, 6, 8), torch.randn(1, 8, 3, 4)]
    spec = PatchSpec(sizes=(2, 3), strides=(1, 1), levels=(1, 2))
    ps = image_patches(pool, maps, spec, cell=16)
    counts = {(s, lv): int(((ps.sizes == s) & (ps.levels == lv)).sum()) for s in (2, 3) for lv in (1, 2)}
    assert counts == {(2, 1): 35, (3, 1): 24, (2, 2): 6, (3, 2): 2}
    assert ps.descriptors.shape == (67, 40) and ps.centres.shape == (67, 2)
    assert len(ps.select(sizes=[3], levels=[2])) == 2
    with torch.no_grad():
        assert np.allclose(ps.descriptors[-2:], window_netvlad_loop(pool, maps[1], 3, 1).numpy(), atol=1e-6)


def test_patch_larger_than_the_map_is_refused() -> None:
    spec = PatchSpec(sizes=(2, 5), strides=(1, 1), levels=(1, 2))
    with pytest.raises(MRNetVLADError, match=r"patch size 5: larger than the 4x8 .* feature map of level 2 of img.png"):
        image_patches(_pool(), [torch.randn(1, 8, 8, 16), torch.randn(1, 8, 4, 8)], spec, 16, image="img.png")


@pytest.mark.parametrize(("kw", "msg"), [
    ({"sizes": (0, 2), "strides": (1, 1)}, "patch sizes"),
    ({"sizes": (2, 2), "strides": (1, 1)}, "each size once"),
    ({"sizes": (2,), "strides": (1, 1)}, "patch strides"),
    ({"sizes": (2,), "strides": (1,), "levels": (0,)}, "patch levels"),
])
def test_bad_patch_specs(kw: dict, msg: str) -> None:
    with pytest.raises(MRNetVLADError, match=msg):
        PatchSpec(**kw)
