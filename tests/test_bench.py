"""Smoke test of the benchmark suite: smallest sizes, complete JSON. Never asserts timings."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mrnetvlad import bench

EXPECTED_IDS = {"P1-speedup", "P1-floor", "P1-memory", "P1-diff", "P2", "P3", "P4", "P5-qps", "P5-recall", "P6"}


@pytest.mark.realdata
def test_bench_smoke_json_complete(tmp_path: Path, data_dir: Path) -> None:
    out = tmp_path / "bench.json"
    assert bench.main(["--smoke", "--device", "cpu", "--weights", "random", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    for key in ("cpu", "cores", "torch", "device"):
        assert key in doc["machine"]
    assert doc["mode"] == "smoke" and doc["reduced_sizes"] is True
    assert {r["id"] for r in doc["results"]} == EXPECTED_IDS
    for r in doc["results"]:
        for key in ("measured", "target", "pass"):
            assert key in r, (r["id"], key)
        assert isinstance(r["pass"], bool)
        assert isinstance(r["measured"], float)


def test_gaussian_like_matches_mean_and_covariance() -> None:
    import numpy as np

    rng = np.random.default_rng(1)
    real = rng.standard_normal((500, 6)).astype(np.float32) @ np.diag([3, 2, 1, 0.5, 0.2, 0.1]).astype(np.float32)
    real += np.array([4, 0, 0, 0, 0, 0], dtype=np.float32)
    real /= np.linalg.norm(real, axis=1, keepdims=True)
    fake = bench.gaussian_like(real, 40_000, seed=0, chunk=7000)
    assert fake.shape == (40_000, 6) and fake.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(fake, axis=1), 1.0, atol=1e-5)
    # the draws follow N(mean, cov) before they are normalised: the mean direction survives and
    # the spread across it is ordered like the real one (a shuffled covariance would fail this)
    assert np.abs(fake.mean(0) - real.mean(0)).max() < 0.05
    assert np.argsort(fake[:, 1:].std(0)).tolist() == np.argsort(real[:, 1:].std(0)).tolist() == [4, 3, 2, 1, 0]
