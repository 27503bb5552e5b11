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
