"""MultiRes-NetVLAD written the simple way: the readable reference for the optimised layer.

Khaliq, Milford, Garg, RA-L 2022, Sec. III-B. An image pyramid ``I^l`` (eq. 1) goes through the
encoder, one feature map ``P^l`` per level (``MRNetVLAD.encode_levels`` gives them). One
vocabulary of K centres ``c_k`` is shared by every level. Each local feature ``P^l_{w,h}``
(L2-normalised first, as NetVLAD does) gets a soft-assignment
``S^l_{w,h,k} = softmax_k(w_k . P^l_{w,h} + b_k)`` that weighs its residual to each centre::

    m^l_k = sum_{w,h} S^l_{w,h,k} (P^l_{w,h} - c_k)      (eq. 5)
    m_k   = sum_l m^l_k                                  (eq. 6)

Each ``m_k`` is L2-normalised over D (intra-normalisation), then the K x D concatenation is
L2-normalised. Summing over the levels is the same as pooling the union of every level's
positions, which is what :func:`reference_mrnetvlad` does: concatenate, assign, then one residual
tensor per centre. :class:`mrnetvlad.models.netvlad.MultiResNetVLAD` computes the same
descriptor without the per-centre loop; ``tests/test_optimised_paths.py`` checks they agree.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def reference_assign(levels: list[torch.Tensor], weight: torch.Tensor,
                     bias: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """The union of the levels' L2-normalised local features and their soft-assignment.

    Args:
        levels: per-level feature maps ``P^l``, each (B, D, H_l, W_l).
        weight: assignment weights ``w_k``, (K, D) (the 1x1 conv's weight, flattened).
        bias: assignment biases ``b_k``, (K,), or None.

    Returns:
        ``x`` (B, D, N) with N = sum_l H_l W_l positions, and ``S`` (B, K, N), a softmax over K.
    """
    x = torch.cat([F.normalize(lv.flatten(2), p=2, dim=1) for lv in levels], dim=2)
    logits = torch.einsum("kd,bdn->bkn", weight, x)
    if bias is not None:
        logits = logits + bias.view(1, -1, 1)
    return x, torch.softmax(logits, dim=1)


def reference_mrnetvlad(levels: list[torch.Tensor], weight: torch.Tensor, bias: torch.Tensor | None,
                        centroids: torch.Tensor) -> torch.Tensor:
    """The normalised (B, K*D) MR-NetVLAD descriptor of the feature levels, by eq. 5-6.

    ``levels``, ``weight`` and ``bias`` as in :func:`reference_assign`; ``centroids`` is the
    shared vocabulary ``c_k``, (K, D).
    """
    x, soft = reference_assign(levels, weight, bias)
    xt = x.transpose(1, 2)  # (B, N, D)
    vlad = x.new_empty(x.shape[0], centroids.shape[0], x.shape[1])  # m: (B, K, D)
    for k in range(centroids.shape[0]):  # m_k: eq. 5 summed over every level's positions (eq. 6)
        vlad[:, k] = ((xt - centroids[k].view(1, 1, -1)) * soft[:, k, :].unsqueeze(-1)).sum(dim=1)
    vlad = F.normalize(vlad, p=2, dim=-1)  # intra-normalisation
    return F.normalize(vlad.flatten(1), p=2, dim=1)
