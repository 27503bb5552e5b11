"""Shared fixtures: where the real data is, and small models built by the tests."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The real data folder ($MRNETVLAD_DATA); tests needing it skip only when it is unset."""
    root = os.environ.get("MRNETVLAD_DATA")
    if not root:
        pytest.skip("MRNETVLAD_DATA is not set (CI sets it to ../shared/data)")
    path = Path(root)
    assert path.is_dir(), f"MRNETVLAD_DATA={root} is not a folder"
    return path


@pytest.fixture(scope="session")
def reference_dir(data_dir: Path) -> Path:
    """The paper's released results and ground truth (../shared/reference)."""
    path = Path(os.environ.get("MRNETVLAD_REFERENCE", data_dir.parent / "reference"))
    assert path.is_dir(), f"reference folder {path} missing"
    return path


def write_random_images(folder: Path, n: int, size: tuple[int, int] = (64, 48), seed: int = 0) -> list[Path]:
    """``n`` random RGB PNGs of ``size`` (width, height) in ``folder``: ``0.png`` ... (tests' fixtures)."""
    import numpy as np
    from PIL import Image

    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        p = folder / f"{i}.png"
        Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(p)
        paths.append(p)
    return paths


@pytest.fixture(autouse=True)
def _deterministic_threads():
    torch.manual_seed(0)
    yield
