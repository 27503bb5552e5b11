"""PCA-whitening: identity covariance on training data, dual PCA = primal PCA."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.whitening import PCAWhitening, fit_pca_whitening


def _data(n, d, seed=0):
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(d, d)) * rng.uniform(0.1, 3, size=d)
    return (rng.normal(size=(n, d)) @ basis + rng.normal(size=d)).astype(np.float32)


@pytest.mark.parametrize("n,d,dim", [(400, 32, 16), (60, 300, 40)])  # primal and dual
def test_whitened_training_descriptors_have_identity_covariance(n, d, dim):
    x = _data(n, d)
    layer = PCAWhitening.fit(x, dim=dim)
    assert layer.out_dim == dim
    with torch.no_grad():
        y = layer(torch.from_numpy(x), normalize=False).double().numpy()
    cov = np.cov(y, rowvar=False)
    assert np.allclose(cov, np.eye(dim), atol=1e-3), np.abs(cov - np.eye(dim)).max()
    assert np.allclose(y.mean(0), 0, atol=1e-3)


def test_dual_matches_primal_projection():
    x = _data(50, 40)
    w_dual, b_dual, ev_dual, _ = fit_pca_whitening(x[:, :40], dim=20)  # n > d: primal
    x2 = x[:30]  # n < d: dual
    w2, b2, ev2, k2 = fit_pca_whitening(x2, dim=10)
    # primal on the same small set, computed directly
    xc = x2.astype(np.float64) - x2.mean(0)
    evals, evecs = np.linalg.eigh(xc.T @ xc / (len(x2) - 1))
    order = np.argsort(evals)[::-1][:10]
    assert np.allclose(ev2, evals[order], rtol=1e-6)
    # eigenvectors agree up to sign
    u_primal = evecs[:, order]
    u_dual = (w2.T * np.sqrt(ev2 + 1e-9)).astype(np.float64)
    dots = np.abs(np.sum(u_primal * u_dual, axis=0))
    assert np.allclose(dots, 1.0, atol=1e-4)
    assert k2 == 10 and w_dual.shape == (20, 40)


def test_dimension_clamped_to_samples_minus_one():
    layer = PCAWhitening.fit(_data(10, 64), dim=4096)
    assert layer.out_dim == 9


def test_output_l2_normalised_and_errors():
    layer = PCAWhitening.fit(_data(100, 20), dim=8)
    y = layer(torch.randn(5, 20))
    assert torch.allclose(y.norm(dim=1), torch.ones(5), atol=1e-5)
    with pytest.raises(MRNetVLADError, match="expects 20"):
        layer(torch.randn(2, 21))
    bad = _data(10, 5)
    bad[0, 0] = np.nan
    with pytest.raises(MRNetVLADError, match="NaN"):
        fit_pca_whitening(bad, 3)
