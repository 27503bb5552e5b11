"""One training writes an output folder at a time, and a refused one leaves no folder behind."""

from __future__ import annotations

import pytest

from mrnetvlad.errors import Conflict, MRNetVLADError
from mrnetvlad.io.locks import writer_lock
from mrnetvlad.pipelines import train as train_pipeline
from test_training_utils import tiny_train_config


def test_a_second_training_into_one_folder_is_refused_at_once(tmp_path):
    """Two trainings into one --out overwrote each other's last.pth, best.pth and history."""
    run = tmp_path / "run"
    run.mkdir()
    conf = tiny_train_config(train=False, dataset=f"traverses:{tmp_path / 'none'},{tmp_path / 'none'},0")
    with writer_lock(run / "lock", "", str):  # the first training
        with pytest.raises(Conflict, match=r"output folder .*run: another training \(process \d+\) writes into it"):
            train_pipeline.main(conf, run, progress=False)  # refused before its dataset is even read
    assert [p.name for p in run.iterdir()] == ["lock"]


def test_a_refused_training_leaves_no_folder(tmp_path):
    conf = tiny_train_config(train=False, dataset=f"traverses:{tmp_path / 'none'},{tmp_path / 'none'},0")
    with pytest.raises(MRNetVLADError):
        train_pipeline.main(conf, tmp_path / "new" / "run", progress=False)
    assert list(tmp_path.iterdir()) == []
