"""What every row of the bad-input table shares: tiny images, a checkpoint, the row type.

:func:`build_world` makes the files once per test session; :class:`Case` is one row
(``tests/bad_input_cases.py`` holds the rows, ``tests/test_bad_inputs.py`` runs them).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

SIZE = (64, 48)  # (W, H) of the fixture images
MODEL = ["--scales", "1,2", "--resize", "64x48"]


# -- fixtures shared by every row -------------------------------------------------------------
def save_png(path: Path, seed: int, size: tuple[int, int] = SIZE) -> Path:
    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)).save(path)
    return path


def build_checkpoint(path: Path, num_clusters: int = 8, break_with: str | None = None) -> Path:
    """A small mrnetvlad checkpoint: random VGG-16 weights, K clusters from a seeded vocabulary.

    ``break_with``: "nan" puts a NaN in the centroids; "dim" stores centroids with D=256 while the
    config says 512 (tensors that do not fit the stated K x D).
    """
    from mrnetvlad.models.checkpoint import checkpoint_dict
    from mrnetvlad.pipelines.common import make_model

    torch.manual_seed(0)
    model = make_model("random", None, "1,2", "64x48", num_clusters=num_clusters)
    rng = np.random.default_rng(0)
    model.pool.init_from_clusters(rng.standard_normal((num_clusters, 512)).astype(np.float32),
                                  rng.standard_normal((64, 512)).astype(np.float32))
    data = checkpoint_dict(model)
    if break_with == "nan":
        data["state_dict"]["pool.centroids"][0, 0] = float("nan")
    elif break_with == "dim":
        data["state_dict"]["pool.centroids"] = data["state_dict"]["pool.centroids"][:, :256].clone()
    torch.save(data, path)
    return path


@dataclass
class World:
    """Files every row may use (built once per test session under one temporary folder)."""

    root: Path
    images: Path
    checkpoint: Path

    def model(self) -> list[str]:
        return ["--checkpoint", str(self.checkpoint), *MODEL]


def build_world(root: Path) -> World:
    images = root / "images"
    for i in range(4):
        save_png(images / f"{i:02d}.png", i)
    return World(root, images, build_checkpoint(root / "ck.pth"))


# -- one row ------------------------------------------------------------------------------------
@dataclass
class Case:
    """One row: ``build(world, folder) -> argv``; ``folder`` is the row's own output folder."""

    id: str
    what: str
    build: Callable[[World, Path], list[str]]
    expect: tuple[str, ...] = ()  # substrings of the error line (file / field and expectation)
    works: bool = False  # a row that must succeed
    check: Callable[[World, Path], None] | None = None  # extra checks of a working row
    keep: tuple[str, ...] = ()  # inputs the row itself put in its folder (left untouched)
