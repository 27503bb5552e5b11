"""Figures that need the model: resolution sensitivity and cluster-assignment maps."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from mrnetvlad.cli.main import main as cli


@pytest.fixture()
def tiny_vprbench(tmp_path):
    rng = np.random.default_rng(0)
    root = tmp_path / "vpr"
    for side in ("query", "ref"):
        (root / side).mkdir(parents=True)
    for i in range(6):
        scene = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        Image.fromarray(scene).save(root / "ref" / f"{i:03d}.png")
        noisy = np.clip(scene.astype(int) + rng.integers(-20, 20, scene.shape), 0, 255).astype(np.uint8)
        Image.fromarray(noisy).save(root / "query" / f"{i:03d}.png")
    gt = np.empty((6, 2), dtype=object)
    for i in range(6):
        gt[i, 0], gt[i, 1] = i, [i]
    np.save(root / "ground_truth_new.npy", gt, allow_pickle=True)
    return root


def test_resolution_sensitivity_plot(tiny_vprbench, tmp_path, capsys):
    out = tmp_path / "sens.png"
    code = cli(["plot", "resolution", "--dataset", f"vprbench:{tiny_vprbench}", "--resize", "64x48",
                "--factors", "0.75,1", "--weights", "random", "--out", str(out)])
    assert code == 0
    assert out.read_bytes()[:4] == b"\x89PNG" and out.stat().st_size > 5000
    res = json.loads(out.with_suffix(".json").read_text())
    assert res["factors"] == [0.75, 1.0] and res["sizes"] == [[48, 36], [64, 48]]
    assert set(res["recall_at_1"]) == {"BR", "BR+MLR"}
    assert all(len(v) == 2 and all(0 <= x <= 1 for x in v) for v in res["recall_at_1"].values())
    assert cli(["plot", "resolution", "--dataset", f"vprbench:{tiny_vprbench}", "--factors", "a,b",
                "--out", str(tmp_path / "x.png")]) == 2


def test_cluster_assignment_plot(tiny_vprbench, tmp_path):
    out = tmp_path / "clusters.png"
    code = cli(["plot", "clusters", str(tiny_vprbench / "query" / "000.png"), "--database", str(tiny_vprbench / "ref"),
                "--resize", "64x48", "--scales", "1,2", "--weights", "random", "--out", str(out)])
    assert code == 0
    assert out.read_bytes()[:4] == b"\x89PNG" and out.stat().st_size > 5000
    assert cli(["plot", "clusters", str(tiny_vprbench / "query" / "000.png"), "--weights", "random",
                "--resize", "64x48", "--scales", "1,2", "--out", str(tmp_path / "y.png")]) == 2


def test_cluster_plot_refuses_a_database_beside_a_fitted_checkpoint(tiny_vprbench, tmp_path, capsys):
    """The checkpoint's vocabulary is drawn: a --database to fit one was once dropped without a word."""
    from tests.maps_fixtures import tiny_checkpoint

    ckpt = tiny_checkpoint(tmp_path / "ck.pth", sorted((tiny_vprbench / "ref").glob("*.png")))
    argv = ["plot", "clusters", str(tiny_vprbench / "query" / "000.png"), "--checkpoint", str(ckpt), "--resize", "64x48"]
    assert cli([*argv, "--database", str(tiny_vprbench / "ref"), "--out", str(tmp_path / "c.png")]) == 2
    assert "ck.pth holds its vocabulary, so --database is not used" in capsys.readouterr().err
    assert not (tmp_path / "c.png").exists()
    assert cli([*argv, "--out", str(tmp_path / "c.png")]) == 0 and (tmp_path / "c.png").is_file()
