"""Tests of the training-free baselines (HOG, CoHOG, DenseVLAD, GeM) and their registry.

The recall tests run each method on the first 40 queries / references of the real Corridor
set (VPR-Bench layout; ground truth: query i matches ref i +- 2) and compare with random
descriptors. They need ``$MRNETVLAD_DATA`` and skip only when it is unset.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from mrnetvlad.baselines import UNAVAILABLE_METHODS, available_methods, get_method
from mrnetvlad.baselines.apgem import load_apgem
from mrnetvlad.baselines.cohog import CoHOGMethod, decode
from mrnetvlad.baselines.densevlad import (
    DenseVLADConfig,
    dense_root_sift,
    grid_keypoints,
    root_sift,
)
from mrnetvlad.baselines.gem import GeM, GeMMethod
from mrnetvlad.baselines.hog import HOGMethod, hog_dim
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.backbones.resnet import ResNetTrunk

DATA = os.environ.get("MRNETVLAD_DATA")
needs_data = pytest.mark.skipif(not DATA, reason="MRNETVLAD_DATA is not set")
N_IMAGES = 40
WINDOW = 2


def _load(folder: Path, n: int) -> list[np.ndarray]:
    from PIL import Image

    files = sorted(folder.glob("*.jpg"))[:n]
    assert len(files) == n, f"{folder}: expected at least {n} JPEGs"
    return [np.asarray(Image.open(f).convert("RGB")) for f in files]


@pytest.fixture(scope="module")
def corridor() -> tuple[list[np.ndarray], list[np.ndarray]]:
    root = Path(DATA or "") / "corridor"
    return _load(root / "query", N_IMAGES), _load(root / "ref", N_IMAGES)


def recall_at_1(scores: np.ndarray) -> float:
    """Fraction of queries whose best database image lies within +-WINDOW of the query index."""
    best = np.asarray(scores).argmax(axis=1)
    return float(np.mean(np.abs(best - np.arange(len(best))) <= WINDOW))


def random_recall(n: int, dim: int, draws: int = 50) -> float:
    """Recall@1 of random L2-normalised descriptors (inner product), averaged over draws."""
    rng = np.random.default_rng(0)
    out = []
    for _ in range(draws):
        q, d = rng.standard_normal((2, n, min(dim, 256))).astype(np.float32)
        out.append(recall_at_1(q @ d.T))
    return float(np.mean(out))


def _synthetic(n: int, h: int = 120, w: int = 160, seed: int = 0) -> list[np.ndarray]:
    """Smooth random RGB images (blobs + gradients), uint8."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    out = []
    for _ in range(n):
        img = np.zeros((h, w, 3), np.float32)
        for _ in range(6):
            cy, cx, r = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(8, 30)
            img += rng.uniform(40, 120, 3) * (((yy - cy) ** 2 + (xx - cx) ** 2) < r * r)[..., None]
        img += rng.uniform(0, 30) * (xx / w)[..., None]
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out


class TinyEncoder(nn.Module):
    """A small random conv encoder: (B, 3, H, W) -> (B, 64, H/8, W/8)."""

    def __init__(self, out_ch: int = 64) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.net = nn.Sequential(
            nn.Conv2d(3, 32, 5, stride=4, padding=2), nn.ReLU(), nn.Conv2d(32, out_ch, 3, stride=2, padding=1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


# --- recall on real data ----------------------------------------------------------------------


def _method(name: str) -> object:
    if name == "gem":
        return get_method("gem", {"feature_dim": 64}, encoder=TinyEncoder())
    if name == "cohog":
        # 256 x 256 instead of the paper's 512 x 512 keeps this test ~4x cheaper (the entropy
        # map dominates); matching is the same, and the defaults are checked on synthetic images.
        return get_method("cohog", {"image_width": 256, "image_height": 256})
    return get_method(name)


@pytest.mark.realdata
@needs_data
@pytest.mark.parametrize("name", ["hog", "cohog", "densevlad", "gem"])
def test_recall_above_random(corridor, name: str) -> None:
    queries, database = corridor
    method = _method(name)
    db = method.fit_describe(database)
    q = method.describe(queries)
    assert db.shape == (N_IMAGES, method.dim) and q.shape == (N_IMAGES, method.dim)
    assert db.dtype == np.float32 and q.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=1e-4)
    scores = np.concatenate([s for _, s in method.iter_similarity(q, db, chunk_size=16)])
    assert scores.shape == (N_IMAGES, N_IMAGES) and scores.dtype == np.float32
    r1 = recall_at_1(scores)
    chance = random_recall(N_IMAGES, method.dim)
    print(f"{name}: R@1 {r1:.3f} vs random {chance:.3f} ({method.note})")
    assert r1 >= max(2.5 * chance, chance + 0.2), f"{name}: R@1 {r1:.3f}, random {chance:.3f}"


@pytest.mark.realdata
@needs_data
def test_densevlad_rootsift_on_real_image(corridor) -> None:
    img = corridor[0][0]
    conf = DenseVLADConfig()
    desc = dense_root_sift(img, conf)
    h, w = img.shape[:2]
    expected = sum(
        len(np.arange(2 * b, h - 2 * b + 1e-6, conf.step)) * len(np.arange(2 * b, w - 2 * b + 1e-6, conf.step))
        for b in conf.bin_sizes
    )
    assert len(grid_keypoints(h, w, conf.bin_sizes, conf.step)) == expected
    assert desc.shape[1] == 128 and 0.9 * expected <= len(desc) <= expected
    assert desc.dtype == np.float32 and desc.min() >= 0.0
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, rtol=1e-5)


@pytest.mark.realdata
@needs_data
def test_densevlad_dimensions(corridor) -> None:
    database = corridor[1][:8]
    method = get_method("densevlad", {"num_clusters": 16, "pca_dim": 4096})
    with pytest.raises(MRNetVLADError, match="fit"):
        method.describe(database[:1])
    db = method.fit_describe(database)
    # 8 training images (fewer than 4097): n // 4 = 2 directions are kept, recorded as such.
    assert method.dim == 2 and db.shape == (8, 2)
    assert method.fit_info["pca_dim"] == 2 and method.fit_info["pca_dim_requested"] == 4096
    assert "reduced from 4096" in method.note
    vlads = method.vlads(database)
    assert vlads.shape == (8, 16 * 128)
    np.testing.assert_allclose(np.linalg.norm(vlads, axis=1), 1.0, rtol=1e-5)
    # Intra-normalisation: every non-empty word's block has the same norm, 1/sqrt(#non-empty).
    blocks = np.linalg.norm(vlads.reshape(8, 16, 128), axis=2)
    filled = blocks > 1e-6
    expected = 1.0 / np.sqrt(filled.sum(axis=1, keepdims=True))
    np.testing.assert_allclose(np.where(filled, blocks, expected), np.broadcast_to(expected, blocks.shape), rtol=1e-4)
    # PCA-whitening: the projected database has identity covariance; describe = L2 of it.
    proj = vlads @ method.pca_proj + method.pca_bias
    np.testing.assert_allclose(np.cov(proj.T), np.eye(2), atol=1e-3)
    np.testing.assert_allclose(db, proj / np.linalg.norm(proj, axis=1, keepdims=True), atol=1e-5)
    small = get_method("densevlad", {"num_clusters": 16, "pca_dim": 5})
    small.fit(database)
    assert small.dim == 5 and small.describe(database[:3]).shape == (3, 5)


# --- synthetic checks (no data needed) --------------------------------------------------------


def test_root_sift_definition() -> None:
    rng = np.random.default_rng(1)
    sift = rng.uniform(0, 100, (5, 128)).astype(np.float32)
    sift[2] = 0.0
    rs = root_sift(sift)
    assert rs.shape == (4, 128) and rs.min() >= 0  # the all-zero descriptor is dropped
    keep = [0, 1, 3, 4]
    np.testing.assert_allclose(rs, np.sqrt(sift[keep] / sift[keep].sum(1, keepdims=True)), rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(rs, axis=1), 1.0, rtol=1e-6)


def test_densevlad_too_small_image() -> None:
    with pytest.raises(MRNetVLADError, match="smaller than the smallest SIFT region"):
        dense_root_sift(np.zeros((10, 12, 3), np.uint8), DenseVLADConfig())


def test_hog_dimension() -> None:
    method = get_method("hog")
    assert isinstance(method, HOGMethod)
    # VPR-Bench: 512x512, 16px cells, 2x2-cell blocks at 16px stride, 9 bins: 31*31*4*9.
    assert method.dim == 34596 == 31 * 31 * 2 * 2 * 9
    desc = method.describe(_synthetic(2, 120, 160) + _synthetic(1, 90, 70))  # resized internally
    assert desc.shape == (3, 34596) and desc.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, rtol=1e-5)
    # Dalal-Triggs pedestrian window (64x128, 8px cells): the classic 3780.
    dt = get_method("hog", {"image_width": 64, "image_height": 128, "cell_size": 8})
    assert dt.dim == hog_dim(dt.conf) == 3780
    assert dt.describe(_synthetic(1)).shape == (1, 3780)


def test_cohog_encoding_and_matching() -> None:
    conf = {"image_width": 128, "image_height": 96, "entropy_threshold": 0.5}
    method = get_method("cohog", conf)
    assert isinstance(method, CoHOGMethod) and not method.uses_inner_product
    rows, cols = method.conf.grid()
    assert (rows, cols) == (5, 7) and method.dim == 5 * 7 * 32
    images = _synthetic(6)
    desc = method.describe(images)
    assert desc.shape == (6, method.dim) and desc.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, rtol=1e-5)
    regs, mask = decode(desc, method.conf)
    ref_regs, ref_mask = method.regions(images[0])
    np.testing.assert_array_equal(mask[0], ref_mask)
    np.testing.assert_allclose(regs[0][ref_mask], ref_regs[ref_mask], atol=1e-5)
    assert mask.sum(1).min() > 0 and (mask.sum(1) < rows * cols).any()  # a real selection
    full = method.similarity(desc, desc)
    assert full.shape == (6, 6) and full.dtype == np.float32
    np.testing.assert_allclose(np.diag(full), 1.0, atol=1e-5)  # each ROI finds itself
    assert np.all(full <= 1.0 + 1e-5)
    # Offset ("convolutional") matching over every displacement equals full matching ...
    wide = get_method("cohog", {**conf, "search_radius": max(rows, cols)})
    np.testing.assert_allclose(wide.similarity(desc, desc), full, atol=1e-5)
    # ... and a smaller window can only lower the scores (fewer candidate regions).
    near = get_method("cohog", {**conf, "search_radius": 1}).similarity(desc, desc)
    assert np.all(near <= full + 1e-5) and np.all(near > 0)
    # Chunked scoring gives the same matrix.
    chunks = np.concatenate([s for _, s in method.iter_similarity(desc, desc, chunk_size=4)])
    np.testing.assert_allclose(chunks, full, atol=1e-6)
    with pytest.raises(MRNetVLADError, match="expected"):
        method.similarity(desc[:, :10], desc)


def test_gem_pooling_and_learnable_p() -> None:
    method = get_method("gem", {"feature_dim": 64}, encoder=TinyEncoder())
    assert isinstance(method, GeMMethod) and method.dim == 64
    assert "not reachable" in method.note
    desc = method.describe(_synthetic(3) + _synthetic(2, 64, 96))  # two sizes, two batches
    assert desc.shape == (5, 64) and desc.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, rtol=1e-5)
    # p is a parameter that receives a gradient through the whole network.
    x = method.preprocess(_synthetic(2))
    method.net.train()
    loss = method.net(x)[:, :8].sum()
    loss.backward()
    p = method.pool.p
    assert isinstance(p, nn.Parameter) and p.requires_grad and float(p.detach()) == 3.0
    assert p.grad is not None and torch.isfinite(p.grad) and float(p.grad.abs()) > 0
    # p = 1 is average pooling (of positive features); large p approaches max pooling.
    feats = torch.rand(2, 5, 4, 6) + 0.1
    torch.testing.assert_close(GeM(p=1.0)(feats), feats.mean(dim=(2, 3)))
    torch.testing.assert_close(GeM(p=3.0)(feats), feats.pow(3).mean(dim=(2, 3)).pow(1 / 3))
    assert torch.allclose(GeM(p=200.0)(feats), feats.amax(dim=(2, 3)), rtol=0.02)
    bad = get_method("gem", encoder=TinyEncoder())  # feature_dim 512, encoder gives 64
    with pytest.raises(MRNetVLADError, match="feature_dim=512"):
        bad.describe(_synthetic(1))


def test_apgem_loader(tmp_path: Path) -> None:
    with pytest.raises(MRNetVLADError, match="not found"):
        load_apgem(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(MRNetVLADError, match="junk.pt"):
        load_apgem(junk)
    wrong = tmp_path / "wrong.pt"
    torch.save({"state_dict": {"features.0.weight": torch.zeros(3)}}, wrong)
    with pytest.raises(MRNetVLADError, match="missing"):
        load_apgem(wrong)
    torch.save({"conv1.weight": torch.zeros(64, 3, 3, 3)}, tmp_path / "bad.pt")
    with pytest.raises(MRNetVLADError, match=r"'conv1.weight' has shape \(64, 3, 3, 3\)"):
        load_apgem(tmp_path / "bad.pt")
    with torch.device("meta"):
        shapes = {k: v.shape for k, v in ResNetTrunk().state_dict().items()}
    state = {f"module.{k}": (torch.ones if "running_var" in k else torch.zeros)(shape)
             for k, shape in shapes.items()}
    state["module.fc.weight"] = torch.eye(2048)[:256].clone()
    state["module.fc.bias"] = torch.zeros(256)
    state["module.adpool.p"] = torch.tensor([3.5])
    good = tmp_path / "apgem.pt"
    torch.save({"state_dict": state}, good)
    method = load_apgem(good)
    assert method.dim == 256 and abs(float(method.pool.p.detach()) - 3.5) < 1e-6
    assert "loaded from" in method.note
    desc = method.describe(_synthetic(1, 64, 64))
    assert desc.shape == (1, 256)
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, rtol=1e-5)


# --- registry and shared behaviour -----------------------------------------------------------


def test_registry() -> None:
    assert available_methods() == ["hog", "cohog", "densevlad", "gem"]
    assert set(UNAVAILABLE_METHODS) == {"alexnet", "amosnet", "hybridnet", "calc", "regionvlad"}
    for name in ("AlexNet", "AMOSNet", "HybridNet", "CALC", "RegionVLAD"):
        with pytest.raises(MRNetVLADError, match="Caffe weights"):
            get_method(name)
    with pytest.raises(MRNetVLADError, match="unknown"):
        get_method("sift-bow")
    with pytest.raises(MRNetVLADError, match="encoder"):
        get_method("gem")
    with pytest.raises(MRNetVLADError, match="takes no argument 'encoder'"):
        get_method("hog", encoder=TinyEncoder())
    with pytest.raises(MRNetVLADError, match="unknown field 'stride'"):
        get_method("densevlad", {"stride": 2})
    with pytest.raises(MRNetVLADError, match="step"):
        get_method("densevlad", {"step": 0})
    assert get_method("DenseVLAD").default_conf["num_clusters"] == 128
    assert get_method("hog").default_conf["cell_size"] == 16
    info = get_method("densevlad").info()
    assert info["dim"] is None and info["conf"]["pca_dim"] == 4096


def test_image_checks_and_rank() -> None:
    method = get_method("hog", {"image_width": 64, "image_height": 64})
    with pytest.raises(MRNetVLADError, match="image 1 has dtype float32"):
        method.describe([np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8, 3), np.float32)])
    with pytest.raises(MRNetVLADError, match="image 0 has shape"):
        method.describe([np.zeros((8, 8), np.uint8)])
    assert method.describe([]).shape == (0, method.dim)
    rng = np.random.default_rng(0)
    q, d = rng.standard_normal((7, 16)).astype(np.float32), rng.standard_normal((11, 16)).astype(np.float32)
    idx, val = method.rank(q, d, k=3, chunk_size=2)
    full = q @ d.T
    np.testing.assert_array_equal(idx, np.argsort(-full, axis=1)[:, :3])
    np.testing.assert_allclose(val, np.take_along_axis(full, idx, axis=1), rtol=1e-6)
    assert method.rank(q, d, k=50)[0].shape == (7, 11)


def test_what_a_method_similarity_returns_is_checked() -> None:
    """A similarity with a NaN column ranked anywhere (R@5 73.3 against 80.0, without a word), and
    one a column short was an IndexError in rank that named no method."""
    import dataclasses

    from mrnetvlad.baselines.base import BaselineMethod

    @dataclasses.dataclass
    class Conf:
        how: str = "nan"

    class Odd(BaselineMethod):
        name, config_class, uses_inner_product = "odd", Conf, False

        def describe(self, images):
            return np.eye(len(images), 3, dtype=np.float32)

        @property
        def dim(self) -> int:
            return 3

        def similarity(self, q, d):
            s = q @ d.T
            if self.conf.how == "nan":
                s[:, 1] = np.nan
            return s if self.conf.how == "nan" else s[:, :-1]

    q = db = np.eye(3, dtype=np.float32)
    with pytest.raises(MRNetVLADError, match="odd: similarity returned NaN or inf"):
        Odd().rank(q, db, 2)
    with pytest.raises(MRNetVLADError, match=r"odd: similarity returned shape \(3, 2\), expected \(3, 3\)"):
        Odd({"how": "short"}).rank(q, db, 2)


def test_a_method_searched_by_inner_product_returns_unit_rows() -> None:
    """A row of length 3 outranked every unit row by its length: refused; 0 (nothing to describe) passes."""
    import dataclasses

    from mrnetvlad.baselines.base import BaselineMethod

    @dataclasses.dataclass
    class Conf:
        scale: float = 3.0

    class Long(BaselineMethod):
        name, config_class = "long", Conf

        def describe(self, images):
            out = np.eye(len(images), 3, dtype=np.float32)
            out[-1] *= self.conf.scale
            return out

        @property
        def dim(self) -> int:
            return 3

    imgs = [np.zeros((4, 4, 3), np.uint8)] * 2
    with pytest.raises(MRNetVLADError, match="long: describe returned row 1 of L2 norm 3, expected L2-normalised"):
        Long().describe(imgs)
    assert Long({"scale": 0.0}).describe(imgs)[1].sum() == 0 and Long({"scale": 1.0}).describe(imgs).shape == (2, 3)
