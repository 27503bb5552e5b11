"""Patch descriptors: NetVLAD over square windows of a conv5_3 map (Patch-NetVLAD's locally-global
descriptors), with the model's own vocabulary, on the base level and on chosen pyramid levels.

The soft-assignment and the input normalisation are per position, so the NetVLAD of a window
needs no pass of its own: the model's assignment is computed once per position, ``unfold``
gathers each window's positions (features and assignments), and one batched product per chunk
of windows gives every window's assignment-weighted sums ``sum_n a_kn x_n``; minus
``(sum_n a_kn) c_k`` they are its residual sums, intra-normalised per centre and L2-normalised
exactly as the model's ``pool`` would do on the window alone (:func:`window_netvlad_loop` is
that direct loop; the tests hold them equal). No Python loop runs per window.

The K*D-dim window descriptors are PCA-reduced chunk by chunk (:func:`project_patches`), so an
image's full-dimension patch descriptors are never held at once. Patch centres are in pixels of
the base resolution (a window on level ``l``, the image subsampled ``x[::l, ::l]``, has its centre
multiplied by ``l``), so patches of different levels can be matched and checked for spatial
consistency together.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.netvlad import MultiResNetVLAD
from mrnetvlad.models.whitening import PCAWhitening

#: Windows aggregated per batched product (at K=64, D=512: 32 MiB of descriptors per chunk).
WINDOW_CHUNK = 256
#: Soft-assignments below this are taken as 0 (see ``_assigned``).
TINY_ASSIGNMENT = 1e-30


@dataclass(frozen=True)
class PatchSpec:
    """Which windows: square sizes and strides in map cells (one stride per size), on which
    pyramid levels (stride subsampling factors; 1 is the base resolution)."""

    sizes: tuple[int, ...] = (2, 5, 8)
    strides: tuple[int, ...] = (1, 1, 1)
    levels: tuple[int, ...] = (1,)

    def __post_init__(self) -> None:
        if not self.sizes or any(int(s) < 1 for s in self.sizes):
            raise MRNetVLADError(f"patch sizes {list(self.sizes)}: expected positive integers")
        if len(set(self.sizes)) != len(self.sizes):
            raise MRNetVLADError(f"patch sizes {list(self.sizes)}: each size once")
        if len(self.strides) != len(self.sizes) or any(int(s) < 1 for s in self.strides):
            raise MRNetVLADError(f"patch strides {list(self.strides)}: expected one positive integer per size "
                                 f"{list(self.sizes)}")
        if not self.levels or any(int(v) < 1 for v in self.levels) or len(set(self.levels)) != len(self.levels):
            raise MRNetVLADError(f"patch levels {list(self.levels)}: expected distinct positive subsampling factors "
                                 "(1 is the base resolution)")

    def check_fits(self, map_sizes: dict[int, tuple[int, int]], image: str = "image") -> None:
        """Refuse a patch size larger than the map of any level (``{level: (h, w)}``)."""
        for level, (h, w) in map_sizes.items():
            big = [s for s in self.sizes if s > min(h, w)]
            if big:
                raise MRNetVLADError(
                    f"patch size {big[0]}: larger than the {h}x{w} (rows x columns) feature map of level {level} of "
                    f"{image}; use sizes <= {min(h, w)}, fewer levels or a larger --resize"
                )


@dataclass
class PatchSet:
    """The patches of one image: descriptors (N, dim), centres (N, 2) as (x, y) pixels of the
    base resolution, and each patch's window size and pyramid level (N,)."""

    descriptors: np.ndarray
    centres: np.ndarray
    sizes: np.ndarray
    levels: np.ndarray

    def __len__(self) -> int:
        return int(self.descriptors.shape[0])

    def select(self, sizes: Sequence[int] | None = None, levels: Sequence[int] | None = None) -> PatchSet:
        """The patches of the given sizes and levels (None: all)."""
        keep = np.ones(len(self), dtype=bool)
        if sizes is not None:
            keep &= np.isin(self.sizes, np.asarray(list(sizes)))
        if levels is not None:
            keep &= np.isin(self.levels, np.asarray(list(levels)))
        return PatchSet(self.descriptors[keep], self.centres[keep], self.sizes[keep], self.levels[keep])


def window_origins(h: int, w: int, size: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of the top-left cell of each window (row-major order)."""
    rows = np.arange(0, h - size + 1, stride)
    cols = np.arange(0, w - size + 1, stride)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    return rr.reshape(-1), cc.reshape(-1)


def window_centres(h: int, w: int, size: int, stride: int, level: int, cell: int) -> np.ndarray:
    """(N, 2) window centres (x, y) in base-resolution pixels.

    Map cell ``j`` of a backbone with output stride ``cell`` is centred on pixel ``cell*(j+0.5)-0.5``
    of its level (VGG-16 conv5_3: ``16 j + 7.5``, the centre of its receptive box); a window of
    ``size`` cells from ``j`` on ``cell*(j+size/2)-0.5``; a level-``l`` pixel ``u`` is base pixel ``l u``.
    """
    rows, cols = window_origins(h, w, size, stride)
    x = level * (cell * (cols + size / 2.0) - 0.5)
    y = level * (cell * (rows + size / 2.0) - 0.5)
    return np.stack([x, y], axis=1).astype(np.float32)


def _assigned(pool: MultiResNetVLAD, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-position normalised features (1, D, H, W) and soft-assignment (1, K, H, W) of a map."""
    if feat.dim() != 4 or feat.shape[0] != 1 or feat.shape[1] != pool.dim:
        raise MRNetVLADError(f"patches: expected one (1, {pool.dim}, H, W) feature map, got {tuple(feat.shape)}")
    h, w = feat.shape[-2:]
    x = pool._flatten(feat.float())  # (1, D, N), L2 per position when the layer normalises input
    a = pool.soft_assign(x)  # (1, K, N): the model's assignment, once per position
    # Assignments far below float32's resolution of the sums (a sharp softmax gives many) would
    # be denormal numbers, which x86 multiplies ~100x slower; they contribute nothing visible.
    a = a.masked_fill(a < TINY_ASSIGNMENT, 0.0)
    return x.view(1, -1, h, w), a.view(1, -1, h, w)


def _window_chunks(pool: MultiResNetVLAD, feat: torch.Tensor, size: int, stride: int,
                   windows: np.ndarray | None = None, chunk: int = WINDOW_CHUNK) -> Iterator[torch.Tensor]:
    """The K*D-dim NetVLAD of the windows of a (1, D, H, W) map (row-major; ``windows``: only
    these indices), ``chunk`` windows at a time: (n, K*D), intra-normalised then L2.

    ``unfold`` gathers each window's positions (features and assignments alike); one batched
    product per chunk gives the windows' assignment-weighted sums ``sum_n a_kn x_n``, and
    ``- (sum_n a_kn) c_k`` makes them residual sums, as the model's layer does.
    """
    x, a = _assigned(pool, feat)
    d, k, pp = x.shape[1], a.shape[1], size * size
    xu = F.unfold(x, size, stride=stride)[0].view(d, pp, -1)  # (D, p*p, Nw)
    au = F.unfold(a, size, stride=stride)[0].view(k, pp, -1)  # (K, p*p, Nw)
    if windows is not None:
        sel = torch.as_tensor(np.asarray(windows, dtype=np.int64))
        xu, au = xu[:, :, sel], au[:, :, sel]
    centroids = pool.centroids.float()
    for s in range(0, xu.shape[-1], chunk):
        xs = xu[:, :, s:s + chunk].permute(2, 1, 0)  # (n, p*p, D)
        as_ = au[:, :, s:s + chunk].permute(2, 0, 1)  # (n, K, p*p)
        res = torch.bmm(as_, xs)  # (n, K, D)
        res -= as_.sum(-1).unsqueeze(-1) * centroids.unsqueeze(0)
        res = F.normalize(res, p=2, dim=2)  # intra-normalisation (per centre, over D)
        yield F.normalize(res.reshape(res.shape[0], -1), p=2, dim=1)


def patch_vlads(pool: MultiResNetVLAD, feat: torch.Tensor, size: int, stride: int,
                windows: np.ndarray | None = None) -> torch.Tensor:
    """The full K*D-dim NetVLAD (N, K*D) of every ``size`` x ``size`` window, ``stride`` cells
    apart, of a (1, D, H, W) map, row-major (``windows``: only these): what the model's ``pool``
    gives on each window. For PCA samples and tests; :func:`project_patches` is the fast path."""
    out = list(_window_chunks(pool, feat, size, stride, windows))
    return torch.cat(out) if out else torch.zeros(0, pool.output_dim)


def window_netvlad_loop(pool: MultiResNetVLAD, feat: torch.Tensor, size: int, stride: int) -> torch.Tensor:
    """The direct way: the model's ``pool`` on each window's sub-map, one window at a time.
    (N, K*D). Slow; the reference the vectorised paths are tested against."""
    h, w = feat.shape[-2:]
    rows, cols = window_origins(h, w, size, stride)
    return torch.cat([pool(feat[..., r:r + size, c:c + size]) for r, c in zip(rows, cols, strict=True)])


def _band(n: int, size: int, stride: int, dtype: torch.dtype) -> torch.Tensor:
    """(n, n_windows) 0/1 matrix: column j sums the ``size`` cells from ``j * stride``."""
    starts = torch.arange(0, n - size + 1, stride)
    cells = torch.arange(n).unsqueeze(1)
    return ((cells >= starts) & (cells < starts + size)).to(dtype)


def _box_sums(t: torch.Tensor, sizes: Sequence[int], strides: Sequence[int]) -> list[torch.Tensor]:
    """Sums over every window of each size (row-major windows) of a (C, H, W) map: (C, Nw) per
    size. Separable: one product with 0/1 band matrices along the rows (shared by the sizes),
    then one per size along the columns; sums of at most size^2 terms, so no cancellation."""
    c, h, w = t.shape
    bh = torch.cat([_band(h, s, st, t.dtype) for s, st in zip(sizes, strides, strict=True)], dim=1)
    cols = torch.matmul(t.transpose(1, 2), bh)  # (C, W, sum of the row-window counts)
    out, r0 = [], 0
    for size, stride in zip(sizes, strides, strict=True):
        nr = len(range(0, h - size + 1, stride))
        part = cols[:, :, r0:r0 + nr].transpose(1, 2)  # (C, rows, W)
        out.append(torch.matmul(part, _band(w, size, stride, t.dtype)).reshape(c, -1))
        r0 += nr
    return out


def _window_index(h: int, w: int, size: int, stride: int) -> torch.Tensor:
    """(Nw, size*size) flat positions of each window, row-major within the window."""
    grid = torch.arange(h * w, dtype=torch.float64).view(1, 1, h, w)
    return F.unfold(grid, size, stride=stride)[0].T.round().long()


def project_patches(pool: MultiResNetVLAD, feat: torch.Tensor, sizes: Sequence[int], strides: Sequence[int],
                    pca: PCAWhitening) -> list[torch.Tensor]:
    """``pca(patch_vlads(...))`` per size, (N_size, pca.out_dim), without any K*D-dim vector.

    With ``r_kW = S_kW - m_kW c_k`` (``S_kW = sum_{n in W} a_kn x_n``, ``m_kW = sum a_kn``) and
    the PCA's centre-major blocks ``P_k``, a window's projection is
    ``sum_k P_k r_kW / |r_kW| / sqrt(#blocks)`` (then the bias and L2), where
    ``P_k S_kW`` is a window sum of the (K, dim, N) map ``a_kn P_k x_n`` (dim rather than D
    channels per centre) and ``|r_kW|^2 = a_W^T G_W a_W - 2 m_kW c_k.S_kW +
    m_kW^2 |c_k|^2`` comes from the positions' Gram matrix ``G = X^T X`` within each window.
    """
    if pca.in_dim != pool.output_dim:
        raise MRNetVLADError(f"patches: the patch PCA expects {pca.in_dim}-dim input, the vocabulary gives "
                             f"{pool.output_dim}")
    x, a = _assigned(pool, feat)
    d, k = x.shape[1], a.shape[1]
    h, w = feat.shape[-2:]
    X, A = x.view(d, -1), a.view(k, -1)  # (D, N), (K, N)
    c = pool.centroids.float()
    p_blocks = pca.proj.weight.float().view(-1, k, d).transpose(0, 1)  # (K, dim, D): P_k
    dim = p_blocks.shape[1]
    z = torch.matmul(p_blocks.reshape(k * dim, d), X).view(k, dim, -1) * A.unsqueeze(1)  # a_kn P_k x_n
    pc = torch.einsum("ked,kd->ke", p_blocks, c).double()  # (K, dim): P_k c_k
    gram = X.T @ X  # (N, N): x_n . x_n'
    z_sums = _box_sums(z.view(k * dim, h, w), sizes, strides)  # P_k S_kW per size
    m_sums = _box_sums(A.view(k, h, w), sizes, strides)  # m_kW
    cx_sums = _box_sums((A * (c @ X)).view(k, h, w), sizes, strides)  # c_k . S_kW
    c2 = (c.double() ** 2).sum(1, keepdim=True)  # (K, 1)
    out = []
    for i, (size, stride) in enumerate(zip(sizes, strides, strict=True)):
        idx = _window_index(h, w, size, stride)  # (Nw, p*p)
        aw = A[:, idx].transpose(0, 1).contiguous()  # (Nw, K, p*p)
        gw = gram[idx.unsqueeze(2), idx.unsqueeze(1)].contiguous()  # (Nw, p*p, p*p); indexing leaves it strided
        s2 = (torch.bmm(aw, gw) * aw).sum(-1).T.double()  # (K, Nw): |S_kW|^2 (terms <= 1: float32 is exact enough)
        m = m_sums[i].double()  # (K, Nw)
        norm2 = s2 - 2 * m * cx_sums[i].double() + m * m * c2
        norm = norm2.clamp_min(0).sqrt()
        inv = 1.0 / norm.clamp_min(1e-12)  # F.normalize's eps
        blocks = (norm * inv).pow(2).sum(0).sqrt().clamp_min(1e-12)  # (Nw,): |concat of the blocks|
        zw = z_sums[i].view(k, dim, -1)  # (K, dim, Nw): P_k S_kW
        y = (zw * inv.float().unsqueeze(1)).sum(0).double() - pc.T @ (m * inv)  # (dim, Nw)
        y = (y / blocks).T.float() + pca.proj.bias.float()
        out.append(F.normalize(y, p=2, dim=1))
    return out


def map_sizes(levels: Sequence[torch.Tensor], factors: Sequence[int]) -> dict[int, tuple[int, int]]:
    """``{level factor: (h, w)}`` of encoded level maps."""
    return {int(f): (int(m.shape[-2]), int(m.shape[-1])) for f, m in zip(factors, levels, strict=True)}


def image_patches(pool: MultiResNetVLAD, maps: Sequence[torch.Tensor], spec: PatchSpec, cell: int,
                  pca: PCAWhitening | None = None, image: str = "image") -> PatchSet:
    """Every patch of one image from its level maps (``maps[i]`` is level ``spec.levels[i]``, each
    (1, D, h, w)): projected descriptors when ``pca`` is given, else the full K*D-dim ones.
    ``cell``: the backbone's output stride in pixels (16 for VGG-16 conv5_3)."""
    spec.check_fits(map_sizes(maps, spec.levels), image)
    descs, centres, sizes, levels = [], [], [], []
    with torch.no_grad():
        for level, feat in zip(spec.levels, maps, strict=True):
            h, w = feat.shape[-2:]
            per_size = (project_patches(pool, feat, spec.sizes, spec.strides, pca) if pca is not None
                        else [patch_vlads(pool, feat, s, st) for s, st in zip(spec.sizes, spec.strides, strict=True)])
            for size, stride, d in zip(spec.sizes, spec.strides, per_size, strict=True):
                descs.append(d.cpu().numpy())
                centres.append(window_centres(h, w, size, stride, level, cell))
                sizes.append(np.full(d.shape[0], size, dtype=np.int16))
                levels.append(np.full(d.shape[0], level, dtype=np.int16))
    return PatchSet(np.concatenate(descs).astype(np.float32), np.concatenate(centres), np.concatenate(sizes),
                    np.concatenate(levels))
