"""R3: a training process killed (SIGKILL) between checkpoints resumes from the last one and ends
with the parameters of an uninterrupted run (deterministic CPU; tolerance 1e-6 absolute)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from PIL import Image


def _write_set(root: Path, n: int = 10) -> tuple[Path, Path]:
    """``n`` places 1 m apart: query i is a noisy copy of database image i (CSV format)."""
    rng = np.random.default_rng(0)
    root.mkdir(parents=True)
    q_rows, d_rows = [], []
    for i in range(n):
        scene = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
        noisy = np.clip(scene.astype(int) + rng.integers(-30, 30, scene.shape), 0, 255).astype(np.uint8)
        Image.fromarray(noisy).save(root / f"q{i:02d}.png")
        Image.fromarray(scene).save(root / f"d{i:02d}.png")
        q_rows.append(f"q{i:02d}.png,{i}.0,0.0")
        d_rows.append(f"d{i:02d}.png,{i}.0,0.0")
    (root / "q.csv").write_text("path,easting,northing\n" + "\n".join(q_rows) + "\n")
    (root / "db.csv").write_text("path,easting,northing\n" + "\n".join(d_rows) + "\n")
    return root / "q.csv", root / "db.csv"


def _config(tmp_path: Path, q: Path, db: Path) -> Path:
    conf = {
        "model": {"num_clusters": 4, "scales": "1,2", "resize": [32, 32], "trainable": "conv5", "weights": "random"},
        "dataset": f"csv:{q},{db}",
        "mining": {"pos_radius": 0.5, "neg_radius": 1.5, "num_neg_samples": 6, "num_negatives": 3},
        "cluster": {"max_descriptors": 1000, "min_per_image": 50, "niter": 10},
        "vocabulary": str(tmp_path / "vocab.npz"),  # both runs start from the same vocabulary
        "lr": 0.01, "epochs": 4, "batch_queries": 2, "cache_refresh": 4, "batch_size": 8, "seed": 7,
        "cache_frozen_prefix": True, "prefix_dtype": "float32", "test_scales": None, "num_threads": 1,
        "bootstrap": 0,
    }
    path = tmp_path / "train.yaml"
    path.write_text(yaml.safe_dump(conf))
    return path


def _train(args: list[str]) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MRNETVLAD_OFFLINE": "1"}
    return subprocess.Popen([sys.executable, "-m", "mrnetvlad.cli.main", "train", *args, "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)


def _epoch(path: Path) -> int:
    try:
        return int(torch.load(path, weights_only=True)["train_state"]["epoch"])
    except Exception:  # not there yet, or being replaced
        return -1


@pytest.mark.slow
def test_sigkilled_training_resumes_as_if_never_stopped(tmp_path):
    q, db = _write_set(tmp_path / "img")
    cfg = _config(tmp_path, q, db)
    full = _train(["--config", str(cfg), "--out", str(tmp_path / "a")])
    out, _ = full.communicate(timeout=300)
    assert full.returncode == 0, out.decode()[-2000:]

    run = _train(["--config", str(cfg), "--out", str(tmp_path / "b")])
    deadline = time.time() + 300
    while _epoch(tmp_path / "b" / "last.pth") < 2 and run.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert run.poll() is None, "training finished before it could be killed"
    run.send_signal(signal.SIGKILL)
    run.wait()
    killed_at = _epoch(tmp_path / "b" / "last.pth")
    assert 2 <= killed_at < 4

    resumed = _train(["--resume", str(tmp_path / "b")])
    out, _ = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, out.decode()[-2000:]
    a = torch.load(tmp_path / "a" / "last.pth", weights_only=True)
    b = torch.load(tmp_path / "b" / "last.pth", weights_only=True)
    assert a["train_state"]["epoch"] == b["train_state"]["epoch"] == 4
    diffs = {k: (a["state_dict"][k].float() - b["state_dict"][k].float()).abs().max().item() for k in a["state_dict"]}
    assert max(diffs.values()) < 1e-6, {k: v for k, v in diffs.items() if v >= 1e-6}
