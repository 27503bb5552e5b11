"""The benchmark suite (``python -m benchmarks``): its helpers, and a smoke run at the smallest
sizes that checks the JSON is complete. Never asserts timings."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from benchmarks import p1_aggregation, p4_memory, p5_index, suite
from mrnetvlad.models.netvlad import MultiResNetVLAD
from mrnetvlad.models.reference import reference_mrnetvlad

REPO_ROOT = Path(__file__).resolve().parents[1]
# every target id each module declares (P2 reports one entry per size under one id)
EXPECTED_IDS = {tid for module in suite.MODULES.values() for tid in module.TARGETS}


@pytest.mark.realdata
def test_bench_smoke_json_complete(tmp_path: Path, data_dir: Path) -> None:
    out = tmp_path / "bench.json"
    assert suite.main(["--smoke", "--device", "cpu", "--weights", "random", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    for key in ("cpu", "cores", "torch", "device"):
        assert key in doc["machine"]
    assert doc["mode"] == "smoke" and doc["reduced_sizes"] is True
    assert {r["id"] for r in doc["results"]} == EXPECTED_IDS
    # bf16's speed targets hold where bf16 is native; elsewhere they are measured and marked n/a
    bf16_speed = {"P3-bf16", "P7-bf16", "P8"}
    for r in doc["results"]:
        for key in ("measured", "target", "pass"):
            assert key in r, (r["id"], key)
        assert isinstance(r["measured"], float)
        if r["id"] in bf16_speed and not doc["machine"]["native_bf16"]:
            assert r["pass"] is None and "no native bf16" in r["not_applicable"], r
        else:
            assert isinstance(r["pass"], bool) and "not_applicable" not in r, r
    speed = next(r for r in doc["results"] if r["id"] == "P1-speedup")
    assert speed["details"]["vs_loop_reusing_buffer"]["max_abs_diff_to_oracle"] < 1e-5
    for r in (r for r in doc["results"] if r["id"] in ("P8-recall", "P9-recall")):
        for run in r["details"]["runs"]:  # the change is the queries gained less those lost
            assert run["change_points"] == pytest.approx(100 * (run["gained"] - run["lost"]) / run["queries"], abs=0.01)
        assert r["note"].split(" pt:")[0].endswith(f"{r['measured']:.2f}")


def test_recall_change_says_how_the_queries_went(monkeypatch: pytest.MonkeyPatch) -> None:
    import numpy as np

    from benchmarks import recall_runs, timing

    # 20 queries: fp32 right on 0-9; the other precision loses 0-2 and gains 10
    fp32 = np.array([0] * 10 + [3] * 5 + [-1] * 5)
    other = fp32.copy()
    other[:3], other[10] = 1, 0
    runs = {("corridor", "BR"): fp32}
    monkeypatch.setattr(recall_runs, "recalls", lambda *key: runs if key[-1] == "fp32" else {("corridor", "BR"): other})
    (c,) = recall_runs.recall_changes(timing.SIZES["smoke"], timing.Context(device=torch.device("cpu")), "bf16")
    assert (c["fp32"], c["bf16"], c["change_points"]) == (50.0, 40.0, -10.0)
    assert (c["gained"], c["lost"], c["queries"]) == (1, 3, 20)
    assert c["mcnemar_p"] == 0.625  # 2 * P(X <= 1), X ~ Binomial(4, 1/2)
    lo, hi = c["interval_points"]
    assert lo < -10.0 < hi
    worst, how = recall_runs.worst_change([c, dict(c, change_points=5.0, dataset="nordland64")])
    assert worst == 10.0 and how.startswith("corridor BR -10.00 pt: 1 queries gained, 3 lost of 20 (exact McNemar p 0.62")
    row = timing.format_table([timing.entry("P8-recall", ("<=", 0.5), "R@1 change", worst, "pt", note=how)])
    assert row.splitlines()[-1] == f"P8-recall: {how}"


def test_a_target_that_does_not_apply_is_measured_and_marked(monkeypatch: pytest.MonkeyPatch) -> None:
    from benchmarks import timing

    monkeypatch.setattr(timing, "native_bf16", lambda device: False)
    why = timing.bf16_speed_not_applicable(torch.device("cpu"))
    na = timing.entry("P8", (">=", 4.0), "bf16 / fp32", 0.2, "x", not_applicable=why)
    ok = timing.entry("P9", (">=", 6.0), "int8 / fp32", 6.5, "x")
    assert na["pass"] is None and na["measured"] == 0.2 and "no native bf16" in na["not_applicable"]
    assert ok["pass"] is True and "not_applicable" not in ok
    table = timing.format_table([na, ok]).splitlines()
    assert table[2].endswith("| n/a |") and table[3].endswith("| yes |") and table[-1] == f"n/a: {why}"
    with pytest.raises(ValueError, match="P8: a result not measured needs the reason"):
        timing.entry("P8", (">=", 4.0), "bf16 / fp32", None, "x")
    monkeypatch.setattr(timing, "native_bf16", lambda device: True)
    assert timing.bf16_speed_not_applicable(torch.device("cpu")) is None


def test_emulated_bf16_is_left_out_at_timed_sizes(monkeypatch: pytest.MonkeyPatch) -> None:
    import dataclasses

    from benchmarks import extract_timing, p7_peak, p8_bf16, timing

    monkeypatch.setattr(timing, "native_bf16", lambda device: False)
    monkeypatch.setattr(extract_timing, "_measure", lambda *a: pytest.fail("P8 timed emulated bf16"))
    cpu = timing.Context(device=torch.device("cpu"), warmup=False)
    timed = dataclasses.replace(timing.SIZES["smoke"], mode="quick")  # smoke's sizes, a timed mode's rules
    assert "not run at quick sizes" in timing.bf16_left_out(timed, cpu)
    assert timing.bf16_left_out(timing.SIZES["smoke"], cpu) is None
    assert timing.bf16_left_out(timed, dataclasses.replace(cpu, bf16=True)) is None  # asked for
    p8 = p8_bf16.run(timed, cpu)
    assert [r["id"] for r in p8] == ["P8", "P3-bf16", "P8-recall"]
    assert all(r["measured"] is None and r["pass"] is None and "not run" in r["not_applicable"] for r in p8)
    p7 = {r["id"]: r for r in p7_peak.run(timed, cpu)}
    assert isinstance(p7["P7-fp32"]["pass"], bool) and p7["P7-fp32"]["measured"] > 0
    assert p7["P7-bf16"]["measured"] is None and "no native bf16" in p7["P7-bf16"]["not_applicable"]
    row = timing.format_table([p7["P7-bf16"]]).splitlines()[2]
    assert row.startswith("| P7-bf16 |") and "| - " in row and row.endswith("| n/a |")


def test_bad_only_is_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert suite.main(["--only", "P1,P99"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m benchmarks: error: --only 'P1,P99'") and "\n" not in err
    assert suite.parse_only("p1, P3") == ["P1", "P3"]


def test_help_runs_from_the_repository_root() -> None:
    res = subprocess.run([sys.executable, "-m", "benchmarks", "--help"], capture_output=True, text=True,
                         cwd=REPO_ROOT, check=False)
    assert res.returncode == 0, res.stderr
    for flag in ("--quick", "--only", "--json", "--p5-index", "--p5-whiten"):
        assert flag in res.stdout


def test_loop_reusing_buffer_matches_reference() -> None:
    # the benchmark's strict reference: the same loop with one reused residual buffer (out= ops:
    # timed without autograd, as the benchmark does)
    gen = torch.Generator().manual_seed(0)
    for bias in (False, True):
        pool = MultiResNetVLAD(8, 32, bias=bias)
        with torch.no_grad():
            pool.conv.weight.copy_(torch.randn(8, 32, 1, 1, generator=gen) * 5)
            pool.centroids.copy_(F.normalize(torch.randn(8, 32, generator=gen), dim=1))
            if bias:
                pool.conv.bias.copy_(torch.randn(8, generator=gen))
        levels = [torch.randn(2, 32, h, w, generator=gen).clamp_min(0) for h, w in [(6, 8), (3, 4), (2, 2), (1, 1)]]
        args = (levels, pool.conv.weight.flatten(1), pool.conv.bias, pool.centroids)
        with torch.no_grad():
            buffered = p1_aggregation.loop_reusing_buffer(*args)
            want = reference_mrnetvlad(*args)
        assert (buffered - want).abs().max().item() <= 1e-6


def test_peak_tensor_bytes_counts_allocations() -> None:
    n = 1000

    def alloc() -> torch.Tensor:
        a = torch.ones(n)  # 4000 bytes
        b = torch.ones(2 * n)  # 8000 bytes
        del a
        return b

    assert p1_aggregation.peak_tensor_bytes(alloc) == 12000


def test_pyramid_positions_of_640x480() -> None:
    sizes = p1_aggregation.pyramid_map_sizes(640, 480)
    assert len(sizes) == 10
    assert sum(h * w for h, w in sizes) == 1837


def test_gaussian_like_matches_mean_and_covariance() -> None:
    rng = np.random.default_rng(1)
    real = rng.standard_normal((500, 6)).astype(np.float32) @ np.diag([3, 2, 1, 0.5, 0.2, 0.1]).astype(np.float32)
    real += np.array([4, 0, 0, 0, 0, 0], dtype=np.float32)
    real /= np.linalg.norm(real, axis=1, keepdims=True)
    fake = p5_index.gaussian_like(real, 40_000, seed=0, chunk=7000)
    assert fake.shape == (40_000, 6) and fake.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(fake, axis=1), 1.0, atol=1e-5)
    # the draws follow N(mean, cov) before they are normalised: the mean direction survives and
    # the spread across it is ordered like the real one (a shuffled covariance would fail this)
    assert np.abs(fake.mean(0) - real.mean(0)).max() < 0.05
    assert np.argsort(fake[:, 1:].std(0)).tolist() == np.argsort(real[:, 1:].std(0)).tolist() == [4, 3, 2, 1, 0]


def test_peak_rss_is_the_processes_own() -> None:
    # a parent holding 1 GB starts a child that only imports the P4 module (~0.25 GB): ru_maxrss
    # (carried across fork + exec on Linux) would report >= 1 GB for the child
    held = np.ones(1_000_000_000 // 8)
    code = "from benchmarks import p4_memory; print(p4_memory.peak_rss_bytes())"
    child = int(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                               cwd=REPO_ROOT).stdout)
    assert held.sum() > 0
    assert 10_000_000 < child < 700_000_000
    # and it does see this process's own allocation
    assert p4_memory.peak_rss_bytes() >= held.nbytes
