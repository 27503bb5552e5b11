"""fit-pca: fitted on the training database only, appended to the checkpoint."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mrnetvlad.describe import describe_paths
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.factory import load_checkpoint
from mrnetvlad.models.checkpoint import read_checkpoint, save_checkpoint
from mrnetvlad.models.whitening import fit_pca_whitening
from mrnetvlad.pipelines import fit_pca as fit_pca_pipeline
from mrnetvlad.pipelines import train as train_pipeline
from mrnetvlad.training import pca as pca_module
from test_training_utils import make_tiny_set, tiny_model


def test_pca_fitted_on_training_database_only(tmp_path, monkeypatch):
    train = make_tiny_set(tmp_path / "train", n=5, seed=1)
    test = make_tiny_set(tmp_path / "test", n=5, seed=2)
    model = tiny_model()
    ckpt = tmp_path / "model.pth"
    save_checkpoint(model, ckpt, train_config=json.dumps({"dataset": "TRAINSPEC", "frames": None, "test_scales": "1,2"}),
                    epoch=3)
    asked = []

    def fake_load_split(spec, frames):
        asked.append(spec)
        return {"TRAINSPEC": train, "TESTSPEC": test}[spec]

    described = []
    real_describe = pca_module.describe_paths

    def spy(model, paths, *a, **k):
        described.extend(map(str, paths))
        return real_describe(model, paths, *a, **k)

    monkeypatch.setattr(train_pipeline, "load_split", fake_load_split)
    monkeypatch.setattr(pca_module, "describe_paths", spy)
    res = fit_pca_pipeline.main({"dim": 3, "variants": ["BR", "BR+MLR"]}, ckpt, progress=False)
    assert asked == ["TRAINSPEC"]
    assert set(described) == {str(p) for p in train.database}
    data = read_checkpoint(ckpt)  # weights_only
    assert data["whitening"] == {"BR": [model.pool.output_dim, 3], "BR_MLR": [model.pool.output_dim, 3]}
    assert data["epoch"] == 3 and "train_config" in data  # extras kept
    assert res["dims"] == {"BR": 3, "BR+MLR": 3}
    # the stored projection is the PCA of the training database descriptors (not of the test set)
    raw = real_describe(model, train.database, ["BR"], progress=False)["BR"]
    w, b, _, _ = fit_pca_whitening(raw, 3)
    got_b = data["state_dict"]["whitening.BR.proj.bias"].numpy()
    got_w = data["state_dict"]["whitening.BR.proj.weight"].numpy()
    # eigenvector signs are arbitrary: compare up to sign per component
    sign = np.sign((got_w * w).sum(1))
    assert np.allclose(got_w, w * sign[:, None], atol=1e-4) and np.allclose(got_b, b * sign, atol=1e-4)
    raw_test = real_describe(model, test.database, ["BR"], progress=False)["BR"]
    _, b_test, _, _ = fit_pca_whitening(raw_test, 3)
    assert not np.allclose(np.abs(got_b), np.abs(b_test), atol=1e-3)
    assert torch.is_tensor(data["state_dict"]["whitening.BR_MLR.proj.weight"])


def test_br_mlr_whitening_keeps_the_pyramid_it_was_fitted_on(tmp_path, monkeypatch):
    """A run trained at scales 1 and tested at 1,2 (the shipped pitts30k-l1 preset: 1 and 1-10) had
    its BR+MLR PCA fitted at 1,2 but the checkpoint described BR+MLR at 1: evaluate of it gave
    another R@1 than the run's own test. The model now keeps the pyramid its whitening belongs to."""
    train = make_tiny_set(tmp_path / "train", n=5, seed=1)
    model = tiny_model(scales="1")
    ckpt = tmp_path / "model.pth"
    save_checkpoint(model, ckpt, train_config=json.dumps({"dataset": "T", "frames": None, "test_scales": "1,2"}))
    monkeypatch.setattr(train_pipeline, "load_split", lambda spec, frames: train)
    fit_pca_pipeline.main({"dim": 3, "variants": ["BR", "BR+MLR"]}, ckpt, progress=False)
    fitted = load_checkpoint(ckpt)
    assert fitted.config.scales == "1,2"
    got = describe_paths(fitted, train.database, ["BR+MLR"], progress=False)["BR+MLR"]
    for scales, same in (("1,2", True), ("1", False)):  # described on the pyramid its PCA was fitted on
        with fitted.scales_set_to(scales):
            other = describe_paths(fitted, train.database, ["BR+MLR"], progress=False)["BR+MLR"]
        assert np.allclose(got, other, atol=1e-6) == same, scales
    save_checkpoint(tiny_model(scales="1"), ckpt)  # BR alone: the pyramid is not the whitening's business
    fit_pca_pipeline.main({"dim": 3, "variants": ["BR"], "dataset": "T"}, ckpt, progress=False)
    assert load_checkpoint(ckpt).config.scales == "1"


def test_a_second_fit_into_one_checkpoint_is_refused(tmp_path, monkeypatch):
    """Two fit-pca runs into one checkpoint at once: the second's write dropped the first's PCA."""
    import pytest

    from mrnetvlad.errors import Conflict
    from mrnetvlad.io.locks import update_lock

    train = make_tiny_set(tmp_path / "train", n=5, seed=1)
    ckpt = tmp_path / "model.pth"
    save_checkpoint(tiny_model(), ckpt)
    monkeypatch.setattr(train_pipeline, "load_split", lambda spec, frames: train)
    before = ckpt.read_bytes()
    with update_lock(ckpt, "first"), pytest.raises(Conflict, match="another process is writing into it"):
        fit_pca_pipeline.main({"dim": 3, "variants": ["BR"], "dataset": "T"}, ckpt, progress=False)
    assert ckpt.read_bytes() == before
    fit_pca_pipeline.main({"dim": 3, "variants": ["BR"], "dataset": "T"}, ckpt, tmp_path / "other.pth", progress=False)
    with update_lock(ckpt, "first"):  # the lock is the file's own: after a replace, the new file is locked
        fit_pca_pipeline.main({"dim": 3, "variants": ["BR"], "dataset": "T"}, tmp_path / "other.pth", progress=False)
    fit_pca_pipeline.main({"dim": 3, "variants": ["BR+MLR"], "dataset": "T"}, ckpt, progress=False)
    assert set(read_checkpoint(ckpt)["whitening"]) == {"BR_MLR"} and not list(tmp_path.glob("*.lock"))


def test_fit_pca_on_a_checkpoint_of_an_untrained_run(tmp_path):
    """``train: false`` records its config in best.pth the same way training does (JSON), so
    ``fit-pca`` finds the training set there (it once failed with a traceback)."""
    from PIL import Image

    from mrnetvlad.cli.main import main as cli
    from mrnetvlad.training.clustering import ClusterConfig
    from test_training_utils import tiny_train_config

    rng = np.random.default_rng(0)
    for side in ("q", "d"):
        (tmp_path / side).mkdir()
        for i in range(8):
            Image.fromarray(rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)).save(tmp_path / side / f"{i:03d}.png")
    spec = f"traverses:{tmp_path / 'q'},{tmp_path / 'd'},0"
    conf = tiny_train_config(train=False, dataset=spec, frames=[0, 6], test_scales="1,2", cache_frozen_prefix=False,
                             cluster=ClusterConfig(max_descriptors=200, min_per_image=10, niter=3))
    train_pipeline.main(conf, tmp_path / "run", progress=False)
    best = tmp_path / "run" / "best.pth"
    recorded = train_pipeline.read_train_config(best)
    assert recorded["dataset"] == spec and recorded["frames"] == [0, 6] and recorded["train"] is False
    assert cli(["fit-pca", "--checkpoint", str(best), "--dim", "3"]) == 0
    data = read_checkpoint(best)
    assert data["whitening"] == {"BR": [4 * 512, 3], "BR_MLR": [4 * 512, 3]}
    assert json.loads(data["train_config"]) == recorded  # the record survives the PCA append
    from mrnetvlad.models.fingerprint import model_fingerprint

    assert data["fingerprint"] == model_fingerprint(load_checkpoint(best))  # it kept the pre-PCA one
    # --frames picks rows of the recorded training dataset (it was once replaced by the recorded frames)
    from mrnetvlad.pipelines import fit_pca

    res = fit_pca.main({"frames": [0, 4], "dim": 2, "variants": ["BR"]}, best, tmp_path / "f.pth", progress=False)
    assert res["train_database"] == 4 and res["dataset"] == spec
    # --out over another model (a trained checkpoint) was replaced silently; a re-run of the same is fine
    fit_pca.main({"frames": [0, 4], "dim": 2, "variants": ["BR"]}, best, tmp_path / "f.pth", progress=False)
    before = (tmp_path / "f.pth").read_bytes()
    with pytest.raises(MRNetVLADError, match=r"--out .*f.pth: holds another model \(fingerprint"):
        fit_pca.main({"frames": [0, 3], "dim": 2, "variants": ["BR"]}, best, tmp_path / "f.pth", progress=False)
    assert (tmp_path / "f.pth").read_bytes() == before
    # --scales with no multi-resolution variant to fit is refused, nothing written
    assert cli(["fit-pca", "--checkpoint", str(best), "--variant", "BR", "--scales", "1,2", "--out",
                str(tmp_path / "g.pth")]) == 2
    assert not (tmp_path / "g.pth").exists()


def test_read_train_config_refuses_a_checkpoint_without_one(tmp_path):
    import pytest

    from mrnetvlad.errors import MRNetVLADError

    ckpt = save_checkpoint(tiny_model(), tmp_path / "bare.pth", train_config="{'not': 'json'}")
    with pytest.raises(MRNetVLADError, match="train_config holds no JSON training config"):
        train_pipeline.read_train_config(ckpt)
