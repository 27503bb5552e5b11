"""The nordland64-smoke preset: train -> fit-pca -> evaluate on real frames, via the CLI."""

from __future__ import annotations

import json

import pytest

from mrnetvlad.cli.main import main


@pytest.mark.slow
@pytest.mark.realdata
def test_nordland64_smoke_chain(data_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("MRNETVLAD_DATA", str(data_dir))
    assert main(["train", "--preset", "nordland64-smoke", "--out", str(tmp_path), "--no-progress"]) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    assert set(res["test"]) == {"BR", "BR+MLR"}
    for v in res["test"].values():
        assert 0.0 <= v["recalls"]["1"] <= v["recalls"]["5"] <= 1.0
        assert set(v["intervals"]) == {"1", "5", "10"}
    assert res["test"]["BR"]["recalls"]["5"] > 5 / 20  # well above chance (5 of 20 places)
    from mrnetvlad.models.checkpoint import read_checkpoint

    ckpt = read_checkpoint(tmp_path / "best.pth")
    assert set(ckpt["whitening"]) == {"BR", "BR_MLR"}
    from mrnetvlad.factory import load_checkpoint
    from mrnetvlad.models.fingerprint import model_fingerprint

    best = load_checkpoint(tmp_path / "best.pth")  # the test's model is what the checkpoint describes (it was null)
    assert {v: e["fingerprint"] for v, e in res["test"].items()} == {v: model_fingerprint(best, v) for v in res["test"]}
    assert len(res["history"]) == 2
    assert all(0.0 <= v["auc_pr"] <= 1.0 and "pr_curve" in v for v in res["test"].values())  # as evaluate's entries
    # a finished run resumed at its own epoch count trained nothing, then refitted best.pth's PCA
    # (in another precision) and replaced results.json: refused, both untouched
    before = {f: (tmp_path / f).read_bytes() for f in ("best.pth", "results.json")}
    assert main(["train", "--resume", str(tmp_path), "--epochs", "2", "--precision", "bf16", "--no-progress"]) == 2
    assert {f: (tmp_path / f).read_bytes() for f in before} == before
