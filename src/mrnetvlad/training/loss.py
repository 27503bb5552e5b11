"""Max-margin triplet loss (paper eq. 7), in the NetVLAD reference's convention.

``t = sum_{q, n} max(0, phi(q, p) - phi(q, n) + m)`` with ``phi`` the *plain* Euclidean distance
and ``m = sqrt(g)``, g = 0.1 (Nanne/pytorch-NetVlad: ``TripletMarginLoss(margin=g**0.5, p=2,
reduction="sum")`` divided by the number of negatives in the batch, i.e. the mean over triplets).
``distance="squared"`` uses squared distances and margin g instead.
"""

from __future__ import annotations

import torch
from torch import nn

from mrnetvlad.training.mining import effective_margin


class TripletLoss(nn.Module):
    """Triplet loss over (query, positive, negative) descriptor rows.

    Args:
        margin: the paper's g (0.1).
        distance: ``"plain"`` (reference; margin sqrt(g)) or ``"squared"`` (margin g).
    """

    def __init__(self, margin: float = 0.1, distance: str = "plain") -> None:
        super().__init__()
        self.distance = distance
        self.margin = effective_margin(margin, distance)

    def dist(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        # Same eps as torch's pairwise_distance (used by nn.TripletMarginLoss).
        d = torch.linalg.vector_norm(a - b + 1e-6, dim=-1)
        return d if self.distance == "plain" else d * d

    def forward(
        self, anchor: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor, normaliser: float | None = None
    ) -> torch.Tensor:
        """Sum of hinge terms divided by ``normaliser`` (default: the number of triplets)."""
        hinge = torch.clamp(self.dist(anchor, positive) - self.dist(anchor, negative) + self.margin, min=0.0)
        return hinge.sum() / (normaliser if normaliser is not None else max(1, hinge.numel()))
