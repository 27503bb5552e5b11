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
    speed = next(r for r in doc["results"] if r["id"] == "P1-speedup")
    assert speed["details"]["vs_loop_reusing_buffer"]["max_abs_diff_to_oracle"] < 1e-5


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


def test_peak_rss_is_the_processes_own(tmp_path: Path) -> None:
    import subprocess
    import sys

    import numpy as np

    # a parent holding 1 GB starts a child that only imports the package (~0.25 GB): ru_maxrss
    # (carried across fork + exec on Linux) would report >= 1 GB for the child
    held = np.ones(1_000_000_000 // 8)
    code = "from mrnetvlad import bench; print(bench.peak_rss_bytes())"
    child = int(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert held.sum() > 0
    assert 10_000_000 < child < 700_000_000
    # and it does see this process's own allocation
    assert bench.peak_rss_bytes() >= held.nbytes
