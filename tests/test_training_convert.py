"""Released checkpoints (paper / NetVLAD reference / Patch-NetVLAD layouts) convert exactly."""

from __future__ import annotations

import json
import pickle

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.factory import load_checkpoint
from mrnetvlad.models.backbones.vgg16 import VGG16
from mrnetvlad.weights.released import convert, scales_from_flags

K, D = 4, 512
MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def _random_release(bias=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    enc = VGG16()
    state = {}
    for k, v in enc.features.state_dict().items():
        state[f"encoder.{k}"] = torch.randn(v.shape, generator=g) * (0.05 if v.dim() > 1 else 0.01)
    state["pool.centroids"] = torch.rand(K, D, generator=g)
    state["pool.conv.weight"] = torch.randn(K, D, 1, 1, generator=g)
    if bias:
        state["pool.conv.bias"] = torch.randn(K, generator=g)
    wpca = {"WPCA.0.weight": torch.randn(8, K * D, 1, 1, generator=g) * 0.01, "WPCA.0.bias": torch.randn(8, generator=g) * 0.01}
    return state, wpca


def _reference_forward(state, wpca, images, factors):
    """NetVLAD as the reference writes it: (B, K, D, N) residuals, per-level sum, intra-norm, L2."""
    layers = []
    in_ch = 3
    for item in [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512]:
        if item == "M":
            layers.append(nn.MaxPool2d(2, 2))
        else:
            layers += [nn.Conv2d(in_ch, item, 3, padding=1), nn.ReLU()]
            in_ch = item
    encoder = nn.Sequential(*layers[:29])
    encoder.load_state_dict({k[len("encoder."):]: v for k, v in state.items() if k.startswith("encoder.")})
    x = (images - MEAN) / STD
    vlad = torch.zeros(images.shape[0], K, D)
    for f in factors:
        feat = F.normalize(encoder(x[..., ::f, ::f]), p=2, dim=1)
        b, c = feat.shape[:2]
        logits = F.conv2d(feat, state["pool.conv.weight"], state.get("pool.conv.bias")).view(b, K, -1)
        a = F.softmax(logits, dim=1)
        flat = feat.view(b, c, -1)
        resid = flat.unsqueeze(1) - state["pool.centroids"].view(1, K, D, 1)
        vlad += (resid * a.unsqueeze(2)).sum(-1)
    v = F.normalize(F.normalize(vlad, p=2, dim=2).view(b, -1), p=2, dim=1)
    pca = F.conv2d(v.view(b, -1, 1, 1), wpca["WPCA.0.weight"], wpca["WPCA.0.bias"]).view(b, -1)
    return v, F.normalize(pca, p=2, dim=1)


def _prefixed(state, where):
    out = {}
    for k, v in state.items():
        head, _, rest = k.partition(".")
        out[f"module.{k}" if where == "front" else f"{head}.module.{rest}"] = v
    return out


@pytest.mark.parametrize("layout", ["paper", "netvlad-reference", "patchnetvlad"])
def test_converted_descriptors_equal_originals(tmp_path, layout):
    state, wpca = _random_release(bias=layout == "netvlad-reference")
    images = torch.rand(2, 3, 48, 64, generator=torch.Generator().manual_seed(1))
    flags = None
    if layout == "paper":
        torch.save({"epoch": 3, "state_dict": state, "optimizer": {"state": {}}, "best_score": 0.5}, tmp_path / "checkpoint.pth.tar")
        torch.save({"state_dict": wpca}, tmp_path / "checkpoint_WPCA_4096.pth.tar")
        (tmp_path / "flags.json").write_text(json.dumps({"density_L": 2, "num_clusters": K}))
        flags, wpca_file, factors = tmp_path / "flags.json", tmp_path / "checkpoint_WPCA_4096.pth.tar", [1, 2]
    elif layout == "netvlad-reference":  # DataParallel-wrapped encoder and pool
        torch.save({"epoch": 1, "state_dict": _prefixed(state, "inner"), "parallel": True}, tmp_path / "checkpoint.pth.tar")
        torch.save({"state_dict": wpca}, tmp_path / "wpca.pth.tar")
        wpca_file, factors = tmp_path / "wpca.pth.tar", [1]
    else:  # Patch-NetVLAD: WPCA inside the same file, module. in front
        torch.save({"state_dict": _prefixed({**state, **wpca}, "front"), "num_pcs": 8}, tmp_path / "checkpoint.pth.tar")
        wpca_file, factors = None, [1]
    convert(tmp_path / "checkpoint.pth.tar", tmp_path / "out.pth", wpca=wpca_file, flags=flags, resize=None)
    model = load_checkpoint(tmp_path / "out.pth")  # weights_only
    assert model.config.num_clusters == K
    raw, pca = _reference_forward(state, wpca, images, factors)
    variant = "BR+MLR" if len(factors) > 1 else "BR"
    with torch.no_grad():
        levels = model.encode_levels(images, multires=variant == "BR+MLR")
        ours_raw = model.pool(levels)
        ours_pca = model.eval()(images, variant)
    assert torch.allclose(ours_raw, raw, atol=1e-5)
    assert torch.allclose(ours_pca, pca, atol=1e-5)


class _Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_unsafe_pickle_needs_trust(tmp_path):
    state, _ = _random_release()
    path = tmp_path / "checkpoint.pth.tar"
    torch.save({"state_dict": state, "flags": _Evil()}, path, pickle_module=pickle)
    with pytest.raises(MRNetVLADError, match="--trust-checkpoint"):
        convert(path, tmp_path / "out.pth")
    convert(path, tmp_path / "out.pth", trust=True, resize=None)
    assert load_checkpoint(tmp_path / "out.pth").config.num_clusters == K


def test_scales_from_flags(tmp_path):
    assert scales_from_flags({"density_L": 10}) == "1-10"
    assert scales_from_flags({"density_L": [1, 2, 4]}) == "1,2,4"
    assert scales_from_flags({}) is None
    # 2.7 became 1-2 and true 1-1; a flags.json holding a list was an AttributeError
    for bad in ({"density_L": 2.7}, {"density_L": True}, {"density_L": 0}, {"density_L": [1, 2.5]}):
        with pytest.raises(MRNetVLADError, match="density_L"):
            scales_from_flags(bad)
    (tmp_path / "flags.json").write_text("[1, 2]")
    with pytest.raises(MRNetVLADError, match="expected a JSON object"):
        scales_from_flags(tmp_path / "flags.json")
