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
