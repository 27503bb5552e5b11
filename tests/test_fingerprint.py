"""The model fingerprint: same model -> same hash, any descriptor-deciding change -> another."""

from __future__ import annotations

import sqlite3
import time

import pytest
import torch

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.factory import load_checkpoint
from mrnetvlad.io import file_cache
from mrnetvlad.models import fingerprint
from mrnetvlad.models.checkpoint import save_checkpoint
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


def test_a_pyramid_is_hashed_as_spelled_so_recorded_files_keep_their_identity(tmp_path):
    """One spelling for '1,2,3' and '1-3' changed the fingerprint of every map and checkpoint an
    earlier release recorded with the other: they were refused as "the model file was replaced"."""

    for spelling in ("1,2,3", "1-3"):
        model = _model(scales=spelling)
        ckpt = save_checkpoint(model, tmp_path / f"{spelling}.pth")
        loaded = load_checkpoint(ckpt)
        assert loaded.config.scales == spelling
        assert model_fingerprint(loaded, "BR+MLR") == model_fingerprint(model, "BR+MLR")
    assert _model(scales=3).config.scales == "1-3"  # a config's number L: the levels 1..L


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


def _counting_digest(monkeypatch) -> list:
    calls: list = []
    real = fingerprint._tensor_digest
    monkeypatch.setattr(fingerprint, "_tensor_digest", lambda state: calls.append(1) or real(state))
    return calls


def test_checkpoint_digest_is_cached_across_loads_until_the_file_changes(tmp_path, monkeypatch):
    monkeypatch.setenv(file_cache.ENV, str(tmp_path / "cache"))
    models = [_model(), _model(seed=1)]
    for m in models:
        m.set_whitening("BR+MLR", PCAWhitening(m.pool.output_dim, 3))
    path, other = (save_checkpoint(m, tmp_path / f"{i}.pth") for i, m in enumerate(models))
    calls = _counting_digest(monkeypatch)
    first = model_fingerprint(load_checkpoint(path), "BR")
    assert len(calls) == 1
    assert model_fingerprint(load_checkpoint(path), "BR") == first and len(calls) == 1  # a new model: from the cache
    assert model_fingerprint(load_checkpoint(path, {"resize": [32, 24]}), "BR") not in (first,)  # settings still count
    assert len(calls) == 1
    model_fingerprint(load_checkpoint(path), "BR+MLR")  # another set of tensors (its PCA): hashed
    assert len(calls) == 2
    changed = load_checkpoint(path)
    with torch.no_grad():
        changed.pool.centroids.add_(1e-3)
    assert model_fingerprint(changed, "BR") != first and len(calls) == 3
    assert model_fingerprint(load_checkpoint(path), "BR") == first and len(calls) == 3  # the cache kept the file's
    # the same file overwritten in place by another model of the same size (same inode)
    before = file_cache.file_identity(path)
    assert path.stat().st_size == other.stat().st_size
    time.sleep(0.05)  # past the file system's timestamp granularity
    with open(path, "r+b") as fh:
        fh.write(other.read_bytes())
    assert file_cache.file_identity(path) != before
    rewritten = model_fingerprint(load_checkpoint(path), "BR")
    assert len(calls) == 4
    # entries of deleted files are dropped at the next write
    gone = save_checkpoint(_model(seed=2), tmp_path / "gone.pth")
    model_fingerprint(load_checkpoint(gone), "BR")
    gone.unlink()
    model_fingerprint(load_checkpoint(other), "BR")
    paths = {p for (p,) in sqlite3.connect(tmp_path / "cache" / file_cache.FILE).execute("SELECT path FROM digests")}
    assert paths == {str(path.resolve()), str(other.resolve())}
    assert len(calls) == 7  # save_checkpoint hashes the new model, its load and the other file are hashed
    monkeypatch.setenv(file_cache.ENV, "off")
    assert rewritten == model_fingerprint(load_checkpoint(other), "BR") != first
    assert len(calls) == 8 and not (tmp_path / "off").exists()


@pytest.mark.parametrize("broken", ["a file in the way", "not a database"])
def test_unusable_digest_cache_is_skipped(tmp_path, monkeypatch, broken):
    path = save_checkpoint(_model(), tmp_path / "m.pth")
    truth = model_fingerprint(_model(), "BR")
    folder = tmp_path / "cache"
    if broken == "a file in the way":
        folder.write_text("x")
    else:
        folder.mkdir()
        (folder / file_cache.FILE).write_bytes(b"garbage" * 100)
    monkeypatch.setenv(file_cache.ENV, str(folder))
    assert model_fingerprint(load_checkpoint(path), "BR") == truth
    assert model_fingerprint(load_checkpoint(path), "BR") == truth
