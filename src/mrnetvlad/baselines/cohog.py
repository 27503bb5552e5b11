"""CoHOG (Zaffar, Ehsan, Milford, McDonald-Maier, RA-L 2020): training-free, HOG-based VPR.

What the paper describes, and what this module does:

1. **Image.** Grey, resized to a fixed size (512 x 512 in the paper and VPR-Bench).
2. **Regions.** HOG over the image with 16 x 16-pixel cells and 8 unsigned orientation bins;
   every HOG *block* of 2 x 2 cells (32 x 32 px, moved by one cell) is one *region* with its own
   L2-normalised 32-D descriptor: 31 x 31 = 961 regions at 512 x 512.
3. **Entropy-based salient regions (ROI).** The local entropy map of the grey image (Shannon
   entropy of the grey levels in a disk of radius 5 around each pixel,
   :func:`skimage.filters.rank.entropy`) is averaged over each region; a region is a region of
   interest when its mean entropy divided by the image's largest region entropy is at least the
   threshold ``ET`` (0.4). Only the *query*'s ROIs are matched; all regions of a reference image
   are candidates.
4. **Region-to-region convolutional matching.** Every query ROI is matched against the
   reference regions (the query region is "convolved" over the reference's region grid, which
   is a matrix product of region descriptors); its score is its best cosine similarity, and the
   image score is the mean over the query's ROIs. With ``search_radius=None`` (the default, as
   in the paper) each ROI sees every reference region; an integer ``r`` limits the convolution to
   2-D displacements of at most ``r`` regions in each direction (cheaper, and a prior that
   viewpoint shifts are small). ``r >= grid size - 1`` gives the same result as ``None``.

Descriptor layout (what :meth:`CoHOGMethod.describe` returns): the region descriptors in
row-major grid order, concatenated (``regions x 32`` values; 30 752 at the defaults), scaled so
the whole vector has unit L2 norm. HOG values are non-negative, so the ROI mask is stored in the
*sign*: regions that are not ROIs are negated. The descriptor is therefore **not** meant for
inner-product search (``uses_inner_product = False``): the pipeline must score with
:meth:`CoHOGMethod.similarity` / ``iter_similarity``. A region whose HOG is all zero (no
gradient at all) carries no evidence and is never counted as an ROI.

Cost: the entropy map is the slow part of describing (about 0.1-0.2 s per 512 x 512 image on
one core); full matching costs ``#ROI x #regions x 32`` multiply-adds per image pair (about
30 M at the defaults), so it suits the small VPR-Bench sets; use a smaller image size or a
``search_radius`` for large databases.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mrnetvlad.baselines.base import BaselineMethod, check_images, l2_normalize
from mrnetvlad.baselines.hog import resize_gray
from mrnetvlad.errors import MRNetVLADError

# Largest intermediate score array similarity() builds, in float32 elements (~64 MiB).
_BUDGET = 1 << 24


@dataclass
class CoHOGConfig:
    """Settings of CoHOG (defaults: the paper's / VPR-Bench's).

    Attributes:
        image_width, image_height: size the grey image is resized to (pixels).
        cell_size: HOG cell side in pixels.
        cells_per_block: region side in cells (regions move by one cell).
        orientations: HOG orientation bins (unsigned).
        block_norm: scikit-image block normalisation of each region descriptor.
        entropy_radius: radius (pixels) of the disk the local entropy is computed in.
        entropy_threshold: ``ET``; a region is an ROI when its mean entropy is at least
            ``ET x`` the image's largest region entropy (0..1).
        search_radius: ``None`` to match each ROI against every reference region (the paper);
            an integer to allow displacements of at most that many regions.
    """

    image_width: int = 512
    image_height: int = 512
    cell_size: int = 16
    cells_per_block: int = 2
    orientations: int = 8
    block_norm: str = "L2"
    entropy_radius: int = 5
    entropy_threshold: float = 0.4
    search_radius: int | None = None

    def validate(self) -> None:
        for field in ("image_width", "image_height", "cell_size", "cells_per_block",
                      "orientations", "entropy_radius"):
            value = getattr(self, field)
            if not isinstance(value, int) or value < 1:
                raise MRNetVLADError(f"cohog config: {field} expected a positive integer, got {value!r}")
        block_px = self.cell_size * self.cells_per_block
        if min(self.image_width, self.image_height) < block_px:
            raise MRNetVLADError(
                f"cohog config: image size {self.image_width}x{self.image_height} is smaller "
                f"than one region ({block_px} px)"
            )
        if self.block_norm not in ("L1", "L1-sqrt", "L2", "L2-Hys"):
            raise MRNetVLADError(f"cohog config: block_norm {self.block_norm!r} is not a scikit-image block norm")
        if not 0.0 <= float(self.entropy_threshold) <= 1.0:
            raise MRNetVLADError(
                f"cohog config: entropy_threshold expected a value in 0..1, got {self.entropy_threshold!r}"
            )
        if self.search_radius is not None and (
            not isinstance(self.search_radius, int) or self.search_radius < 0
        ):
            raise MRNetVLADError(
                f"cohog config: search_radius expected null or an integer >= 0, got {self.search_radius!r}"
            )

    def grid(self) -> tuple[int, int]:
        """Region grid (rows, columns)."""
        rows = self.image_height // self.cell_size - self.cells_per_block + 1
        cols = self.image_width // self.cell_size - self.cells_per_block + 1
        return rows, cols

    def region_dim(self) -> int:
        """Length of one region descriptor (32 at the defaults)."""
        return self.cells_per_block**2 * self.orientations


def region_entropy(gray: np.ndarray, conf: CoHOGConfig) -> np.ndarray:
    """Mean local entropy of each region: float64 ``(rows, columns)`` of the region grid."""
    from skimage.filters.rank import entropy
    from skimage.morphology import disk

    ent = entropy(gray, disk(conf.entropy_radius))
    cs, cpb = conf.cell_size, conf.cells_per_block
    n_r, n_c = gray.shape[0] // cs, gray.shape[1] // cs
    cells = ent[: n_r * cs, : n_c * cs].reshape(n_r, cs, n_c, cs).mean(axis=(1, 3))
    windows = np.lib.stride_tricks.sliding_window_view(cells, (cpb, cpb))
    return windows.mean(axis=(2, 3))


def salient_mask(region_ent: np.ndarray, threshold: float) -> np.ndarray:
    """ROI mask: regions whose entropy is at least ``threshold`` x the largest (bool)."""
    top = float(region_ent.max())
    if top <= 0.0:  # a flat image: no region is more informative than another
        return np.ones(region_ent.shape, dtype=bool)
    return region_ent / top >= threshold


def decode(desc: np.ndarray, conf: CoHOGConfig) -> tuple[np.ndarray, np.ndarray]:
    """Split descriptors into unit region descriptors ``(N, R, C)`` and ROI masks ``(N, R)``."""
    desc = np.asarray(desc, dtype=np.float32)
    rows, cols = conf.grid()
    n_regions, c = rows * cols, conf.region_dim()
    if desc.ndim != 2 or desc.shape[1] != n_regions * c:
        raise MRNetVLADError(
            f"cohog: descriptors have shape {desc.shape}, expected (N, {n_regions * c}) for this config"
        )
    regions = desc.reshape(len(desc), n_regions, c)
    mask = regions.sum(axis=2) > 0
    return l2_normalize(np.abs(regions), axis=2), mask


class CoHOGMethod(BaselineMethod):
    """CoHOG: entropy-selected HOG regions, region-to-region convolutional matching."""

    name = "cohog"
    config_class = CoHOGConfig
    uses_inner_product = False

    def __init__(self, conf: CoHOGConfig | dict | None = None) -> None:
        super().__init__(conf)
        c = self.conf
        rows, cols = c.grid()
        radius = "all regions" if c.search_radius is None else f"displacements <= {c.search_radius}"
        self.note = (
            f"CoHOG {c.image_width}x{c.image_height}, {rows}x{cols} regions of "
            f"{c.cell_size * c.cells_per_block}px, ET={c.entropy_threshold}, matching over {radius}"
        )

    @property
    def dim(self) -> int:
        rows, cols = self.conf.grid()
        return rows * cols * self.conf.region_dim()

    def regions(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Region descriptors ``(R, C)`` (float32, unit or zero) and ROI mask ``(R,)`` of an image."""
        from skimage.feature import hog

        c = self.conf
        gray = resize_gray(img, c.image_width, c.image_height)
        blocks = hog(
            gray,
            orientations=c.orientations,
            pixels_per_cell=(c.cell_size, c.cell_size),
            cells_per_block=(c.cells_per_block, c.cells_per_block),
            block_norm=c.block_norm,
            feature_vector=False,
        )
        regs = l2_normalize(blocks.reshape(blocks.shape[0] * blocks.shape[1], -1), axis=1)
        mask = salient_mask(region_entropy(gray, c), c.entropy_threshold).reshape(-1)
        return regs, mask & (regs.sum(axis=1) > 0)

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        images = check_images(images, self.name)
        if not images:
            return self._empty()
        out = np.empty((len(images), self.dim), dtype=np.float32)
        for i, img in enumerate(images):
            regs, mask = self.regions(img)
            regs[~mask] *= -1.0
            out[i] = regs.reshape(-1)
        return l2_normalize(out)

    def similarity(self, query_desc: np.ndarray, db_desc: np.ndarray) -> np.ndarray:
        """CoHOG scores ``[Nq, Ndb]``: mean over each query's ROIs of the best region cosine."""
        q_regs, q_mask = decode(query_desc, self.conf)
        d_regs, _ = decode(db_desc, self.conf)
        if len(q_regs) == 0 or len(d_regs) == 0:
            return np.zeros((len(q_regs), len(d_regs)), dtype=np.float32)
        if self.conf.search_radius is None:
            return _match_all(q_regs, q_mask, d_regs)
        rows, cols = self.conf.grid()
        return _match_offsets(q_regs, q_mask, d_regs, rows, cols, self.conf.search_radius)


def _match_all(q_regs: np.ndarray, q_mask: np.ndarray, d_regs: np.ndarray) -> np.ndarray:
    """Each query ROI against every region of every database image (paper's matching)."""
    n_q, n_db, n_regions = len(q_regs), len(d_regs), d_regs.shape[1]
    counts = q_mask.sum(axis=1)
    scores = np.zeros((n_q, n_db), dtype=np.float32)
    # Query batches of at most ~max_rows ROIs, database chunks so that rows x chunk x R fits.
    max_rows = max(int(counts.max()), 1024)
    start = 0
    while start < n_q:
        stop = start + 1
        while stop < n_q and counts[start : stop + 1].sum() <= max_rows:
            stop += 1
        mask = q_mask[start:stop]
        rois = q_regs[start:stop][mask]  # (S, C)
        if len(rois):
            owner = np.nonzero(mask)[0]  # query (within batch) of each ROI
            pool = np.zeros((stop - start, len(rois)), dtype=np.float32)
            pool[owner, np.arange(len(rois))] = 1.0 / counts[start:stop][owner]
            chunk = max(1, _BUDGET // (len(rois) * n_regions))
            for d0 in range(0, n_db, chunk):
                ref = d_regs[d0 : d0 + chunk]
                sim = rois @ ref.reshape(-1, ref.shape[2]).T  # (S, chunk * R)
                best = sim.reshape(len(rois), len(ref), n_regions).max(axis=2)
                scores[start:stop, d0 : d0 + len(ref)] = pool @ best
        start = stop
    return scores


def _match_offsets(
    q_regs: np.ndarray, q_mask: np.ndarray, d_regs: np.ndarray, rows: int, cols: int, radius: int
) -> np.ndarray:
    """Convolutional matching limited to 2-D displacements ``|dy|, |dx| <= radius`` regions."""
    n_q, n_db, c = len(q_regs), len(d_regs), q_regs.shape[2]
    q_grid = (q_regs * q_mask[:, :, None]).reshape(n_q, rows, cols, c)
    d_grid = d_regs.reshape(n_db, rows, cols, c)
    weights = (q_mask / np.maximum(q_mask.sum(axis=1, keepdims=True), 1)).astype(np.float32)
    weights = weights.reshape(n_q, rows * cols).T  # (R, Nq)
    scores = np.zeros((n_q, n_db), dtype=np.float32)
    q_step = max(1, min(n_q, int(np.sqrt(_BUDGET / (rows * cols)))))
    d_step = max(1, _BUDGET // (rows * cols * q_step))
    ry, rx = min(radius, rows - 1), min(radius, cols - 1)
    for q0 in range(0, n_q, q_step):
        qg = q_grid[q0 : q0 + q_step]
        for d0 in range(0, n_db, d_step):
            dg = d_grid[d0 : d0 + d_step]
            best = np.full((rows, cols, len(qg), len(dg)), -np.inf, dtype=np.float32)
            for dy in range(-ry, ry + 1):
                y0, y1 = max(0, -dy), min(rows, rows - dy)
                for dx in range(-rx, rx + 1):
                    x0, x1 = max(0, -dx), min(cols, cols - dx)
                    a = qg[:, y0:y1, x0:x1].transpose(1, 2, 0, 3)  # (h, w, q, C)
                    b = dg[:, y0 + dy : y1 + dy, x0 + dx : x1 + dx].transpose(1, 2, 3, 0)
                    sim = np.matmul(a, b)  # (h, w, q, d)
                    np.maximum(best[y0:y1, x0:x1], sim, out=best[y0:y1, x0:x1])
            best = best.reshape(rows * cols, len(qg), len(dg))
            w = weights[:, q0 : q0 + len(qg)]
            scores[q0 : q0 + len(qg), d0 : d0 + len(dg)] = np.einsum("rq,rqd->qd", w, best)
    return scores
