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


@pytest.fixture(autouse=True)
def _deterministic_threads():
    torch.manual_seed(0)
    yield
