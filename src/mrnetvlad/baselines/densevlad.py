"""DenseVLAD (Torii, Arandjelovic, Sivic, Okutomi, Pajdla, CVPR 2015 "24/7 place recognition
by view synthesis"): dense RootSIFT, VLAD, intra-normalisation, PCA-whitening. Training-free.

The paper's pipeline, and how it is done here:

1. **Dense SIFT at four scales.** SIFT descriptors on a regular grid at four scales whose
   region widths are 16, 24, 32 and 40 pixels (``vl_phow`` bin sizes 4, 6, 8, 10 px, a SIFT
   region being 4 x 4 bins), upright (no orientation). Here: OpenCV's
   ``cv2.SIFT_create().compute`` on a grid of ``cv2.KeyPoint`` with angle 0. OpenCV's SIFT bin
   is ``1.5 x keypoint.size`` pixels wide, so a bin size ``b`` is a keypoint size ``b / 1.5``.
   Grid points are placed only where the whole region fits inside the image (as ``vl_dsift``
   does). **Stride:** the paper samples every 2 px; the default here is **3 px**, which describes
   a 160 x 120 image in about 0.07 s on 2 cores (about 8 s for 111 images, against about 19 s
   at 2 px) and loses little on the small images this project evaluates; set ``step=2`` for the
   paper's sampling.
2. **RootSIFT** (Arandjelovic & Zisserman 2012): each descriptor is L1-normalised and square
   rooted, so it is non-negative with unit L2 norm. Descriptors of textureless patches (all
   zero) are dropped.
3. **VLAD** with a k-means vocabulary of ``K = 128`` words (``faiss.Kmeans``) learnt on RootSIFT
   of the *database* images (a random sample of at most ``max_train_descriptors``): residuals
   to the nearest word summed per word, giving ``128 x 128 = 16 384`` values.
4. **Intra-normalisation** (each word's residual sum L2-normalised) and L2 normalisation.
5. **PCA-whitening to 4096 dimensions**, learnt on the database VLADs, then L2 normalisation.
   PCA of ``n`` training vectors has at most ``n - 1`` informative directions, so with fewer
   than 4097 database images the output has ``max(1, n // 4)`` dimensions (see the caveat);
   ``fit`` records this in ``fit_info`` (``pca_dim``, ``pca_dim_requested``) and in ``note``.
   ``whiten_eps`` (relative to the largest eigenvalue) keeps near-zero variance directions from
   blowing up. The PCA itself is :func:`mrnetvlad.models.whitening.fit_pca_whitening`.

   Caveat: the paper learns the whitening on a large, separate image set. Learnt on a small
   database, whitening *all* ``n - 1`` directions makes the centred database vectors mutually
   equidistant, which throws away much of what VLAD knew about them: on Corridor (111
   images) R@1 drops from about 0.85 (no whitening) to about 0.52, while keeping the n // 4
   strongest directions gives about 0.86. ``whiten=False`` or a large ``whiten_eps`` (e.g. 1.0)
   are alternatives, recorded in ``info()`` when used.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mrnetvlad.baselines.base import BaselineMethod, check_images, l2_normalize, to_gray
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.whitening import fit_pca_whitening

SIFT_DIM = 128
# OpenCV SIFT: a descriptor bin is SIFT_DESCR_SCL_FCTR (3) x (size / 2) = 1.5 x size pixels.
_OPENCV_BIN_PER_SIZE = 1.5


@dataclass
class DenseVLADConfig:
    """Settings of DenseVLAD (defaults: the paper's, except ``step``; see the module doc).

    Attributes:
        bin_sizes: SIFT bin sizes in pixels, one scale each; region width = 4 x bin size.
        step: grid stride in pixels (paper: 2).
        num_clusters: vocabulary size ``K``.
        pca_dim: PCA-whitened output size requested (capped at ``n_train - 1``).
        whiten: divide PCA components by the square root of their variance.
        whiten_eps: added to each eigenvalue, relative to the largest one.
        kmeans_iters: k-means iterations.
        max_train_descriptors: RootSIFT descriptors sampled from the database for k-means.
        seed: seed of the descriptor sample and of k-means.
    """

    bin_sizes: list[int] = field(default_factory=lambda: [4, 6, 8, 10])
    step: int = 3
    num_clusters: int = 128
    pca_dim: int = 4096
    whiten: bool = True
    whiten_eps: float = 1e-6
    kmeans_iters: int = 20
    max_train_descriptors: int = 50_000
    seed: int = 0

    def validate(self) -> None:
        if not self.bin_sizes or any(not isinstance(b, int) or b < 1 for b in self.bin_sizes):
            raise MRNetVLADError(
                f"densevlad config: bin_sizes expected a list of positive integers, got {self.bin_sizes!r}"
            )
        for name in ("step", "num_clusters", "pca_dim", "kmeans_iters", "max_train_descriptors"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise MRNetVLADError(f"densevlad config: {name} expected a positive integer, got {value!r}")
        if not float(self.whiten_eps) >= 0.0:
            raise MRNetVLADError(f"densevlad config: whiten_eps expected >= 0, got {self.whiten_eps!r}")

    @property
    def vlad_dim(self) -> int:
        """Length of the VLAD vector before PCA (16 384 at the defaults)."""
        return self.num_clusters * SIFT_DIM


def grid_keypoints(height: int, width: int, bin_sizes: Sequence[int], step: int) -> list:
    """Upright ``cv2.KeyPoint``s on a regular grid at each scale, where the region fits."""
    import cv2

    keypoints = []
    for b in bin_sizes:
        half = 2.0 * b  # half of the 4-bin region width
        ys = np.arange(half, height - half + 1e-6, step)
        xs = np.arange(half, width - half + 1e-6, step)
        size = b / _OPENCV_BIN_PER_SIZE
        keypoints += [cv2.KeyPoint(float(x), float(y), size, 0.0) for y in ys for x in xs]
    return keypoints


def root_sift(desc: np.ndarray) -> np.ndarray:
    """RootSIFT of SIFT descriptors ``(N, 128)``: L1-normalise, square root (float32).

    Rows that are all zero are dropped, so every returned row is non-negative with unit L2.
    """
    desc = np.asarray(desc, dtype=np.float32).reshape(-1, SIFT_DIM)
    l1 = np.abs(desc).sum(axis=1)
    keep = l1 > 0
    return np.sqrt(np.abs(desc[keep]) / l1[keep, None]).astype(np.float32)


def dense_root_sift(img: np.ndarray, conf: DenseVLADConfig, sift: Any = None) -> np.ndarray:
    """Dense RootSIFT ``(N, 128)`` of one RGB image at the scales of ``conf``."""
    import cv2

    gray = to_gray(img)
    h, w = gray.shape
    keypoints = grid_keypoints(h, w, conf.bin_sizes, conf.step)
    if not keypoints:
        raise MRNetVLADError(
            f"densevlad: image {w}x{h} is smaller than the smallest SIFT region "
            f"({4 * min(conf.bin_sizes)} px)"
        )
    sift = sift if sift is not None else cv2.SIFT_create()
    _, desc = sift.compute(gray, keypoints)
    if desc is None:
        return np.zeros((0, SIFT_DIM), dtype=np.float32)
    return root_sift(desc)


def vlad(desc: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """Intra-normalised, L2-normalised VLAD ``(K * D,)`` of descriptors ``(N, D)``."""
    k, d = centroids.shape
    if len(desc) == 0:
        return np.zeros(k * d, dtype=np.float32)
    dist = (centroids**2).sum(axis=1)[None, :] - 2.0 * desc @ centroids.T
    assign = np.argmin(dist, axis=1)  # hard assignment to the nearest word
    counts = np.bincount(assign, minlength=k)
    used = np.nonzero(counts)[0]
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])[used]
    sums = np.zeros((k, d), dtype=np.float32)
    sums[used] = np.add.reduceat(desc[np.argsort(assign, kind="stable")], starts, axis=0)
    residual = sums - counts[:, None].astype(np.float32) * centroids  # (K, D); empty words: 0
    residual = l2_normalize(residual, axis=1)  # intra-normalisation
    return l2_normalize(residual.reshape(-1))


class DenseVLADMethod(BaselineMethod):
    """DenseVLAD: dense RootSIFT at 4 scales, VLAD (K=128), intra-norm, PCA-whitening, L2."""

    name = "densevlad"
    config_class = DenseVLADConfig
    needs_fit = True

    def __init__(self, conf: DenseVLADConfig | dict | None = None) -> None:
        super().__init__(conf)
        self.centroids: np.ndarray | None = None
        self.pca_bias: np.ndarray | None = None
        self.pca_proj: np.ndarray | None = None  # (vlad_dim, pca_dim), whitening folded in
        self.note = "DenseVLAD: call fit(database_images) to learn the vocabulary and PCA"

    @property
    def is_fitted(self) -> bool:
        return self.centroids is not None and self.pca_proj is not None

    @property
    def dim(self) -> int:
        if self.pca_proj is None:
            raise MRNetVLADError("densevlad: the dimension is known after fit(database_images)")
        return int(self.pca_proj.shape[1])

    def local_descriptors(self, images: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Dense RootSIFT of each image (a list of ``(N_i, 128)`` float32 arrays)."""
        import cv2

        sift = cv2.SIFT_create()
        return [dense_root_sift(img, self.conf, sift) for img in images]

    def fit(self, database_images: Sequence[np.ndarray]) -> None:
        """Learn the k-means vocabulary and the PCA-whitening from the database images."""
        self._fit(database_images)

    def fit_describe(self, database_images: Sequence[np.ndarray]) -> np.ndarray:
        """:meth:`fit`, then the database descriptors from the same dense SIFT (one pass)."""
        vlads = self._fit(database_images)
        assert self.pca_bias is not None and self.pca_proj is not None
        return l2_normalize(vlads @ self.pca_proj + self.pca_bias)

    def _fit(self, database_images: Sequence[np.ndarray]) -> np.ndarray:
        """Fit; return the database VLADs (before PCA)."""
        import faiss

        images = check_images(database_images, self.name)
        c = self.conf
        if len(images) < 2:
            raise MRNetVLADError(
                f"densevlad: fit needs at least 2 database images for PCA, got {len(images)}"
            )
        local = self.local_descriptors(images)
        all_desc = np.concatenate(local, axis=0)
        if len(all_desc) < c.num_clusters:
            raise MRNetVLADError(
                f"densevlad: {len(all_desc)} dense SIFT descriptors in the database, need at "
                f"least num_clusters = {c.num_clusters}"
            )
        rng = np.random.default_rng(c.seed)
        if len(all_desc) > c.max_train_descriptors:
            sample = all_desc[rng.choice(len(all_desc), c.max_train_descriptors, replace=False)]
        else:
            sample = all_desc
        kmeans = faiss.Kmeans(
            SIFT_DIM, c.num_clusters, niter=c.kmeans_iters, seed=c.seed, verbose=False,
            max_points_per_centroid=max(256, -(-len(sample) // c.num_clusters)),
        )
        kmeans.train(np.ascontiguousarray(sample, dtype=np.float32))
        self.centroids = np.asarray(kmeans.centroids, dtype=np.float32).reshape(c.num_clusters, SIFT_DIM)

        vlads = np.stack([vlad(d, self.centroids) for d in local])
        n = len(vlads)
        # PCA of n vectors has n - 1 directions; whitening all of them makes the n database
        # vectors mutually equidistant (R@1 0.52 instead of 0.86 on Corridor), so with fewer
        # database images than dimensions only the n // 4 strongest are kept (documented).
        pca_dim = min(c.pca_dim, c.vlad_dim, n - 1 if n - 1 >= c.pca_dim else max(1, n // 4))
        weight, bias, _, pca_dim = fit_pca_whitening(
            vlads, pca_dim, eps=float(c.whiten_eps), whiten=c.whiten, relative_eps=True
        )
        self.pca_proj = np.ascontiguousarray(weight.T)  # (vlad_dim, pca_dim), whitening folded in
        self.pca_bias = bias
        self.fit_info = {
            "n_train_images": n,
            "n_train_descriptors": int(len(all_desc)),
            "n_kmeans_descriptors": int(len(sample)),
            "num_clusters": c.num_clusters,
            "vlad_dim": c.vlad_dim,
            "pca_dim_requested": c.pca_dim,
            "pca_dim": int(pca_dim),
            "whiten": bool(c.whiten),
        }
        reduced = (
            f" (reduced from {c.pca_dim}: {n} database images give {n - 1} PCA directions;"
            " the n // 4 strongest are kept, whitening all of them would be degenerate)"
            if pca_dim < c.pca_dim
            else ""
        )
        self.note = (
            f"DenseVLAD K={c.num_clusters}, step {c.step}px, bins {c.bin_sizes}px, "
            f"PCA{'-whitening' if c.whiten else ''} to {pca_dim}{reduced}"
        )
        return vlads

    def vlads(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """VLAD vectors ``(N, vlad_dim)`` before PCA (needs the vocabulary from :meth:`fit`)."""
        self._require_fitted()
        images = check_images(images, self.name)
        assert self.centroids is not None
        out = np.zeros((len(images), self.conf.vlad_dim), dtype=np.float32)
        for i, desc in enumerate(self.local_descriptors(images)):
            out[i] = vlad(desc, self.centroids)
        return out

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        self._require_fitted()
        images = check_images(images, self.name)
        if not images:
            return self._empty()
        assert self.pca_bias is not None and self.pca_proj is not None
        return l2_normalize(self.vlads(images) @ self.pca_proj + self.pca_bias)
