"""Encoder precision (fp32 / bf16 / auto / int8) and the ONNX export of the whole descriptor."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import warnings

import h5py
import numpy as np
import pytest
import torch

from conftest import write_random_images
from mrnetvlad.cli.main import main as cli
from mrnetvlad.data.images import load_tensor
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.factory import load_model
from mrnetvlad.models import precision as precision_module
from mrnetvlad.models.checkpoint import save_checkpoint
from mrnetvlad.training.clustering import ClusterConfig, build_vocabulary

HAVE_INT8 = all(importlib.util.find_spec(m) for m in ("openvino", "nncf"))


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """ImageNet VGG-16 (the offline weights) with a k-means vocabulary of 4 centres, and its images."""
    root = tmp_path_factory.mktemp("prec")
    images = write_random_images(root / "db", 6, (64, 48), seed=3)
    torch.manual_seed(0)
    model = load_model(weights="auto", config={"num_clusters": 4, "scales": "1,2", "resize": [64, 48]})
    build_vocabulary(model, images, ClusterConfig(), progress=False)
    save_checkpoint(model, root / "m.pth")
    return root / "m.pth", root / "db"


def _read(h5):
    with h5py.File(h5) as fh:
        names = sorted(fh)
        return names, np.stack([fh[n]["global_descriptor"][()] for n in names]), json.loads(fh.attrs["mrnetvlad_config"])


def test_auto_follows_the_hardware(monkeypatch):
    monkeypatch.setattr(precision_module, "cpu_has_native_bf16", lambda: True)
    assert precision_module.resolve_precision("auto", "cpu") == "bf16"
    monkeypatch.setattr(precision_module, "cpu_has_native_bf16", lambda: False)
    assert precision_module.resolve_precision("auto", "cpu") == "fp32"
    assert precision_module.resolve_precision(None) == "fp32"
    with pytest.raises(MRNetVLADError, match="precision: unknown 'fp8'"):
        precision_module.resolve_precision("fp8")


def test_bf16_without_native_support_runs_and_says_so_once(monkeypatch, caplog):
    monkeypatch.setattr(precision_module, "_said", set())
    monkeypatch.setattr(precision_module, "cpu_has_native_bf16", lambda: False)
    with caplog.at_level("WARNING", logger="mrnetvlad"):
        assert precision_module.resolve_precision("bf16", "cpu") == "bf16"
        assert precision_module.resolve_precision("bf16", "cpu") == "bf16"
    said = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(said) == 1 and "no native bf16" in said[0] and "auto picks fp32" in said[0]
    monkeypatch.setattr(precision_module, "_said", set())
    monkeypatch.setattr(precision_module, "cpu_has_native_bf16", lambda: True)
    caplog.clear()
    with caplog.at_level("WARNING", logger="mrnetvlad"):
        assert precision_module.resolve_precision("bf16", "cpu") == "bf16"
    assert not [r for r in caplog.records if r.levelname == "WARNING"]


def test_bf16_encoder_keeps_descriptors_close_and_is_recorded(tiny_checkpoint, tmp_path):
    ckpt, db = tiny_checkpoint
    for prec in ("fp32", "bf16"):
        cli(["extract", str(db), "--checkpoint", str(ckpt), "--variant", "BR+MLR", "--resize", "64x48",
             "--precision", prec, "--out", str(tmp_path / f"{prec}.h5")])
    n32, d32, c32 = _read(tmp_path / "fp32.h5")
    n16, d16, c16 = _read(tmp_path / "bf16.h5")
    assert n32 == n16 and c32["precision"] == "fp32" and c16["precision"] == "bf16"
    cos = (d32 * d16).sum(1)
    assert cos.min() > 0.999 and not np.allclose(d32, d16, atol=1e-7)  # bf16 really ran


def test_onnx_export_matches_extract(tiny_checkpoint, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    ckpt, db = tiny_checkpoint
    out = tmp_path / "m.onnx"
    cli(["export", "--checkpoint", str(ckpt), "--format", "onnx", "--variant", "BR+MLR", "--resize", "64x48", "--out", str(out)])
    cli(["extract", str(db), "--checkpoint", str(ckpt), "--variant", "BR+MLR", "--resize", "64x48", "--out", str(tmp_path / "x.h5")])
    names, ref, _ = _read(tmp_path / "x.h5")
    from mrnetvlad.data.images import load_tensor

    batch = torch.stack([load_tensor(db / n, [64, 48]) for n in names]).numpy()
    session = ort.InferenceSession(str(out))
    got = session.run(None, {"images": batch})[0]  # one batch of 6 (dynamic batch axis)
    assert got.shape == ref.shape and np.abs(got - ref).max() <= 1e-4
    got1 = session.run(None, {"images": batch[:1]})[0]
    assert np.abs(got1 - ref[:1]).max() <= 1e-4
    # the graph says where it came from (a graph beside a refitted checkpoint looked fresh)
    meta = session.get_modelmeta().custom_metadata_map
    with h5py.File(tmp_path / "x.h5") as fh:
        made = fh.attrs["mrnetvlad_fingerprint"]
    assert meta["mrnetvlad.fingerprint.BR+MLR"] == made and meta["mrnetvlad.checkpoint"] == str(ckpt.resolve())
    assert (meta["mrnetvlad.variant"], meta["mrnetvlad.size"]) == ("BR+MLR", "64x48") and "mrnetvlad.fingerprint.BR" in meta


def test_export_refuses_what_it_cannot(tiny_checkpoint, tmp_path, capsys):
    ckpt, _ = tiny_checkpoint
    assert cli(["export", "--checkpoint", str(ckpt), "--variant", "BR", "--resize", "none", "--out", str(tmp_path / "a.onnx")]) == 2
    assert "resize: an exported graph has a fixed input size" in capsys.readouterr().err
    assert not (tmp_path / "a.onnx").exists()
    from mrnetvlad.pipelines.export import main as export_main

    with pytest.raises(MRNetVLADError, match="checkpoint: export needs a fitted model"):  # the API as the CLI
        export_main({"resize": "64x48"}, tmp_path / "a.onnx")
    assert not (tmp_path / "a.onnx").exists()


def test_int8_missing_graph_names_the_command(tiny_checkpoint, tmp_path, capsys):
    ckpt, db = tiny_checkpoint
    assert cli(["extract", str(db), "--checkpoint", str(ckpt), "--resize", "64x48", "--precision", "int8",
                "--out", str(tmp_path / "q.h5")]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "no int8 graph" in err and "mrnetvlad export --checkpoint" in err and "--int8-calibration" in err
    assert not (tmp_path / "q.h5").exists()


@pytest.mark.skipif(not HAVE_INT8 and not os.environ.get("CI"), reason="OpenVINO/NNCF not installed (pip install 'mrnetvlad[int8]')")
def test_int8_graph_runs_where_present(tiny_checkpoint, tmp_path, capfd):
    ckpt, db = tiny_checkpoint
    old = os.umask(0o077)  # a private export: OpenVINO wrote its cache blobs 0440 whatever the umask
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            cli(["export", "--checkpoint", str(ckpt), "--variant", "BR", "--resize", "64x48", "--int8-calibration",
                 str(db)])
    finally:
        os.umask(old)
    blobs = [p for p in (ckpt.parent / "m.BR.64x48.int8.cache").iterdir() if p.is_file()]
    assert blobs and all(p.stat().st_mode & 0o077 == 0 for p in blobs), [oct(p.stat().st_mode) for p in blobs]
    out, err = capfd.readouterr()
    assert "INFO:nncf" not in out + err  # NNCF's line per unquantised op is not the user's business
    assert "━" not in out + err and "Statistics collection" not in out + err  # nor its progress bars in a log
    # the tracer's shape-check warnings: constant at the exported size
    assert not [w for w in caught if issubclass(w.category, torch.jit.TracerWarning)]
    assert (ckpt.parent / "m.BR.64x48.int8.xml").is_file() and (ckpt.parent / "m.BR.64x48.int8.bin").is_file()
    for prec in ("fp32", "int8"):
        cli(["extract", str(db), "--checkpoint", str(ckpt), "--resize", "64x48", "--precision", prec,
             "--out", str(tmp_path / f"{prec}.h5")])
    _, d32, _ = _read(tmp_path / "fp32.h5")
    _, d8, c8 = _read(tmp_path / "int8.h5")
    assert c8["precision"] == "int8"
    assert (d32 * d8).sum(1).min() > 0.9 and not np.allclose(d32, d8, atol=1e-6)
    assert any((ckpt.parent / "m.BR.64x48.int8.cache").iterdir())  # compiled once by export


@pytest.mark.skipif(not HAVE_INT8 and not os.environ.get("CI"), reason="OpenVINO/NNCF not installed (pip install 'mrnetvlad[int8]')")
def test_int8_graph_of_another_model_is_refused(tiny_checkpoint, tmp_path, capsys):
    """A checkpoint re-fitted after its int8 export (or other --scales) is never silently
    described by the old graph."""
    ckpt, db = tiny_checkpoint
    own = tmp_path / "m.pth"
    shutil.copy(ckpt, own)
    cli(["export", "--checkpoint", str(own), "--variant", "BR+MLR", "--resize", "64x48", "--int8-calibration", str(db)])
    args = ["extract", str(db), "--checkpoint", str(own), "--variant", "BR+MLR", "--resize", "64x48", "--precision", "int8"]
    assert cli([*args, "--out", str(tmp_path / "a.h5")]) == 0
    # the BR+MLR graph also outputs BR: both variants from one pass, no BR graph needed
    images = torch.stack([load_tensor(p, (64, 48)) for p in sorted(db.iterdir())])
    model = load_model(checkpoint=own, config={"resize": [64, 48]})
    exact = model.describe_batch(images, ("BR", "BR+MLR"))
    model.set_precision("int8", own)
    both = model.describe_batch(images, ("BR", "BR+MLR"))
    assert not (tmp_path / "m.BR.64x48.int8.xml").exists() and len(model.int8.compiled) == 1
    for v in ("BR", "BR+MLR"):
        assert both[v].shape == exact[v].shape and (both[v] * exact[v]).sum(1).min() > 0.9
    # BR alone, with only the BR+MLR graph exported: its BR output
    assert torch.equal(model.describe_batch(images, ("BR",))["BR"], both["BR"])
    assert cli([*args, "--scales", "1", "--out", str(tmp_path / "b.h5")]) == 2
    assert "was exported from another model" in capsys.readouterr().err
    model = load_model(checkpoint=own)
    with torch.no_grad():
        model.pool.centroids.mul_(1.01)  # "trained further", saved over the same file
    save_checkpoint(model, own)
    assert cli([*args, "--out", str(tmp_path / "c.h5")]) == 2
    err = capsys.readouterr().err
    assert "was exported from another model" in err and "export it again" in err
    assert not (tmp_path / "b.h5").exists() and not (tmp_path / "c.h5").exists()


def test_gem_baseline_pools_the_encoder_in_the_asked_precision(tmp_path):
    """``evaluate --method gem --precision bf16`` runs the encoder in bf16 and says so in its info;
    a method without an encoder (HOG) refuses a precision that would change nothing."""
    from mrnetvlad.data.dataset import Dataset
    from mrnetvlad.pipelines.evaluate import EvaluateConfig, method_descriptors
    from mrnetvlad.pipelines.methods import run_baseline, uses_encoder

    imgs = write_random_images(tmp_path / "im", 3, (64, 48), seed=5)
    ds = Dataset("tiny", imgs[:1], imgs, [np.array([0])])
    out = {}
    for prec in ("fp32", "bf16"):
        conf = EvaluateConfig(dataset="tiny", method="gem", weights="random", resize="64x48", precision=prec)
        torch.manual_seed(0)
        out[prec] = run_baseline("gem", ds, conf, top_k=3, progress=False)
        assert out[prec].info["precision"] == prec
    cos = (out["fp32"].database * out["bf16"].database).sum(1)
    assert cos.min() > 0.99 and not np.allclose(out["fp32"].database, out["bf16"].database, atol=1e-6)  # bf16 really ran
    assert uses_encoder("gem") and not uses_encoder("hog")
    with pytest.raises(MRNetVLADError, match="precision: hog runs no encoder"):
        method_descriptors(ds, EvaluateConfig(dataset="tiny", method="hog", resize="64x48", precision="bf16"), False)
