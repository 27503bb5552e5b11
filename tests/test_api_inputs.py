"""The Python API's inputs: what a user hands ``load_model``, the model, ``describe_paths``,
datasets, configs, baselines and checkpoints, each refused in one line where it gave a silently
wrong result or a raw traceback (found by a newcomer's probe of the API)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from mrnetvlad import describe_paths, load_model
from mrnetvlad.baselines import get_method
from mrnetvlad.config import from_dict
from mrnetvlad.data.dataset import Dataset
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.recall import recall_at_n
from mrnetvlad.models.checkpoint import save_checkpoint
from mrnetvlad.models.config import ModelConfig
from mrnetvlad.models.preprocessing import CAFFE, PreprocessingConfig
from mrnetvlad.pipelines.common import ensure_vocabulary
from mrnetvlad.training.trainer import TrainerConfig
from tests.conftest import write_random_images

SMALL = {"num_clusters": 4, "scales": "1,2", "resize": [64, 48]}


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("api")
    paths = write_random_images(root / "imgs", 6)
    torch.manual_seed(0)
    model = load_model(weights="random", config=SMALL)
    kept = ensure_vocabulary(model, paths, keep_levels=True, progress=False)
    return {"root": root, "paths": paths, "model": model, "kept": kept,
            "ckpt": save_checkpoint(model, root / "m.pth")}


def test_model_inputs(world) -> None:
    """No vocabulary: descriptors of random centres (two models of one weights 0.77 apart) are
    refused; a uint8 batch (0..255 normalised as 0..1) and a numpy array too; float64 is read."""
    fresh = load_model(weights="random", config=SMALL)
    x = torch.rand(1, 3, 48, 64)
    for call in (lambda: fresh(x), lambda: describe_paths(fresh, world["paths"][:1], progress=False)):
        with pytest.raises(MRNetVLADError, match="vocabulary: this model has none yet"):
            call()
    m = world["model"]
    assert not m.training  # load_model gives eval mode: batch-norm statistics stay put
    with pytest.raises(MRNetVLADError, match="expected float RGB values in \\[0, 1\\], got uint8"):
        m((x * 255).to(torch.uint8))
    with pytest.raises(MRNetVLADError, match="expected a torch tensor"):
        m(x.numpy())
    with torch.inference_mode():
        assert torch.allclose(m(x.double()), m(x), atol=1e-6)
    # a float batch of 0..255 (cosine 0.76 to the right descriptor) and NaN (an all-NaN one): refused
    with pytest.raises(MRNetVLADError, match=r"expected RGB values in \[0, 1\], got values in .*divide it by 255"):
        m(x * 255)
    with pytest.raises(MRNetVLADError, match="got NaN or inf values"):
        m(torch.full_like(x, float("nan")))
    with pytest.raises(MRNetVLADError, match="normalised already"):  # "divide by 255" then passed, cosine 0.11
        m((x - 0.45) / 0.226)


def test_describe_paths_arguments(world) -> None:
    m, paths = world["model"], world["paths"]
    for kwargs, msg in (({"paths": str(paths[0])}, "expected a list of image files"),
                        ({"paths": paths, "variants": "BR"}, "expected a list such as \\['BR'\\]"),
                        ({"paths": paths, "dtype": np.int32}, "expected a floating type"),
                        ({"paths": paths[::-1], "encoded": world["kept"]}, "feature maps given are of 6 other"),
                        ({"paths": None}, "paths: expected a list of image files, got NoneType"),
                        ({"paths": [paths[0], np.zeros((4, 4, 3))]}, r"paths\[1\]: expected an image file's path, got ndarray")):
        with pytest.raises(MRNetVLADError, match=msg):
            describe_paths(m, progress=False, **{"variants": ["BR"], **kwargs})
    kept = describe_paths(m, paths, ["BR"], encoded=world["kept"], progress=False)["BR"]
    np.testing.assert_allclose(kept, describe_paths(m, paths, ["BR"], progress=False)["BR"], atol=1e-5)


def test_load_model_settings(world) -> None:
    """A checkpoint's fixed fields asked otherwise were dropped without a word; a config object
    was shared by every model built from it; asked preprocessing was replaced by the weights'."""
    ckpt = world["ckpt"]
    for config, msg in (({"spc_regions": "paper"}, "holds spc_regions='cover'"), ({"foo": 1}, "config.foo: unknown"),
                        ({"preprocessing": CAFFE.to_dict()}, "holds preprocessing=")):
        with pytest.raises(MRNetVLADError, match=msg):
            load_model(checkpoint=ckpt, config=config)
    assert load_model(checkpoint=ckpt, config={"scales": "1,2,3", "spc_regions": "cover"}).pyramid.factors == (1, 2, 3)
    assert load_model(checkpoint=ckpt, config={"weights": "auto", "weights_resolved": "x"}).config.weights == "random"
    cfg = ModelConfig(**SMALL)
    a, b = load_model(weights="random", config=cfg), load_model(weights="random", config=cfg)
    a.set_scales("1,2,3")
    assert b.pyramid.factors == (1, 2) and b.config.scales == "1,2" and cfg.scales == "1,2" and cfg.encoder_dim is None
    with pytest.raises(MRNetVLADError, match="config.preprocessing: the weights"):
        load_model(weights="random", config={**SMALL, "preprocessing": CAFFE.to_dict()})
    with pytest.raises(MRNetVLADError, match="is a folder, expected a checkpoint file"):
        load_model(checkpoint=world["root"])
    if not torch.cuda.is_available():
        with pytest.raises(MRNetVLADError, match="no CUDA device"):
            load_model(checkpoint=ckpt, device="cuda")
    with pytest.raises(MRNetVLADError, match="device: unknown 'gpu0'"):
        load_model(checkpoint=ckpt, device="gpu0")


def test_config_values() -> None:
    """NaN and inf in integer fields were tracebacks; numpy integers are plain ints; resize is
    read as WxH or 'none' as well as [W, H]; a zero scale made every image one descriptor."""
    for value in (float("nan"), float("inf")):
        with pytest.raises(MRNetVLADError, match="num_clusters: expected an integer"):
            from_dict(ModelConfig, {"num_clusters": value})
    assert type(from_dict(ModelConfig, {"num_clusters": np.int64(8)}).num_clusters) is int
    for resize, want in (("160x120", [160, 120]), ("none", None), ([80, 60], [80, 60])):
        conf = from_dict(ModelConfig, {"resize": resize})
        conf.validate()
        assert conf.resize == want
    with pytest.raises(MRNetVLADError, match="preprocessing.scale: expected a finite number > 0"):
        from_dict(ModelConfig, {"preprocessing": {"scale": 0.0}}).validate()
    with pytest.raises(MRNetVLADError, match="preprocessing.mean\\[\\]: expected a number, got nan"):
        from_dict(ModelConfig, {"preprocessing": {"mean": [float("nan")] * 3}})
    with pytest.raises(MRNetVLADError, match="must be finite"):
        PreprocessingConfig(mean=[float("nan")] * 3).validate()
    for field, value in (("momentum", -1.0), ("weight_decay", -1.0), ("lr_gamma", 0.0), ("lr", float("nan"))):
        with pytest.raises(MRNetVLADError, match=f"{field}: expected a finite number"):
            TrainerConfig(**{field: value}).validate()


def test_ground_truth_indices() -> None:
    """A boolean mask became indices 0 and 1 (the true match at 2 was lost); 1.5 became 1."""
    with pytest.raises(MRNetVLADError, match="positives of query 0: a boolean mask"):
        Dataset(name="x", queries=["q"], database=["d0", "d1", "d2"], positives=[np.array([False, False, True])])
    with pytest.raises(MRNetVLADError, match="expected integer database indices"):
        recall_at_n(np.array([[2, 0, 1]]), [np.array([1.5])], [1])
    assert recall_at_n(np.array([[2, 0, 1]]), [np.array([2.0])], [1]) == {"1": 1.0}


def test_baselines_and_checkpoints(world, tmp_path: Path) -> None:
    """Baseline configs are typed ({"whiten": "no"} was true); GeM given a model pools with its
    normalisation (torchvision's was used for any encoder); a checkpoint its loader refuses
    (a numpy extra) is not written over a good one; a missing image is one line."""
    with pytest.raises(MRNetVLADError, match="densevlad config: whiten: expected true/false"):
        get_method("densevlad", conf={"whiten": "no"})
    m = world["model"]
    gem = get_method("gem", encoder=m)
    assert gem.normalize is m.normalize_input and gem.conf.feature_dim == m.encoder.out_dim
    path = save_checkpoint(m, tmp_path / "c.pth")
    good = path.read_bytes()
    for extra in ({"extra_info": np.zeros(3)}, {"note": Path("x")}):
        with pytest.raises(MRNetVLADError, match="which a safe load refuses"):
            save_checkpoint(m, path, **extra)
    assert path.read_bytes() == good and sorted(p.name for p in tmp_path.iterdir()) == ["c.pth"]
    fresh = load_model(weights="random", config=SMALL)
    with pytest.raises(MRNetVLADError, match="nope.png does not exist"):
        ensure_vocabulary(fresh, [*world["paths"][:3], tmp_path / "nope.png"], progress=False)


def test_training_settings_and_caches(world, tmp_path: Path) -> None:
    """Training settings refused before any work (patience 0 trained nothing and reported success;
    queries_per_epoch -3 trained on all but 3; an infinite margin wrote "Infinity" into the
    history); the prefix cache keyed on its files (images replaced in place were read from it);
    an in-place rewrite keeps the checkpoint's mode (fit-pca made a 0600 model 0644)."""
    import os

    from mrnetvlad.pipelines.train import TrainConfig, load_split
    from mrnetvlad.training.feature_cache import PrefixCache
    from mrnetvlad.training.mining import MiningConfig
    from tests.conftest import write_random_images as write

    for field, value in (("patience", 0), ("queries_per_epoch", -3)):
        with pytest.raises(MRNetVLADError, match=f"{field}: expected >= 1"):
            TrainerConfig(**{field: value}).validate()
    with pytest.raises(MRNetVLADError, match="mining.margin: expected a finite number"):
        MiningConfig(margin=float("inf")).validate()
    for kwargs, msg in (({"recall_ns": [0, 5]}, "recall_ns: expected N values >= 1"),
                        ({"num_threads": -2}, "num_threads: expected >= 1")):
        with pytest.raises(MRNetVLADError, match=msg):
            TrainConfig(**kwargs).validate()
    with pytest.raises(MRNetVLADError, match="the step must be >= 1"):
        load_split("corridor", [0, 10, 0])
    paths = write(tmp_path / "p", 2)
    m = world["model"]
    before = PrefixCache(paths, [64, 48]).key(m)
    write(tmp_path / "p", 2, size=(32, 24), seed=7)  # the same names, other images
    assert PrefixCache(paths, [64, 48]).key(m) != before
    ckpt = save_checkpoint(m, tmp_path / "c.pth")
    os.chmod(ckpt, 0o600)
    old = os.umask(0o022)
    try:
        save_checkpoint(m, ckpt)  # written again: keeps its own mode, as open() would
        assert ckpt.stat().st_mode & 0o777 == 0o600
        assert save_checkpoint(m, tmp_path / "new.pth").stat().st_mode & 0o777 == 0o644  # a new file: the umask's
    finally:
        os.umask(old)
