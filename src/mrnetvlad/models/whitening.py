"""PCA-whitening as a layer: ``y = L2(diag(1/sqrt(lambda + eps)) U^T (x - mu))``.

Fitted on *training* descriptors. When there are fewer samples than dimensions (always the case
for 32768-D VLADs and a few thousand images) the eigenvectors come from the n x n Gram matrix
("dual PCA"), which costs O(n^2 d) instead of O(d^3). The layer is an ``nn.Linear`` so that it
matches the released checkpoints' ``WPCA`` layer (a 1x1 conv with the same weight and bias).
"""

from __future__ import annotations

import logging

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mrnetvlad.errors import MRNetVLADError

log = logging.getLogger(__name__)


def fit_pca_whitening(
    descriptors: np.ndarray,
    dim: int = 4096,
    eps: float = 1e-9,
    whiten: bool = True,
    relative_eps: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Fit PCA(-whitening) on (n, d) descriptors: ``y = weight @ x + bias``.

    Returns ``(weight (k, d) float32, bias (k,) float32, eigenvalues (k,) float64, k)`` with
    ``k = min(dim, n - 1, d)``, the eigenvalues being those of the sample covariance (n - 1 in the
    denominator). Computed in float64 on the n x n Gram matrix (dual) when n < d.
    ``whiten=False`` gives the plain PCA projection; ``relative_eps`` scales ``eps`` by the
    largest eigenvalue.
    """
    x = np.asarray(descriptors)
    if x.ndim != 2 or x.shape[0] < 2:
        raise MRNetVLADError(f"pca: need at least 2 descriptors of shape (n, d), got {x.shape}")
    if not np.isfinite(x).all():
        raise MRNetVLADError("pca: descriptors contain NaN or inf")
    n, d = x.shape
    k = min(dim, n - 1, d)
    if k < dim:
        log.warning("pca: %d samples of %d dims allow only %d components (asked %d)", n, d, k, dim)
    mu = x.mean(axis=0, dtype=np.float64)
    # Centre in chunks to keep float64 copies of the whole set out of memory where n*d is large.
    if n < d:
        gram = np.zeros((n, n), dtype=np.float64)
        step = max(1, int(2**26 // max(d, 1)))
        xc_rows = [slice(i, min(n, i + step)) for i in range(0, n, step)]
        blocks = [(x[s].astype(np.float64) - mu) for s in xc_rows]
        for i, bi in enumerate(blocks):
            for j in range(i, len(blocks)):
                g = bi @ blocks[j].T
                gram[xc_rows[i], xc_rows[j]] = g
                gram[xc_rows[j], xc_rows[i]] = g.T
        evals, evecs = np.linalg.eigh(gram)
        order = np.argsort(evals)[::-1][:k]
        evals, evecs = evals[order], evecs[:, order]
        evals = np.maximum(evals, 0.0)
        # U = Xc^T V / sqrt(lambda_gram): unit eigenvectors of the scatter matrix.
        u = np.zeros((d, k), dtype=np.float64)
        for s, bi in zip(xc_rows, blocks):
            u += bi.T @ evecs[s]
        u /= np.sqrt(np.maximum(evals, 1e-30))
        cov_evals = evals / (n - 1)
    else:
        xc = x.astype(np.float64) - mu
        cov = xc.T @ xc / (n - 1)
        evals, evecs = np.linalg.eigh(cov)
        order = np.argsort(evals)[::-1][:k]
        cov_evals, u = np.maximum(evals[order], 0.0), evecs[:, order]
    if relative_eps:
        eps = eps * float(cov_evals.max() if cov_evals.size else 1.0)
    scale = 1.0 / np.sqrt(cov_evals + eps) if whiten else np.ones_like(cov_evals)
    weight = (u * scale).T  # (k, d)
    bias = -weight @ mu
    return weight.astype(np.float32), bias.astype(np.float32), cov_evals, k


class PCAWhitening(nn.Module):
    """Linear PCA-whitening projection followed by L2 normalisation."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.in_dim, self.out_dim = in_dim, out_dim
        self.proj = nn.Linear(in_dim, out_dim)

    @classmethod
    def fit(cls, descriptors: np.ndarray, dim: int = 4096, eps: float = 1e-9, whiten: bool = True) -> PCAWhitening:
        """Fit on (n, d) training descriptors; the output dim is min(dim, n - 1, d).

        ``whiten=False``: the plain PCA projection (then L2 normalisation).
        """
        weight, bias, _, k = fit_pca_whitening(descriptors, dim, eps, whiten=whiten)
        layer = cls(weight.shape[1], k)
        with torch.no_grad():
            layer.proj.weight.copy_(torch.from_numpy(weight))
            layer.proj.bias.copy_(torch.from_numpy(bias))
        return layer

    def forward(self, x: torch.Tensor, normalize: bool = True) -> torch.Tensor:
        if x.shape[-1] != self.in_dim:
            raise MRNetVLADError(f"pca: descriptor has {x.shape[-1]} dims, this PCA expects {self.in_dim}")
        y = self.proj(x)
        return F.normalize(y, p=2, dim=-1) if normalize else y
