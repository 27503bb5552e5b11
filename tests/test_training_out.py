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


def test_a_finished_run_is_not_replaced_and_datasets_are_recorded_absolute(tmp_path, monkeypatch):
    """`train --out R` over R's finished run replaced its checkpoints and history; and the training
    dataset was recorded as given, so `fit-pca` and `--resume` from another folder read other images."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "last.pth").write_bytes(b"a finished run")
    conf = tiny_train_config(train=False, dataset="traverses:q,db,0")
    with pytest.raises(MRNetVLADError, match=r"holds a training run \(last.pth\).*--resume .*run`"):
        train_pipeline.main(conf, tmp_path / "run", progress=False)
    assert (tmp_path / "run" / "last.pth").read_bytes() == b"a finished run"
    seen = {}
    monkeypatch.setattr(train_pipeline, "_run", lambda conf, *a: seen.setdefault("conf", conf))
    train_pipeline.main(tiny_train_config(train=False, dataset="traverses:q,db,0", test_dataset="vprbench:t",
                                          vocabulary="v.npz", prefix_cache="c/p.h5"), tmp_path / "other", progress=False)
    assert (seen["conf"].dataset, seen["conf"].test_dataset, seen["conf"].val_dataset) == (
        f"traverses:{tmp_path / 'q'},{tmp_path / 'db'},0", f"vprbench:{tmp_path / 't'}", None)
    # the caches too: a resume from elsewhere fitted and wrote a second vocabulary there
    assert (seen["conf"].vocabulary, seen["conf"].prefix_cache) == (str(tmp_path / "v.npz"), str(tmp_path / "c/p.h5"))


def test_resume_with_fewer_epochs_than_done_is_refused(tmp_path):
    """`train --resume R --epochs 3` of a run at epoch 6 exited 0 and recorded 3 epochs."""
    import json

    from mrnetvlad.cli.main import main as cli
    from mrnetvlad.config import to_dict
    from mrnetvlad.models.checkpoint import save_checkpoint
    from test_training_utils import tiny_model

    (tmp_path / "run").mkdir()
    conf = to_dict(tiny_train_config(dataset=f"traverses:{tmp_path / 'q'},{tmp_path / 'd'},0", epochs=6))
    save_checkpoint(tiny_model(), tmp_path / "run" / "last.pth", train_config=json.dumps(conf),
                    train_state={"epoch": 6})
    before = (tmp_path / "run" / "last.pth").read_bytes()
    assert cli(["train", "--resume", str(tmp_path / "run"), "--epochs", "3"]) == 2
    assert (tmp_path / "run" / "last.pth").read_bytes() == before


def test_resume_with_another_seed_is_refused(tmp_path, capsys):
    """`train --resume R --seed 5` recorded seed 5 while the run went on with last.pth's random state."""
    import json

    from mrnetvlad.cli.main import main as cli
    from mrnetvlad.config import to_dict
    from mrnetvlad.models.checkpoint import save_checkpoint
    from test_training_utils import tiny_model

    (tmp_path / "run").mkdir()
    conf = to_dict(tiny_train_config(dataset=f"traverses:{tmp_path / 'q'},{tmp_path / 'd'},0", epochs=6, seed=3))
    save_checkpoint(tiny_model(), tmp_path / "run" / "last.pth", train_config=json.dumps(conf),
                    train_state={"epoch": 6})
    before = (tmp_path / "run" / "last.pth").read_bytes()
    assert cli(["train", "--resume", str(tmp_path / "run"), "--seed", "5"]) == 2
    err = capsys.readouterr().err.strip()
    assert "(seed 3), so --seed 5 is not used" in err and "\n" not in err
    assert (tmp_path / "run" / "last.pth").read_bytes() == before


def test_a_training_runs_results_are_read_as_results(tmp_path):
    """`plot recall RUN/results.json` (training's test section) said "expected a results object"."""
    from mrnetvlad.cli.main import main as cli
    from mrnetvlad.evaluation.reader import load_all_results
    from mrnetvlad.evaluation.writer import write_results

    entry = {"recalls": {"1": 0.5, "5": 0.75}, "num_queries": 4, "intervals": {"1": [0.25, 0.75]}}
    write_results(tmp_path / "results.json", {"test": {"BR": entry, "BR+MLR": {**entry, "recalls": {"1": 0.75}}}})
    runs = load_all_results(tmp_path / "results.json")
    assert [(r.label, r.recalls["1"]) for r in runs] == [("results BR", 0.5), ("results BR+MLR", 0.75)]
    assert cli(["plot", "recall", f"{tmp_path / 'results.json'}#BR", "--out", str(tmp_path / "r.png")]) == 0
    assert (tmp_path / "r.png").stat().st_size > 1000
