"""The backbone seam: registry, what a backbone must declare, ResNet-50 (torchvision layout)
end to end, and the recipe of docs/extend/backbone.md followed literally."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from conftest import write_random_images
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.factory import load_checkpoint, load_model
from mrnetvlad.models.backbones import (
    Backbone,
    backbone_class,
    backbone_names,
    build_backbone,
    register_backbone,
)
from mrnetvlad.models.backbones.resnet import ResNet50
from mrnetvlad.models.checkpoint import save_checkpoint
from mrnetvlad.models.fingerprint import model_fingerprint
from mrnetvlad.models.model import MRNetVLAD


def test_registry_lists_the_built_in_backbones():
    assert {"vgg16", "resnet50"} <= set(backbone_names())
    with pytest.raises(MRNetVLADError, match="backbone: unknown 'vgg19', expected one of .*resnet50.*vgg16"):
        backbone_class("vgg19")


# VGG's pools floor the size (48 / 2 / 16 -> 1); ResNet's padded strided convs round up (-> 2)
@pytest.mark.parametrize(("name", "dim", "small"), [("vgg16", 512, (2, 1)), ("resnet50", 1024, (2, 2))])
def test_dimension_and_stride_come_from_the_backbone(name, dim, small):
    model = MRNetVLAD({"backbone": name, "num_clusters": 4, "scales": "1,2", "resize": None})
    assert model.config.encoder_dim == dim and model.pool.output_dim == 4 * dim
    with torch.inference_mode():
        maps = model.encode_levels(torch.rand(1, 3, 64, 48))
    assert [tuple(m.shape) for m in maps] == [(1, dim, 4, 3), (1, dim, *small)]  # stride 16 on each level
    with pytest.raises(MRNetVLADError, match="too small for pyramid level 2"):
        model.encode_levels(torch.rand(1, 3, 30, 64))


def test_resnet_config_refuses_vgg_settings():
    with pytest.raises(MRNetVLADError, match="trainable: unknown setting 'conv5' for backbone resnet50"):
        MRNetVLAD({"backbone": "resnet50", "trainable": "conv5"})
    with pytest.raises(MRNetVLADError, match="encoder_dim: backbone resnet50 gives 1024 channels, got 512"):
        MRNetVLAD({"backbone": "resnet50", "encoder_dim": 512})


def _torchvision_resnet50_state() -> dict[str, torch.Tensor]:
    """A state dict with torchvision's resnet50 names and shapes (layer4 and fc included)."""
    from mrnetvlad.models.backbones.resnet import RESNET50_BLOCKS, ResNetTrunk

    torch.manual_seed(3)
    trunk = ResNetTrunk(RESNET50_BLOCKS)
    state = {}
    for k, v in trunk.state_dict().items():
        if k.endswith("running_var"):
            state[k] = torch.rand_like(v) + 0.5  # variances are positive
        else:
            state[k] = v.clone().normal_(0, 0.05) if v.is_floating_point() else v.clone()
    state["fc.weight"], state["fc.bias"] = torch.zeros(1000, 2048), torch.zeros(1000)
    return state


def test_torchvision_resnet50_file_loads_and_runs_like_the_trunk(tmp_path):
    from mrnetvlad.models.backbones.resnet import RESNET50_BLOCKS, ResNetTrunk

    state = _torchvision_resnet50_state()
    torch.save(state, tmp_path / "resnet50-test.pth")
    model = load_model(weights=str(tmp_path / "resnet50-test.pth"), config={"backbone": "resnet50", "num_clusters": 4,
                                                                            "scales": "1", "resize": None}).eval()
    assert torch.equal(model.encoder.features.layer3[5].bn3.running_var, state["layer3.5.bn3.running_var"])
    trunk = ResNetTrunk(RESNET50_BLOCKS).eval()
    trunk.load_state_dict({k: v for k, v in state.items() if not k.startswith("fc.")})
    x = torch.rand(2, 3, 64, 64)
    with torch.inference_mode():
        ours = model.encode_levels(x, multires=False)[0]
        ref = trunk.layer3(trunk.layer2(trunk.layer1(trunk.maxpool(trunk.relu(trunk.bn1(trunk.conv1(model.normalize_input(x))))))))
    assert torch.allclose(ours, ref, atol=1e-5)


def test_wrong_file_for_the_backbone_is_one_line(tmp_path):
    torch.save({"features.0.weight": torch.zeros(64, 3, 3, 3)}, tmp_path / "vgg.pth")
    with pytest.raises(MRNetVLADError, match="not a resnet50 state dict \\(no 'conv1.weight'"):
        load_model(weights=str(tmp_path / "vgg.pth"), config={"backbone": "resnet50"})


def test_resnet_checkpoint_records_backbone_and_evaluates(tmp_path):
    """A ResNet-50 model (random weights) through checkpoint and the evaluate CLI at scales 1,2."""
    from mrnetvlad.cli.main import main as cli
    from mrnetvlad.training.clustering import ClusterConfig, build_vocabulary

    folder = tmp_path / "vpr"
    write_random_images(folder / "query", 3, (64, 48), seed=1)
    refs = write_random_images(folder / "ref", 4, (64, 48), seed=2)
    gt = np.empty((3, 2), dtype=object)
    for i in range(3):
        gt[i, 0], gt[i, 1] = i, [i]
    np.save(folder / "ground_truth_new.npy", gt, allow_pickle=True)
    model = load_model(weights="random", config={"backbone": "resnet50", "num_clusters": 4, "scales": "1,2", "resize": [64, 48]})
    build_vocabulary(model, refs, ClusterConfig(), progress=False)
    save_checkpoint(model, tmp_path / "rn.pth")
    back = load_checkpoint(tmp_path / "rn.pth")
    assert back.config.backbone == "resnet50" and back.config.encoder_dim == 1024
    with pytest.raises(MRNetVLADError, match="has backbone=resnet50, but vgg16 was asked"):
        load_checkpoint(tmp_path / "rn.pth", overrides={"backbone": "vgg16"})
    assert cli(["evaluate", "--dataset", f"vprbench:{folder}", "--checkpoint", str(tmp_path / "rn.pth"), "--scales", "1,2",
                "--resize", "64x48", "--variant", "BR+MLR", "--json", str(tmp_path / "r.json")]) in (0, None)
    import json

    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["descriptor_dim"] == 4 * 1024


# -- docs/extend/backbone.md, followed literally ----------------------------------------------
def test_backbone_recipe(tmp_path):
    @register_backbone("toy-test")
    class Toy(Backbone):
        out_dim = 8
        stride = 4
        trainable_groups = {"none": (), "all": ("0", "2")}
        default_trainable = "all"
        prefix_split = 2

        def __init__(self) -> None:
            super().__init__()
            self.features = nn.Sequential(nn.Conv2d(3, 8, 3, stride=2, padding=1), nn.ReLU(),
                                          nn.Conv2d(8, 8, 3, stride=2, padding=1))
            self.finish()

    model = MRNetVLAD({"backbone": "toy-test", "num_clusters": 2, "scales": "1,2", "resize": None})
    model.pool.initialised.fill_(True)  # random centres as test values (an unfitted vocabulary is refused)
    with torch.inference_mode():
        out = model.describe_batch(torch.rand(2, 3, 16, 16), ("BR", "BR+MLR"))
    assert out["BR+MLR"].shape == (2, 16)
    assert torch.equal(model.encoder.suffix(model.encoder.prefix(torch.ones(1, 3, 8, 8))),
                       model.encoder(torch.ones(1, 3, 8, 8)))
    # the base class checks what a backbone returns, and what a subclass declares
    model.encoder.out_dim = 9
    with pytest.raises(MRNetVLADError, match="backbone toy-test: returned shape \\(1, 8, 2, 2\\), expected \\(B, 9, h, w\\)"):
        model.encoder(torch.rand(1, 3, 8, 8))
    with pytest.raises(TypeError, match="class attribute 'prefix_split' is missing"):
        @register_backbone("broken-test")
        class Broken(Backbone):
            out_dim, stride, default_trainable = 4, 2, "all"
            trainable_groups = {"none": (), "all": ()}

    # another class under a taken name was a silent replacement with the same fingerprint; one's own
    # backbone's layers are part of its fingerprint (ReLU and Tanh, same weights, had one)
    class Tanh(Toy):
        def __init__(self) -> None:
            super().__init__()
            self.features[1] = nn.Tanh()

    with pytest.raises(TypeError, match=r"register_backbone\('toy-test'\): the name is .*Toy's"):
        register_backbone("toy-test")(Tanh)
    with pytest.raises(TypeError, match=r"the name is mrnetvlad\.models\.backbones\.vgg16\.VGG16's"):
        register_backbone("vgg16")(Tanh)
    register_backbone("toy-tanh-test")(Tanh)
    other = MRNetVLAD({"backbone": "toy-tanh-test", "num_clusters": 2, "scales": "1,2", "resize": None})
    model.encoder.out_dim = 8
    other.load_state_dict(model.state_dict())
    assert model_fingerprint(other, "BR") != model_fingerprint(model, "BR")
    class Misnamed(Toy):
        trainable_groups = {"none": (), "all": ("0", "7")}  # trained nothing of layer 7, silently

    register_backbone("toy-misnamed-test")(Misnamed)
    with pytest.raises(TypeError, match="trainable group 'all' names '7', which is not a layer of features"):
        Misnamed()
    other.encoder.features[0].bias.data.fill_(float("nan"))  # a NaN in one's own backbone: named, not passed on
    with pytest.raises(MRNetVLADError, match="backbone toy-tanh-test: returned NaN or inf values"):
        other.encoder(torch.rand(1, 3, 8, 8))


def test_trainable_groups_freeze_the_rest():
    enc = build_backbone("resnet50")
    enc.set_trainable("layer3")
    trains = {name for name, p in enc.named_parameters() if p.requires_grad}
    assert trains and all(n.startswith("features.layer3.") for n in trains)
    assert enc.first_trainable_index() == 6 == ResNet50.prefix_split


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_fused_conv_relu_equals_the_plain_layers(precision):
    from mrnetvlad.models.backbones import base
    from mrnetvlad.models.backbones.vgg16 import VGG16
    from mrnetvlad.models.precision import encoder_precision

    if base._CONV_RELU is None:
        pytest.fail("this torch build has no fused oneDNN convolution: the fast path is never taken")
    torch.manual_seed(0)
    enc = VGG16().eval()
    x = torch.rand(2, 3, 70, 50).contiguous(memory_format=torch.channels_last)  # odd maps: 35x25, 17x12
    if not base.onednn_computes(torch.bfloat16 if precision == "bf16" else torch.float32):
        # e.g. an AVX2-only CPU: the fused op would raise, so the plain layers run (ATen's bf16)
        with torch.inference_mode():
            ref = enc(x)
            with encoder_precision(precision, torch.device("cpu")):
                assert not base.can_fuse(x)
                out = enc(x)
        assert out.dtype == torch.bfloat16 and out.shape == ref.shape
        assert (out.float() - ref).norm() / ref.norm() < 2e-2
        return
    with torch.inference_mode(), encoder_precision(precision, torch.device("cpu")):
        assert base.can_fuse(x)
        if precision == "fp32":
            plain = enc.features(x)
        else:  # the first conv on the split image (see the next test), the rest as autocast runs it
            first = enc.features[0]
            x3, w3 = base._split_first_conv(x, first.weight, torch.bfloat16)
            plain = enc.features[1:](F.conv2d(x3, w3, first.bias.bfloat16(), padding=1))
        fused = enc(x)
    assert fused.dtype == plain.dtype and fused.shape == plain.shape
    assert torch.equal(fused, plain)
    with torch.enable_grad():
        assert not base.can_fuse(x)  # training keeps the autograd-visible layers


def test_first_conv_split_keeps_fp32_accuracy():
    """bf16 products of the split image and kernel, summed in fp32, are the fp32 conv to ~2^-16;
    plain bf16 rounding of both is ~2^-9 off; the plain (unfused) path runs that layer in fp32."""
    from mrnetvlad.models.backbones import base
    from mrnetvlad.models.backbones.vgg16 import VGG16
    from mrnetvlad.models.precision import encoder_precision

    torch.manual_seed(0)
    enc = VGG16().eval()
    w, b = enc.features[0].weight.detach(), enc.features[0].bias.detach()
    x = torch.rand(2, 3, 20, 16) * 4 - 2  # a normalised image's range
    ref = F.conv2d(x, w, b, padding=1)
    x3, w3 = base._split_first_conv(x, w, torch.bfloat16)
    assert x3.dtype == w3.dtype == torch.bfloat16 and x3.shape[1] == w3.shape[1] == 9
    split = F.conv2d(x3.float(), w3.float(), b, padding=1)  # bf16 products, fp32 sums
    naive = F.conv2d(x.bfloat16().float(), w.bfloat16().float(), b, padding=1)
    assert (split - ref).abs().max() < (naive - ref).abs().max() / 50
    with torch.no_grad(), encoder_precision("bf16", torch.device("cpu")):
        first = base.plain_forward(enc.features[:1], x)
    assert first.dtype == torch.float32 and torch.allclose(first, ref, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("channels_last", [True, False])
def test_max_pool_2x2_equals_max_pool2d(dtype, channels_last):
    from mrnetvlad.models.backbones.base import _is_pool_2x2, max_pool_2x2

    torch.manual_seed(1)
    for h, w in ((8, 6), (7, 9), (3, 5), (2, 2)):
        x = torch.randn(2, 5, h, w).to(dtype)
        x[0, 1, 0, 0] = float("nan")
        x[1, 2, :, :] = float("-inf")
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        want, got = torch.nn.functional.max_pool2d(x, 2, 2), max_pool_2x2(x)
        assert got.shape == want.shape and got.dtype == want.dtype
        assert torch.equal(torch.nan_to_num(got, nan=7.0), torch.nan_to_num(want, nan=7.0)), (h, w)
        assert torch.equal(got.isnan(), want.isnan())
    assert _is_pool_2x2(torch.nn.MaxPool2d(2, 2)) and not _is_pool_2x2(torch.nn.MaxPool2d(2, 2, ceil_mode=True))
    assert not _is_pool_2x2(torch.nn.MaxPool2d(3, 2)) and not _is_pool_2x2(torch.nn.MaxPool2d(2, 1))
