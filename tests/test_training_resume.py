"""An interrupted run resumed from its checkpoint ends with the uninterrupted run's parameters
(deterministic CPU; tolerance 1e-6 absolute), and checkpoints load with weights_only=True."""

from __future__ import annotations

import pytest
import torch

from mrnetvlad.pipelines.train import prepare_prefix, train_config_record
from mrnetvlad.training.trainer import Trainer, TrainerConfig
from test_training_utils import init_vocabulary, make_tiny_set, tiny_model, tiny_train_config


class _Interrupt(Exception):
    pass


def _run(ds, out, callback=None, resume=False):
    conf = tiny_train_config(epochs=2, cache_refresh=100, batch_queries=2)
    model = tiny_model(seed=1)
    prefix = prepare_prefix(conf, model, [ds], progress=False)
    init_vocabulary(model, prefix, ds.database)
    trainer = Trainer(conf, model, ds, out, prefix=prefix, progress=False, step_callback=callback,
                      extras=train_config_record(conf))
    if resume:
        trainer.load(out / "last.pth")
    trainer.fit()
    return trainer


def test_resume_reproduces_uninterrupted_run(tmp_path):
    ds = make_tiny_set(tmp_path / "img", n=4)
    full = _run(ds, tmp_path / "a")
    steps_epoch1 = full.history[0]["steps"]

    def interrupt(trainer, step):
        if step == steps_epoch1 + 1:  # in the middle of epoch 2
            raise _Interrupt

    with pytest.raises(_Interrupt):
        _run(ds, tmp_path / "b", interrupt)
    data = torch.load(tmp_path / "b" / "last.pth", weights_only=True)
    assert data["train_state"]["epoch"] == 1
    resumed = _run(ds, tmp_path / "b", resume=True)
    assert resumed.global_step == full.global_step and resumed.epoch == 2
    a = dict(full.model.named_parameters())
    b = dict(resumed.model.named_parameters())
    diffs = {k: (a[k] - b[k]).abs().max().item() for k in a}
    assert max(diffs.values()) < 1e-6, diffs
    moved = (a["pool.centroids"] - tiny_model(seed=1).pool.centroids).abs().max().item()
    assert moved > 1e-5  # training did change the parameters
    assert full.history[-1]["loss"] == pytest.approx(resumed.history[-1]["loss"], abs=1e-6)
    for key in ("optimizer", "scheduler", "negative_cache", "rng", "train_config", "config"):
        assert key in data


def test_history_records_the_lr_each_epoch_ran_at(tmp_path):
    """With lr_step 1 the log and history said 0.005 for an epoch run at 0.01 (read after the step)."""
    ds = make_tiny_set(tmp_path / "img", n=4)
    conf = tiny_train_config(epochs=2, cache_refresh=100, batch_queries=2, lr=0.01, lr_step=1, lr_gamma=0.5)
    model = tiny_model(seed=1)
    prefix = prepare_prefix(conf, model, [ds], progress=False)
    init_vocabulary(model, prefix, ds.database)
    seen = []
    trainer = Trainer(conf, model, ds, tmp_path / "run", prefix=prefix, progress=False,
                      step_callback=lambda t, step: seen.append((t.epoch + 1, t.optimizer.param_groups[0]["lr"])),
                      extras=train_config_record(conf))
    history = trainer.fit()
    ran = dict(seen)  # epoch -> the lr its steps used
    assert [h["lr"] for h in history] == [ran[1], ran[2]] == pytest.approx([0.01, 0.005])


def test_trainer_needs_only_its_own_settings(tmp_path):
    """The trainer runs from a bare TrainerConfig (no run fields); checkpoint extras are the caller's."""
    ds = make_tiny_set(tmp_path / "img", n=4)
    run = tiny_train_config(epochs=1, cache_refresh=100, batch_queries=2)
    model = tiny_model(seed=1)
    prefix = prepare_prefix(run, model, [ds], progress=False)
    init_vocabulary(model, prefix, ds.database)
    own = {name: getattr(run, name) for name in TrainerConfig.__dataclass_fields__}
    trainer = Trainer(TrainerConfig(**own), model, ds, tmp_path / "out", prefix=prefix, progress=False,
                      extras={"note": "from the caller"})
    trainer.fit()
    data = torch.load(tmp_path / "out" / "last.pth", weights_only=True)
    assert data["train_state"]["epoch"] == 1 and data["note"] == "from the caller"
    assert "train_config" not in data  # the run's record is the run's to add
    assert not hasattr(trainer.conf, "dataset")
