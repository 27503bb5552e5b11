"""fit-pca: fitted on the training database only, appended to the checkpoint."""

from __future__ import annotations

import json

import numpy as np
import torch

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
