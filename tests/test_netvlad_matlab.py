"""The original NetVLAD MATLAB models (hloc's ``*_struct.mat``) loaded into our model.

The test writes a file of that layout (``scipy.io.savemat``: VGG-16 shapes, small random
weights, K=64, a 32-D WPCA to keep it small) and checks the loaded model against an independent
NumPy interpreter of the same struct (MatConvNet layouts: HWIO convolutions, the D-major VLAD,
negated centres), layer by layer as the MATLAB network lists them.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.io
import torch
from PIL import Image

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.factory import load_model
from mrnetvlad.weights import netvlad_matlab

VGG = [(3, 64), (64, 64), "P", (64, 128), (128, 128), "P", (128, 256), (256, 256), (256, 256), "P",
       (256, 512), (512, 512), (512, 512), "P", (512, 512), (512, 512), (512, 512)]
K, D, OUT = 64, 512, 32
MEAN = np.array([122.6778, 116.6522, 103.9997])


def _cell(*arrays) -> np.ndarray:
    c = np.empty(len(arrays), dtype=object)
    for i, a in enumerate(arrays):
        c[i] = a
    return c


def _layers(rng: np.random.Generator) -> list[dict]:
    """MatConvNet's order: conv, relu, conv, pool, relu, ... conv5_3, preL2, vlad, ..., WPCA, L2."""
    layers, block, conv = [], 1, 1
    for i, item in enumerate(VGG):
        if item == "P":
            layers.append({"name": f"pool{block}", "type": "pool", "weights": _cell()})
            layers.append({"name": f"relu{block}_{conv - 1}", "type": "relu", "weights": _cell()})
            block, conv = block + 1, 1
            continue
        cin, cout = item
        w = (rng.standard_normal((3, 3, cin, cout)) * np.sqrt(2.0 / (9 * cin))).astype(np.float32)
        b = (0.01 * rng.standard_normal(cout)).astype(np.float32)
        layers.append({"name": f"conv{block}_{conv}", "type": "conv", "weights": _cell(w, b)})
        last = i + 1 == len(VGG)
        if not last and VGG[i + 1] != "P":
            layers.append({"name": f"relu{block}_{conv}", "type": "relu", "weights": _cell()})
        conv += 1
    layers.append({"name": "preL2", "type": "normalize", "weights": _cell()})
    assign = rng.standard_normal((D, K)).astype(np.float32) * 3
    centres = rng.standard_normal((D, K)).astype(np.float32) * 0.05
    layers.append({"name": "vlad:core", "type": "custom", "weights": _cell(assign, -centres)})
    layers.append({"name": "vlad:intranorm", "type": "normalize", "weights": _cell()})
    layers.append({"name": "postL2", "type": "custom", "weights": _cell()})
    wpca = (rng.standard_normal((1, 1, D * K, OUT)) / np.sqrt(D * K)).astype(np.float32)
    layers.append({"name": "WPCA", "type": "conv", "weights": _cell(wpca, rng.standard_normal(OUT).astype(np.float32))})
    layers.append({"name": "finalL2", "type": "custom", "weights": _cell()})
    return layers


def write_struct(path: Path, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    layers = _layers(rng)
    cells = np.empty(len(layers), dtype=object)
    for i, ly in enumerate(layers):
        cells[i] = ly
    average = np.broadcast_to(MEAN, (4, 4, 3)).copy()  # an average *image*: its first pixel is the mean
    scipy.io.savemat(str(path), {"net": {"layers": cells, "meta": {"normalization": {"averageImage": average}}}})
    return path


# -- an independent interpreter of the struct (NumPy, float64, MatConvNet layouts) -------------
def _np_conv(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3x3 'same' correlation of an (H, W, C) map with an HWIO kernel, by im2col."""
    h, wd, _ = x.shape
    xp = np.pad(x, ((1, 1), (1, 1), (0, 0)))
    cols = np.stack([xp[i:i + h, j:j + wd] for i in range(3) for j in range(3)], axis=2)  # (H, W, 9, C)
    return np.einsum("hwpc,pco->hwo", cols, w.reshape(9, w.shape[2], w.shape[3]).astype(np.float64)) + b


def _np_pool(x: np.ndarray) -> np.ndarray:
    h, w, c = x.shape
    return x[: h // 2 * 2, : w // 2 * 2].reshape(h // 2, 2, w // 2, 2, c).max(axis=(1, 3))


def _l2(v: np.ndarray, axis: int = -1) -> np.ndarray:
    return v / np.sqrt((v * v).sum(axis=axis, keepdims=True) + 1e-12)


def np_conv5(layers, image: np.ndarray) -> np.ndarray:
    """(N, D) L2-normalised conv5_3 features of an (H, W, 3) RGB 0..255 image."""
    x = image.astype(np.float64) - MEAN
    for ly in layers:
        if ly.type == "conv":
            x = _np_conv(x, ly.weights[0], ly.weights[1])
        elif ly.type == "relu":
            x = np.maximum(x, 0)
        elif ly.type == "pool":
            x = _np_pool(x)
        elif ly.name == "preL2":
            return _l2(x.reshape(-1, x.shape[-1]))
    raise AssertionError("no preL2 layer")


def np_netvlad(layers, feats: np.ndarray, whiten: bool) -> np.ndarray:
    """VLAD (D-major, as MATLAB flattens it) of (N, D) features [+ WPCA], L2."""
    by_name = {ly.name: ly for ly in layers}
    assign, neg_c = (np.asarray(a, np.float64) for a in by_name["vlad:core"].weights)
    s = feats @ assign
    s = np.exp(s - s.max(axis=1, keepdims=True))
    s /= s.sum(axis=1, keepdims=True)  # (N, K)
    v = feats.T @ s + neg_c * s.sum(axis=0)  # (D, K): sum_n s_nk (x_n + c'_k)
    v = _l2(_l2(v, axis=0).reshape(-1))  # intra-normalised over D, flattened d*K + k, L2
    if not whiten:
        return v
    w, b = by_name["WPCA"].weights
    return _l2(v @ np.asarray(w, np.float64).reshape(D * K, OUT) + b)


@pytest.fixture(scope="module")
def struct_file(tmp_path_factory) -> Path:
    return write_struct(tmp_path_factory.mktemp("netvlad_mat") / "Pitts30K_struct.mat")


@pytest.fixture(scope="module")
def mat_layers(struct_file: Path):
    return scipy.io.loadmat(str(struct_file), struct_as_record=False, squeeze_me=True)["net"].layers


def test_weights_equal_the_struct_after_transposes(struct_file: Path, mat_layers) -> None:
    model = load_model(weights=struct_file, config={"resize": None})
    convs = [ly for ly in mat_layers if ly.type == "conv" and ly.name != "WPCA"]
    torch_convs = [m for m in model.encoder.features if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == len(torch_convs) == 13
    for ly, conv in zip(convs, torch_convs):
        np.testing.assert_array_equal(conv.weight.detach().numpy(), ly.weights[0].transpose(3, 2, 0, 1))
        np.testing.assert_array_equal(conv.bias.detach().numpy(), ly.weights[1])
    vlad = next(ly for ly in mat_layers if ly.name == "vlad:core")
    np.testing.assert_array_equal(model.pool.conv.weight.detach().numpy()[:, :, 0, 0], vlad.weights[0].T)
    np.testing.assert_array_equal(model.pool.centroids.detach().numpy(), -vlad.weights[1].T)
    assert bool(model.pool.initialised) and model.pool.conv.bias is None
    # the WPCA reads our K-major VLAD as MATLAB's layer reads its D-major one
    w, b = next(ly for ly in mat_layers if ly.name == "WPCA").weights
    v_dk = np.random.default_rng(1).standard_normal((D, K)).astype(np.float32)
    ours = model.whitening["BR"].proj(torch.from_numpy(v_dk.T.reshape(1, -1).copy())).detach().numpy()[0]
    np.testing.assert_allclose(ours, v_dk.reshape(-1) @ w.reshape(D * K, OUT) + b, rtol=1e-4, atol=1e-4)
    prep = model.config.preprocessing
    assert (prep.channel_order, prep.scale, prep.std) == ("RGB", 255.0, [1.0, 1.0, 1.0])
    np.testing.assert_allclose(prep.mean, MEAN)


def test_forward_equals_numpy_interpreter(struct_file: Path, mat_layers) -> None:
    """BR (raw and whitened), BR+MLR over scales 1,2, and BR+SPC's size, on a 32x32 image."""
    rng = np.random.default_rng(2)
    image = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    model = load_model(weights=struct_file, config={"resize": None, "scales": "1,2"}).eval()
    batch = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255.0
    with torch.no_grad():
        got = model.describe_batch(batch, ["BR", "BR+MLR", "BR+SPC"])
        raw = model.describe_batch(batch, ["BR"], whiten=False)["BR"][0].numpy()
    base = np_conv5(mat_layers, image)
    union = np.concatenate([base, np_conv5(mat_layers, image[::2, ::2])])
    want_raw = np_netvlad(mat_layers, base, whiten=False)  # D-major: compare as (D, K)
    np.testing.assert_allclose(raw.reshape(K, D).T.reshape(-1), want_raw, atol=2e-5)
    np.testing.assert_allclose(got["BR"][0].numpy(), np_netvlad(mat_layers, base, whiten=True), atol=1e-4)
    np.testing.assert_allclose(got["BR+MLR"][0].numpy(), np_netvlad(mat_layers, union, whiten=True), atol=1e-4)
    assert got["BR"].shape == (1, OUT) and got["BR+SPC"].shape == (1, 21 * K * D)


def test_named_model_offline_names_the_expected_path(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.setenv("MRNETVLAD_OFFLINE", "1")
    want = tmp_path / "torch" / "hub" / "netvlad" / "VGG16-NetVLAD-TokyoTM.mat"
    with pytest.raises(MRNetVLADError) as err:
        load_model(weights="netvlad-tokyotm")
    msg = str(err.value)
    assert str(want) in msg and "https://cvg-data.inf.ethz.ch/hloc/netvlad/TokyoTM_struct.mat" in msg
    assert "\n" not in msg and not want.exists()


def test_named_model_from_the_hub_cache(struct_file: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.setenv("MRNETVLAD_OFFLINE", "1")
    target = netvlad_matlab.named_model_path("netvlad-pitts30k")
    assert target == tmp_path / "torch" / "hub" / "netvlad" / "VGG16-NetVLAD-Pitts30K.mat"  # hloc's place
    target.parent.mkdir(parents=True)
    shutil.copy(struct_file, target)
    model = load_model(weights="netvlad-pitts30k", config={"resize": None})
    assert model.config.weights == "netvlad-pitts30k" and str(target) in model.config.weights_resolved
    assert model.descriptor_dim("BR") == OUT and model.descriptor_dim("BR+MLR") == OUT
    assert model.descriptor_dim("BR+SPC") == 21 * K * D  # no PCA for the 21-region descriptor
    by_path = load_model(weights=struct_file, config={"resize": None})
    for (k1, v1), (k2, v2) in zip(model.state_dict().items(), by_path.state_dict().items()):
        assert k1 == k2 and torch.equal(v1, v2)


def test_extract_cli_uses_the_trained_vocabulary(struct_file: Path, tmp_path: Path) -> None:
    from mrnetvlad.cli.main import main
    from mrnetvlad.describe import describe_paths

    images = tmp_path / "images"
    images.mkdir()
    rng = np.random.default_rng(3)
    for i in range(3):
        Image.fromarray(rng.integers(0, 256, (40, 48, 3), dtype=np.uint8)).save(images / f"{i}.png")
    out = tmp_path / "feats.h5"
    assert main(["extract", str(images), "--out", str(out), "--weights", str(struct_file), "--variant", "BR",
                 "--resize", "48x40"]) == 0
    assert not (tmp_path / "feats.h5.vocabulary.npz").exists()  # no k-means: the model has its vocabulary
    model = load_model(weights=struct_file, config={"resize": [48, 40]})
    want = describe_paths(model, sorted(images.iterdir()), ["BR"], progress=False)["BR"]
    with h5py.File(out, "r") as fh:
        got = np.stack([fh[f"{i}.png/global_descriptor"][()] for i in range(3)])
    assert got.shape == (3, OUT)
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_not_a_netvlad_struct_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "other.mat"
    scipy.io.savemat(str(bad), {"x": np.zeros(3)})
    with pytest.raises(MRNetVLADError, match="no variable 'net'"):
        load_model(weights=bad)
    few = tmp_path / "few.mat"
    layers = np.empty(1, dtype=object)
    layers[0] = {"name": "conv1_1", "type": "conv", "weights": _cell(np.zeros((3, 3, 3, 64), np.float32), np.zeros(64, np.float32))}
    scipy.io.savemat(str(few), {"net": {"layers": layers}})
    with pytest.raises(MRNetVLADError, match="1 conv layers before the VLAD, expected VGG-16's 13"):
        load_model(weights=few)
