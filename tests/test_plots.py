"""Every plot writes a non-empty PNG of sensible size; bad inputs are clear errors."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.plots import (
    plot_base_resolution_sensitivity,
    plot_cluster_assignments,
    plot_qualitative_grid,
    plot_recall_curves,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _check_png(path, min_w=200, min_h=150):
    assert path.is_file() and path.stat().st_size > 2000
    assert path.read_bytes()[:8] == PNG_MAGIC
    with Image.open(path) as im:
        assert im.width >= min_w and im.height >= min_h
        arr = np.asarray(im.convert("RGB"))
    assert arr.std() > 5  # not a blank canvas
    assert not list(path.parent.glob(f".{path.name}.*"))  # no temp file left behind


def test_recall_curves(tmp_path):
    runs = {"A": {"1": 0.5, "5": 0.7, "10": 0.8}, "B": {str(n): min(1.0, 0.4 + n / 200) for n in range(1, 101)}}
    out = plot_recall_curves(runs, tmp_path / "recall.png", title="t",
                             intervals={"A": {"1": [0.45, 0.55], "5": [0.65, 0.75], "10": [0.75, 0.85]}})
    _check_png(out)
    with pytest.raises(MRNetVLADError, match="no runs"):
        plot_recall_curves({}, tmp_path / "x.png")
    with pytest.raises(MRNetVLADError, match=".png"):
        plot_recall_curves(runs, tmp_path / "x.jpg")


def test_qualitative_grid_with_arrays_and_paths(tmp_path):
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 255, (30, 40, 3), dtype=np.uint8) for _ in range(4)]
    Image.fromarray(imgs[0]).save(tmp_path / "q.png")
    out = plot_qualitative_grid(
        [tmp_path / "q.png", imgs[1]],
        [[imgs[2], imgs[3], imgs[1]], [imgs[0], imgs[2], imgs[3]]],
        [[True, False, False], [False, False, True]],
        tmp_path / "grid.png",
        title="demo",
    )
    _check_png(out)
    with Image.open(out) as im:
        arr = np.asarray(im.convert("RGB")).astype(int)
    green = ((arr[..., 1] > 120) & (arr[..., 0] < 60) & (arr[..., 2] < 100)).sum()
    red = ((arr[..., 0] > 180) & (arr[..., 1] < 60) & (arr[..., 2] < 60)).sum()
    assert green > 100 and red > 100  # both border colours drawn
    with pytest.raises(MRNetVLADError, match="row 0 has 2 images but 1 flags"):
        plot_qualitative_grid([imgs[0]], [[imgs[1], imgs[2]]], [[True]], tmp_path / "bad.png")
    with pytest.raises(MRNetVLADError, match="does not exist"):
        plot_qualitative_grid([tmp_path / "nope.png"], [[imgs[1]]], [[True]], tmp_path / "bad.png")


def test_base_resolution_sensitivity(tmp_path):
    factors = [0.25, 0.5, 0.75, 1.0, 1.25, 1.5]
    out = plot_base_resolution_sensitivity(
        factors, {"BR": [0.3, 0.5, 0.6, 0.62, 0.6, 0.55], "BR+MLR": [0.45, 0.58, 0.66, 0.7, 0.69, 0.66]},
        tmp_path / "sens.png", n=1, dataset="Tokyo 24/7",
    )
    _check_png(out)
    with pytest.raises(MRNetVLADError, match="3 values for 6 scale factors"):
        plot_base_resolution_sensitivity(factors, {"BR": [0.1, 0.2, 0.3]}, tmp_path / "bad.png")


def test_cluster_assignments(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    maps = [rng.integers(0, 16, (h, w)) for h, w in ((8, 10), (4, 5), (2, 3))]
    hist = np.stack([np.bincount(m.ravel(), minlength=16) for m in maps], axis=1)
    out = plot_cluster_assignments(img, maps, tmp_path / "clusters.png", num_clusters=16,
                                   level_names=["l1", "l2", "l3"], level_histograms=hist)
    _check_png(out)
    with pytest.raises(MRNetVLADError, match="expected \\(16, 3\\)"):
        plot_cluster_assignments(img, maps, tmp_path / "bad.png", num_clusters=16, level_histograms=hist[:4])
    with pytest.raises(MRNetVLADError, match="integer"):
        plot_cluster_assignments(img, [np.zeros((2, 2))], tmp_path / "bad.png")
