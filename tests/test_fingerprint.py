"""The model fingerprint: same model -> same hash, any descriptor-deciding change -> another."""

from __future__ import annotations

import pytest
import torch

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.fingerprint import check_same_model, model_fingerprint
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.models.whitening import PCAWhitening


def _model(seed: int = 0, **kw) -> MRNetVLAD:
    torch.manual_seed(seed)
    return MRNetVLAD({"num_clusters": 4, "scales": "1,2", "resize": [64, 48], **kw})


def test_same_state_same_fingerprint_and_changes_differ():
    base = model_fingerprint(_model())
    assert base == model_fingerprint(_model()) and len(base) == 16
    assert model_fingerprint(_model(seed=1)) != base  # other weights / vocabulary
    assert model_fingerprint(_model(resize=[32, 24])) != base
    assert model_fingerprint(_model(scales="1,3")) != base
    model = _model()
    with torch.no_grad():
        model.pool.centroids.add_(1e-3)
    assert model_fingerprint(model) != base


def test_variant_and_its_pca():
    model = _model()
    br, mlr = model_fingerprint(model, "BR"), model_fingerprint(model, "BR+MLR")
    assert br != mlr
    model.set_whitening("BR+MLR", PCAWhitening(model.pool.output_dim, 3))
    assert model_fingerprint(model, "BR") == br and model_fingerprint(model, "BR+MLR") != mlr


def test_check_same_model_messages():
    check_same_model("a", "a", "q.h5", "db.h5")
    with pytest.raises(MRNetVLADError, match="q.h5 and db.h5: made by different models"):
        check_same_model("a", "b", "q.h5", "db.h5")
    with pytest.raises(MRNetVLADError, match="db.h5: carries no model fingerprint"):
        check_same_model("a", None, "q.h5", "db.h5")


def test_remembered_fingerprint_follows_every_change():
    """The fingerprint is remembered on the model, never past a change of its tensors."""
    model = _model()
    first = model_fingerprint(model, "BR")
    assert model_fingerprint(model, "BR") == first
    with torch.no_grad():
        model.encoder.features[0].weight[0, 0, 0, 0] += 1.0  # in place
    changed = model_fingerprint(model, "BR")
    assert changed != first
    model.encoder.features[0].weight.data = model.encoder.features[0].weight.data * 2  # data replaced
    assert model_fingerprint(model, "BR") not in (first, changed)
    fits = []
    for seed in range(3):  # replaced modules, old ones freed: memory may be reused
        model.set_whitening("BR", PCAWhitening(model.pool.output_dim, 3))
        with torch.no_grad():
            model.whitening["BR"].proj.weight.normal_(generator=torch.Generator().manual_seed(seed))
        fits.append(model_fingerprint(model, "BR"))
    assert len(set(fits)) == 3
    assert [model_fingerprint(model, "BR") for _ in range(2)] == [fits[-1]] * 2
