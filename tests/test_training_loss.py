"""Triplet loss: the reference's convention, and one SGD step lowers it on a fixed batch."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from mrnetvlad.training.loss import TripletLoss
from mrnetvlad.training.mining import Triplet
from mrnetvlad.training.trainer import Trainer
from test_training_utils import init_vocabulary, make_tiny_set, tiny_model, tiny_train_config


def test_matches_reference_triplet_margin_loss():
    g = torch.Generator().manual_seed(0)
    a, p, n = (F.normalize(torch.randn(12, 16, generator=g), dim=1) for _ in range(3))
    ref = torch.nn.TripletMarginLoss(margin=math.sqrt(0.1), p=2, reduction="sum")(a, p, n) / 12
    assert torch.allclose(TripletLoss(0.1)(a, p, n), ref, atol=1e-6)
    sq = TripletLoss(0.1, distance="squared")(a, p, n)
    manual = torch.clamp(((a - p + 1e-6) ** 2).sum(1) - ((a - n + 1e-6) ** 2).sum(1) + 0.1, min=0).mean()
    assert torch.allclose(sq, manual, atol=1e-6)


def test_one_step_decreases_loss_on_fixed_batch(tmp_path):
    import numpy as np

    from mrnetvlad.pipelines.train import prepare_prefix

    ds = make_tiny_set(tmp_path / "img", n=6)
    conf = tiny_train_config(lr=1e-4, momentum=0.0, weight_decay=0.0)
    model = tiny_model()
    prefix = prepare_prefix(conf, model, [ds], progress=False)
    init_vocabulary(model, prefix, ds.database)
    trainer = Trainer(conf, model, ds, None, prefix=prefix, progress=False)
    batch = [Triplet(0, 0, np.array([1, 2, 3])), Triplet(4, 4, np.array([5, 2]))]

    def batch_loss() -> float:
        with torch.no_grad():
            idx = [0, 4, 6 + 0, 6 + 4, 7, 8, 9, 11, 8]
            d = trainer.encoder.descriptors(idx)
            q = d[[0, 0, 0, 1, 1]]
            p = d[[2, 2, 2, 3, 3]]
            return float(trainer.loss_fn(q, p, d[4:], normaliser=5.0))

    before = batch_loss()
    assert before > 0
    step_loss = trainer.step(batch)
    assert abs(step_loss - before) < 1e-5  # the step optimised exactly this loss
    after = batch_loss()
    assert after < before
