"""Shared fixtures: where the real data is, and small models built by the tests."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch


@pytest.fixture(scope="session", autouse=True)
def _own_digest_cache(tmp_path_factory):
    """The tests (and the commands they start) keep checkpoint digests (``io.file_cache``) in a
    folder of their own, never in the user's ~/.cache."""
    old = os.environ.get("MRNETVLAD_CACHE_DIR")
    os.environ["MRNETVLAD_CACHE_DIR"] = str(tmp_path_factory.mktemp("digest-cache"))
    yield
    if old is None:
        os.environ.pop("MRNETVLAD_CACHE_DIR", None)
    else:
        os.environ["MRNETVLAD_CACHE_DIR"] = old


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


def write_scene_traverses(root: Path, n: int = 6) -> None:
    """Two traverses ``root/db`` and ``root/q`` of the same ``n`` random 64x64 scenes
    (``00.png`` ...), the queries shifted by 12 px and noisy (re-ranking and map fixtures)."""
    import numpy as np
    from PIL import Image

    rng = np.random.default_rng(0)
    for i in range(n):
        scene = rng.integers(0, 256, (64, 80, 3), dtype=np.uint8)
        for side, (x0, noise) in {"db": (0, 0), "q": (12, 10)}.items():
            (root / side).mkdir(parents=True, exist_ok=True)
            img = scene[:, x0:x0 + 64].astype(int) + rng.integers(-noise, noise + 1, (64, 64, 3))
            Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(root / side / f"{i:02d}.png")


#: A tiny untrained model and the patch settings of the map with patches (``patch_map``).
TINY_MAP = ["--weights", "random", "--resize", "64x64", "--scales", "1"]
PATCH_KEYS = "sizes=2,3,dim=6,pca_samples=40,pca_images=6"


@pytest.fixture(scope="session")
def patch_map(tmp_path_factory) -> dict:
    """A map built with ``--patches`` from the database of ``write_scene_traverses`` (tests copy
    it before changing it): ``root``, ``map``, ``q`` and ``db`` folders."""
    from mrnetvlad.cli.main import main

    root = tmp_path_factory.mktemp("patchmap")
    write_scene_traverses(root / "data")
    m_dir = root / "map"
    assert main(["map", "build", str(root / "data" / "db"), "--out", str(m_dir), *TINY_MAP, "--patches",
                 PATCH_KEYS]) == 0
    return {"root": root, "map": m_dir, "q": root / "data" / "q", "db": root / "data" / "db"}


@pytest.fixture(autouse=True)
def _deterministic_threads():
    torch.manual_seed(0)
    yield


# -- the two-command workflows' world (tests/workflow_world.py), made once per module using it --
@pytest.fixture(scope="module")
def places(tmp_path_factory) -> Path:
    """``db/`` and ``query/`` folders of eight places (each query its database image plus noise)."""
    from workflow_world import make_places

    return make_places(tmp_path_factory.mktemp("places"))


@pytest.fixture(scope="module")
def two_files(places, tmp_path_factory) -> dict:
    """The database and queries of :func:`places` extracted apart (the queries read its vocabulary)."""
    from workflow_world import make_two_files

    return make_two_files(places, tmp_path_factory.mktemp("feats"))
