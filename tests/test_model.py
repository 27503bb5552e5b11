"""The model: variants share one encoder pass, checkpoints round-trip safely."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.factory import load_checkpoint, load_model
from mrnetvlad.models.checkpoint import read_checkpoint, save_checkpoint
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.models.whitening import PCAWhitening


@pytest.fixture(scope="module")
def tiny_model():
    torch.manual_seed(0)
    model = MRNetVLAD({"num_clusters": 4, "scales": "1,2", "resize": [64, 48], "weights": "random"}).eval()
    rng = np.random.default_rng(0)
    model.pool.init_from_clusters(rng.normal(size=(4, 512)).astype(np.float32), rng.normal(size=(50, 512)).astype(np.float32))
    return model


def test_variants_have_documented_sizes(tiny_model):
    x = torch.rand(2, 3, 48, 64)
    with torch.inference_mode():
        out = tiny_model.describe_batch(x, ("BR", "BR+MLR", "BR+SPC"))
    assert out["BR"].shape == (2, 4 * 512) and out["BR+MLR"].shape == (2, 4 * 512)
    assert out["BR+SPC"].shape == (2, 21 * 4 * 512)
    for t in out.values():
        assert torch.allclose(t.norm(dim=1), torch.ones(2), atol=1e-5)
    assert not torch.allclose(out["BR"], out["BR+MLR"])
    # one pass for all variants gives what separate calls give
    with torch.inference_mode():
        assert torch.allclose(tiny_model(x, "BR"), out["BR"], atol=1e-6)
        assert torch.allclose(tiny_model(x, "BR+MLR"), out["BR+MLR"], atol=1e-6)


def test_describe_paths_matches_tensor_batch(tiny_model, tmp_path):
    rng = np.random.default_rng(1)
    paths = []
    for i in range(3):
        p = tmp_path / f"{i}.png"
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(p)
        paths.append(p)
    from mrnetvlad.data.images import load_tensor

    batch = torch.stack([load_tensor(p) for p in paths])
    from mrnetvlad.describe import describe_paths

    a = describe_paths(tiny_model, paths, ["BR+MLR"], batch_size=2, progress=False)["BR+MLR"]
    with torch.inference_mode():
        b = tiny_model.eval()(batch, "BR+MLR").numpy()
    assert a.dtype == np.float32 and np.allclose(a, b, atol=1e-5)


def test_unknown_variant(tiny_model):
    with pytest.raises(MRNetVLADError, match="variant"):
        tiny_model(torch.rand(1, 3, 48, 64), "MLR")


def test_checkpoint_round_trip_weights_only(tiny_model, tmp_path):
    model = tiny_model
    rng = np.random.default_rng(2)
    model.set_whitening("BR", PCAWhitening.fit(rng.normal(size=(30, 2048)).astype(np.float32), dim=8))
    path = save_checkpoint(model, tmp_path / "ckpt.pth", epoch=3)
    data = torch.load(path, weights_only=True)  # must not need pickle
    assert data["epoch"] == 3 and data["config"]["num_clusters"] == 4
    loaded = load_checkpoint(path).eval()
    x = torch.rand(2, 3, 48, 64)
    with torch.inference_mode():
        assert torch.allclose(loaded(x, "BR"), model(x, "BR"), atol=1e-6)
        assert loaded(x, "BR").shape == (2, 8)
    assert read_checkpoint(path)["whitening"] == {"BR": [2048, 8]}
    del model.whitening["BR"]


def test_checkpoint_errors(tiny_model, tmp_path):
    path = save_checkpoint(tiny_model, tmp_path / "ok.pth")
    raw = path.read_bytes()
    (tmp_path / "trunc.pth").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(MRNetVLADError, match="cannot be loaded safely"):
        load_checkpoint(tmp_path / "trunc.pth")
    with pytest.raises(MRNetVLADError, match="num_clusters=4, but 64"):
        load_model(checkpoint=path, config={"num_clusters": 64})
    with pytest.raises(MRNetVLADError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pth")
    torch.save({"state_dict": {}}, tmp_path / "other.pth")
    with pytest.raises(MRNetVLADError, match="not a mrnetvlad checkpoint"):
        load_checkpoint(tmp_path / "other.pth")


def test_small_image_for_scales_is_a_clear_error(tiny_model):
    model = MRNetVLAD({"num_clusters": 4, "scales": "1-10", "resize": None, "weights": "random"})
    model.pool.initialised.fill_(True)  # random centres: the size is refused before any is used
    with pytest.raises(MRNetVLADError, match="too small"):
        model(torch.rand(1, 3, 48, 64), "BR+MLR")
    skipping = MRNetVLAD({"num_clusters": 4, "scales": "1-10", "resize": None, "skip_small_levels": True})
    with torch.inference_mode():
        levels = skipping.encode_levels(torch.rand(1, 3, 48, 64))
    assert len(levels) == 3  # l = 1, 2, 3 fit a 48-px side (ceil(48/3) = 16)
