"""Whole-image HOG, the simplest VPR-Bench technique: one HOG vector per image, cosine matching.

Settings (VPR-Bench's HOG, as far as its description and code are known to us): the image is
converted to grey and resized to 512 x 512 (bilinear), then described by HOG with 16 x 16-pixel
cells, 32 x 32-pixel blocks (2 x 2 cells) moved by one cell (16 px), 9 unsigned orientation
bins (0-180 degrees) and L2-Hys block normalisation (OpenCV's ``HOGDescriptor`` defaults). That
is 31 x 31 blocks x 2 x 2 cells x 9 bins = **34 596** dimensions. The vector is L2-normalised, so
the inner product is the cosine similarity VPR-Bench matches with.

Implementation: scikit-image's :func:`skimage.feature.hog` (OpenCV 5 no longer ships
``cv2.HOGDescriptor`` in its main modules). Two small differences from OpenCV's HOG remain and
are accepted: OpenCV weights each block with a Gaussian window and interpolates votes between
neighbouring cells, scikit-image does neither; the order of the vector's entries also differs,
which cosine matching does not see.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mrnetvlad.baselines.base import BaselineMethod, check_images, l2_normalize, to_gray
from mrnetvlad.errors import MRNetVLADError

_BLOCK_NORMS = ("L1", "L1-sqrt", "L2", "L2-Hys")


@dataclass
class HOGConfig:
    """Settings of whole-image HOG (defaults: VPR-Bench's).

    Attributes:
        image_width, image_height: size the image is resized to before HOG (pixels).
        cell_size: cell side in pixels.
        cells_per_block: block side in cells (blocks move by one cell).
        orientations: number of unsigned orientation bins.
        block_norm: scikit-image block normalisation (``L1``, ``L1-sqrt``, ``L2``, ``L2-Hys``).
    """

    image_width: int = 512
    image_height: int = 512
    cell_size: int = 16
    cells_per_block: int = 2
    orientations: int = 9
    block_norm: str = "L2-Hys"

    def validate(self) -> None:
        for field in ("image_width", "image_height", "cell_size", "cells_per_block", "orientations"):
            value = getattr(self, field)
            if not isinstance(value, int) or value < 1:
                raise MRNetVLADError(f"hog config: {field} expected a positive integer, got {value!r}")
        block_px = self.cell_size * self.cells_per_block
        if min(self.image_width, self.image_height) < block_px:
            raise MRNetVLADError(
                f"hog config: image size {self.image_width}x{self.image_height} is smaller than "
                f"one block ({block_px} px)"
            )
        if self.block_norm not in _BLOCK_NORMS:
            raise MRNetVLADError(
                f"hog config: block_norm expected one of {list(_BLOCK_NORMS)}, got {self.block_norm!r}"
            )

    def blocks(self) -> tuple[int, int]:
        """Number of block positions (rows, columns)."""
        rows = self.image_height // self.cell_size - self.cells_per_block + 1
        cols = self.image_width // self.cell_size - self.cells_per_block + 1
        return rows, cols


def hog_dim(conf: HOGConfig) -> int:
    """Length of the HOG vector for ``conf`` (34 596 for the defaults)."""
    rows, cols = conf.blocks()
    return rows * cols * conf.cells_per_block**2 * conf.orientations


def resize_gray(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Grey ``uint8`` version of an RGB image at ``width x height`` (bilinear, as cv2.resize)."""
    import cv2

    gray = to_gray(img)
    if gray.shape != (height, width):
        gray = cv2.resize(gray, (width, height), interpolation=cv2.INTER_LINEAR)
    return gray


class HOGMethod(BaselineMethod):
    """Whole-image HOG with cosine matching (VPR-Bench's ``HOG``)."""

    name = "hog"
    config_class = HOGConfig

    def __init__(self, conf: HOGConfig | dict | None = None) -> None:
        super().__init__(conf)
        c = self.conf
        self.note = (
            f"HOG {c.image_width}x{c.image_height}, {c.cell_size}px cells, "
            f"{c.cells_per_block}x{c.cells_per_block} blocks, {c.orientations} bins, {c.block_norm}"
        )

    @property
    def dim(self) -> int:
        return hog_dim(self.conf)

    def describe_one(self, img: np.ndarray) -> np.ndarray:
        """Unnormalised HOG vector (float32, ``dim``) of one RGB image."""
        from skimage.feature import hog

        c = self.conf
        gray = resize_gray(img, c.image_width, c.image_height)
        vec = hog(
            gray,
            orientations=c.orientations,
            pixels_per_cell=(c.cell_size, c.cell_size),
            cells_per_block=(c.cells_per_block, c.cells_per_block),
            block_norm=c.block_norm,
            feature_vector=True,
        )
        return vec.astype(np.float32)

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        images = check_images(images, self.name)
        if not images:
            return self._empty()
        return l2_normalize(np.stack([self.describe_one(img) for img in images]))
