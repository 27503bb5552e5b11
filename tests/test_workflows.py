"""Two-command workflows: database and queries described apart, ranking without labels,
prediction exports, the model fingerprint in every file, file modes (pairs and hloc's reading
rules: test_workflows_pairs.py)."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from mrnetvlad.data.registry import absolute_spec
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import atomic_path, atomic_write_text, write_json
from mrnetvlad.io.features import list_names, read_fingerprint
from mrnetvlad.io.modes import current_umask
from mrnetvlad.io.pairs import read_pairs
from mrnetvlad.models.checkpoint import read_checkpoint, save_checkpoint
from mrnetvlad.models.fingerprint import model_fingerprint
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.pipelines import extract
from workflow_world import MODEL, N, run_cli


def test_queries_use_the_database_vocabulary_read_only(two_files):
    assert two_files["vocab"].read_bytes() == two_files["vocab_before"]
    fp = read_fingerprint(two_files["db"])
    assert fp is not None and len(fp) == 16 and read_fingerprint(two_files["q"]) == fp
    with np.load(two_files["vocab"]) as data:  # the cache records the model it made (variant-free)
        assert len(str(data["fingerprint"])) == 16
    assert sorted(list_names(two_files["q"]))[:2] == ["query/00.png", "query/01.png"]
    assert sorted(list_names(two_files["db"]))[0] == "db/00.png"


def test_an_existing_vocabulary_refuses_k_means_settings(two_files, places, tmp_path):
    """The file is used as it is: a --vocabulary-seed beside it was once dropped without a word."""
    code, _, err = run_cli(["extract", str(places / "query"), "--out", str(tmp_path / "q.h5"), "--vocabulary",
                            str(two_files["vocab"]), "--vocabulary-seed", "5", *MODEL])
    assert code == 2 and "exists and is used as it is" in err and "--vocabulary-seed 5 is not used" in err, err
    assert not (tmp_path / "q.h5").exists() and two_files["vocab"].read_bytes() == two_files["vocab_before"]


def test_default_cache_of_other_images_is_refused(places, two_files, tmp_path):
    # the database's default cache, next to an output made of the query images: refused, untouched
    out = two_files["dir"] / "db.h5"
    target = tmp_path / "db.h5"
    (tmp_path / "db.h5.vocabulary.npz").write_bytes(two_files["vocab"].read_bytes())
    code, _, err = run_cli(["extract", str(places / "query"), "--out", str(target), *MODEL])
    assert code == 2 and "fitted on other images" in err and "--vocabulary" in err and "delete it" in err
    assert len(err.strip().splitlines()) == 1
    assert (tmp_path / "db.h5.vocabulary.npz").read_bytes() == two_files["vocab_before"] and not target.exists()
    assert out.is_file()


def test_vocabulary_that_does_not_fit_is_one_line(places, tmp_path):
    bad = tmp_path / "v.npz"
    np.savez(bad, centroids=np.ones((64, 100), np.float32), alpha=np.float64(10.0))
    code, _, err = run_cli(["extract", str(places / "db"), "--out", str(tmp_path / "f.h5"), "--vocabulary", str(bad), *MODEL])
    assert code == 2 and "does not fit the model" in err and "(64, 100)" in err and str(bad) in err
    np.savez(bad, centroids=np.ones((64, 512), np.float32), alpha=np.float64(10.0), backbone=np.array("resnet50"))
    code, _, err = run_cli(["extract", str(places / "db"), "--out", str(tmp_path / "f.h5"), "--vocabulary", str(bad), *MODEL])
    assert code == 2 and "resnet50" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "f.h5").exists()


def test_rank_without_labels_and_exports(places, tmp_path, monkeypatch):
    out = tmp_path / "rank"
    code, _, err = run_cli(["rank", str(places / "query"), str(places / "db"), "--out", str(out), "--top-k", "3",
                            "--grid-queries", "3", *MODEL])
    assert code == 0, err
    doc = json.loads((out / "predictions.json").read_text())
    assert doc["format"] == "mrnetvlad-ranking" and doc["num_queries"] == N and len(doc["fingerprint"]) == 16
    assert doc["precision"] == "fp32"
    first = doc["queries"][0]
    assert first["name"] == "query/00.png" and len(first["matches"]) == 3
    sims = [m["similarity"] for m in first["matches"]]
    assert sims == sorted(sims, reverse=True)
    assert sum(q["matches"][0]["name"] == "db/" + q["name"].split("/")[1] for q in doc["queries"]) == N
    assert read_pairs(out / "pairs.txt")[0] == ("query/00.png", first["matches"][0]["name"])
    assert (out / "matches.png").stat().st_size > 1000
    for fmt, header in (("hloc", 0), ("patchnetvlad", 2), ("kapture", 2)):
        f = tmp_path / f"p.{fmt}.txt"
        code, _, err = run_cli(["export-predictions", str(out / "predictions.json"), "--format", fmt, "--out", str(f),
                                "--top-k", "2"])
        assert code == 0, err
        lines = f.read_text().splitlines()
        assert len(lines) == header + 2 * N
        assert read_pairs(f, fmt)[0][:2] == ("query/00.png", first["matches"][0]["name"])
    # a second run into the same folder drawing no figure: the first run's is not left beside it
    code, _, err = run_cli(["rank", str(places / "db"), str(places / "query"), "--out", str(out), "--top-k", "3",
                            "--grid-queries", "0", *MODEL])
    assert code == 0, err
    assert not (out / "matches.png").exists()
    # a third run whose figure fails: none of its outputs replaces the second run's
    before = {n: (out / n).read_bytes() for n in ("predictions.json", "pairs.txt")}
    import mrnetvlad.pipelines.rank as rank_pipeline

    def broken(*a, **k):
        raise MemoryError("figure")

    monkeypatch.setattr(rank_pipeline, "_draw_grid", broken)
    with pytest.raises(MemoryError):
        rank_pipeline.main({"top_k": 2, "weights": "random", "resize": "64x48", "scales": "1,2",
                            "grid_queries": 2}, places / "query", places / "db", out, progress=False)
    assert {n: (out / n).read_bytes() for n in before} == before and sorted(p.name for p in out.iterdir()) == sorted(before)
    monkeypatch.undo()
    # one folder ranked against itself: no query is its own match; --precision reaches the encoder
    code, _, err = run_cli(["rank", str(places / "db"), str(places / "db"), "--out", str(tmp_path / "self"),
                            "--grid-queries", "0", "--precision", "bf16", *MODEL])
    assert code == 0, err
    doc = json.loads((tmp_path / "self" / "predictions.json").read_text())
    assert doc["precision"] == "bf16" and doc["config"]["precision"] == "bf16"
    assert not any(m["name"] == q["name"] for q in doc["queries"] for m in q["matches"])
    assert not (tmp_path / "self" / "matches.png").exists()
    # the queries' folder inside the database's: each query is a database image too, never its own match
    code, _, err = run_cli(["rank", str(places / "query"), str(places), "--out", str(tmp_path / "inside"),
                            "--grid-queries", "0", *MODEL])
    assert code == 0, err
    doc = json.loads((tmp_path / "inside" / "predictions.json").read_text())
    assert not any(m["name"] == q["name"] for q in doc["queries"] for m in q["matches"]), doc["queries"][0]
    os.symlink(places / "db", tmp_path / "dblink")  # the same folder under another name: found by its real path
    code, _, err = run_cli(["rank", str(tmp_path / "dblink"), str(places / "db"), "--out", str(tmp_path / "link"),
                            "--grid-queries", "0", *MODEL])
    assert code == 0, err
    doc = json.loads((tmp_path / "link" / "predictions.json").read_text())
    base = lambda n: n.rsplit("/", 1)[-1]  # noqa: E731 - every image of the fixture is distinct
    assert not any(base(m["name"]) == base(q["name"]) for q in doc["queries"] for m in q["matches"])


def test_a_relative_dataset_is_recorded_absolute(places, tmp_path, monkeypatch):
    """`evaluate --dataset traverses:query,db` recorded the spec as given, so `plot matches` and the
    ground truth of a later `recall` from another folder read other images (or none)."""
    monkeypatch.chdir(places)
    code, _, err = run_cli(["evaluate", "--dataset", "traverses:query,db,0", "--method", "hog", "--json",
                            str(tmp_path / "r.json"), "--bootstrap", "0"])
    assert code == 0, err
    assert json.loads((tmp_path / "r.json").read_text())["config"]["dataset"] == \
        f"traverses:{places / 'query'},{places / 'db'},0"
    assert absolute_spec("corridor") == "corridor" and absolute_spec("vprbench:/a/../b") == "vprbench:/b"
    # --json through a symlink: the predictions lie beside the file it names (they were beside the link)
    (tmp_path / "real").mkdir()
    (tmp_path / "real" / "r.json").write_text("{}")
    (tmp_path / "link.json").symlink_to(tmp_path / "real" / "r.json")
    code, _, err = run_cli(["evaluate", "--dataset", "traverses:query,db,0", "--method", "hog", "--json",
                            str(tmp_path / "link.json"), "--bootstrap", "0"])
    assert code == 0, err
    assert (tmp_path / "link.json").is_symlink() and (tmp_path / "real" / "r.BR.predictions.npz").is_file()
    assert run_cli(["recall", str(tmp_path / "real" / "r.json")])[0] == 0


def test_evaluate_features_one_parent_file_and_exports(places, tmp_path, caplog):
    """One h5 of the parent folder (names ``db/..``, ``query/..``) scored for a dataset of the two
    folders: images are found by their path relative to their own folder."""
    feats = tmp_path / "all.h5"
    assert run_cli(["extract", str(places), "--out", str(feats), *MODEL])[0] == 0
    spec = f"traverses:{places / 'query'},{places / 'db'},0"
    code, _, err = run_cli(["evaluate", "--dataset", spec, "--features", f"{feats},{feats}", "--json",
                            str(tmp_path / "r.json"), "--bootstrap", "0"])
    assert code == 0, err
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["recalls"]["1"] == 1.0 and res["fingerprint"] == read_fingerprint(feats)
    cfg = res["config"]  # the settings the file was made with, not evaluate's defaults (640x480, auto)
    assert (cfg["resize"], cfg["weights"], cfg["scales"]) == ("64x48", "random", "1,2"), cfg
    import shutil  # a file of a folder above the dataset (names P/query/..): found by the tail of each name

    shutil.copytree(places, tmp_path / "up" / "P")
    assert run_cli(["extract", str(tmp_path / "up"), "--out", str(tmp_path / "up.h5"), *MODEL])[0] == 0
    code, _, err = run_cli(["evaluate", "--dataset", f"traverses:{tmp_path / 'up/P/query'},{tmp_path / 'up/P/db'},0",
                            "--features", f"{tmp_path / 'up.h5'},{tmp_path / 'up.h5'}", "--json",
                            str(tmp_path / "up.json"), "--bootstrap", "0"])
    assert code == 0, err
    assert json.loads((tmp_path / "up.json").read_text())["recalls"]["1"] == 1.0
    with np.load(tmp_path / res["predictions_file"]) as z:  # dataset-relative names, not absolute paths
        assert z["query_names"][0] == "query/00.png" and z["database_names"][0] == "db/00.png"
    code, _, err = run_cli(["export-predictions", str(tmp_path / "r.json"), "--format", "kapture", "--out",
                            str(tmp_path / "k.txt"), "--top-k", "1", "--root", "/data/places"])
    assert code == 0, err
    assert read_pairs(tmp_path / "k.txt", "kapture")[0][:2] == ("/data/places/query/00.png", "/data/places/db/00.png")
    code, _, err = run_cli(["evaluate", "--dataset", spec, "--features", f"{feats}", "--json", str(tmp_path / "x.json")])
    assert code == 2 and "Q" in err and "DATABASE.h5" in err
    # settings the file fixed when it was made are refused, not dropped (the file holds BR, fp32)
    for extra, name in ((["--precision", "bf16"], "precision"), (["--variant", "BR+MLR"], "variant"),
                        (["--resize", "32x24"], "resize")):
        code, _, err = run_cli(["evaluate", "--dataset", spec, "--features", f"{feats},{feats}", *extra, "--json",
                                str(tmp_path / "y.json")])
        assert code == 2 and f"{name}: feature file" in err and f"{' '.join(extra)} is not used" in err, err
    assert not (tmp_path / "y.json").exists()
    # the results record the files' precision, not the run's setting; queries made in another are said
    import h5py

    bf16 = tmp_path / "bf16.h5"
    bf16.write_bytes(feats.read_bytes())
    with h5py.File(bf16, "a") as fh:
        fh.attrs["mrnetvlad_config"] = json.dumps(json.loads(fh.attrs["mrnetvlad_config"]) | {"precision": "bf16"})
    code, _, err = run_cli(["evaluate", "--dataset", spec, "--features", f"{bf16},{feats}", "--precision", "auto",
                            "--json", str(tmp_path / "p.json"), "--bootstrap", "0"])
    assert code == 0 and "described in bf16, database" in caplog.text, err
    config = json.loads((tmp_path / "p.json").read_text())["config"]
    assert config["precision"] == "fp32" and config["query_precision"] == "bf16"


def test_checkpoint_carries_the_fingerprint(tmp_path):
    torch.manual_seed(0)
    model = MRNetVLAD({"num_clusters": 4, "scales": "1,2", "resize": [64, 48]})
    save_checkpoint(model, tmp_path / "m.pth")
    assert read_checkpoint(tmp_path / "m.pth")["fingerprint"] == model_fingerprint(model)


@pytest.mark.parametrize(("umask", "mode"), [(0o022, 0o644), (0o077, 0o600)])
def test_files_respect_the_umask(umask, mode, places, tmp_path):
    old = os.umask(umask)
    try:
        assert current_umask() == umask
        atomic_write_text(tmp_path / "a.txt", "x")
        write_json(tmp_path / "b.json", {"a": 1})
        with atomic_path(tmp_path / "c.h5", ".h5.tmp") as tmp, h5py.File(tmp, "w") as fh:
            fh["x"] = np.zeros(3)
        with atomic_path(tmp_path / "d.npz", ".npz") as tmp, open(tmp, "wb") as fh:
            np.savez(fh, x=np.zeros(3))
        extract.main({"weights": "random", "scales": "1,2", "resize": "64x48", "batch_size": 4}, places / "db",
                     tmp_path / "e.h5", progress=False)
    finally:
        os.umask(old)
    for name in ("a.txt", "b.json", "c.h5", "d.npz", "e.h5", "e.h5.vocabulary.npz"):
        assert (tmp_path / name).stat().st_mode & 0o777 == mode, name
    # written again under the other umask (a re-run, a resumed extract): each keeps its own mode, as
    # open() keeps it (a 0600 file re-run under umask 022 became 0644)
    os.umask(0o077 if umask == 0o022 else 0o022)
    try:
        atomic_write_text(tmp_path / "a.txt", "y")
        write_json(tmp_path / "b.json", {"a": 2})
        extract.main({"weights": "random", "scales": "1,2", "resize": "64x48", "batch_size": 4}, places / "db",
                     tmp_path / "e.h5", progress=False)
    finally:
        os.umask(old)
    for name in ("a.txt", "b.json", "e.h5"):
        assert (tmp_path / name).stat().st_mode & 0o777 == mode, name


def test_writes_go_through_symlinks_and_refuse_special_files(tmp_path):
    """An output that is a symlink keeps the link and replaces the file it points to (the rename
    replaced the link itself); a FIFO or a device is refused and left as it is."""
    (tmp_path / "real").mkdir()
    (tmp_path / "real" / "p.txt").write_text("old\n")
    (tmp_path / "link.txt").symlink_to("real/p.txt")
    (tmp_path / "dangling.txt").symlink_to("made/x.txt")
    atomic_write_text(tmp_path / "link.txt", "new\n")
    atomic_write_text(tmp_path / "dangling.txt", "d\n")
    assert (tmp_path / "link.txt").is_symlink() and (tmp_path / "real" / "p.txt").read_text() == "new\n"
    assert (tmp_path / "dangling.txt").is_symlink() and (tmp_path / "made" / "x.txt").read_text() == "d\n"
    os.mkfifo(tmp_path / "fifo")
    for path, kind in ((tmp_path / "fifo", "a FIFO"), (Path("/dev/null"), "a character device")):
        with pytest.raises(MRNetVLADError, match=f"is {kind}, not a regular file"):
            atomic_write_text(path, "x")
    assert stat.S_ISFIFO(os.stat(tmp_path / "fifo").st_mode) and stat.S_ISCHR(os.stat("/dev/null").st_mode)


def test_cluster_records_its_precision_and_seeds_like_evaluate(places, tmp_path, caplog):
    """`cluster --precision` reaches the encoder (it was once dropped without a word) and is recorded
    in the vocabulary and the checkpoint; its k-means seed defaults to evaluate's; a vocabulary
    used in another precision is said."""
    from mrnetvlad.training.clustering import ClusterConfig

    vocab, ckpt = tmp_path / "v.npz", tmp_path / "m.pth"
    spec = f"traverses:{places / 'query'},{places / 'db'},0"
    code, out, err = run_cli(["cluster", "--dataset", spec, "--out", str(vocab), "--checkpoint-out", str(ckpt),
                              "--precision", "bf16", *MODEL])
    assert code == 0, err
    assert "bf16 features" in out
    with np.load(vocab) as data:
        assert str(data["precision"]) == "bf16"
        assert json.loads(str(data["key"]))["conf"]["seed"] == ClusterConfig().seed
    assert read_checkpoint(ckpt)["vocabulary_precision"] == "bf16"
    caplog.set_level("INFO", logger="mrnetvlad")
    code, _, err = run_cli(["extract", str(places / "db"), "--out", str(tmp_path / "f.h5"), "--vocabulary", str(vocab),
                            *MODEL])
    assert code == 0, err
    assert f"vocabulary {vocab}: fitted on bf16 features, describing in fp32" in caplog.text
    # extract's own vocabulary takes --vocabulary-seed (the k-means seed is in the cache's key)
    assert run_cli(["extract", str(places / "db"), "--out", str(tmp_path / "s.h5"), "--vocabulary-seed", "5", *MODEL])[0] == 0
    with np.load(tmp_path / "s.h5.vocabulary.npz") as data:
        assert json.loads(str(data["key"]))["conf"]["seed"] == 5
    # int8 graphs give descriptors, not the features these commands need: refused, nothing written
    for argv, what in ((["cluster", "--dataset", spec, "--out", str(tmp_path / "v8.npz")], "cluster samples encoder"),
                       (["plot", "clusters", str(places / "db" / "00.png"), "--out", str(tmp_path / "c.png")],
                        "the cluster plot draws encoder")):
        code, _, err = run_cli([*argv, "--precision", "int8"])
        assert code == 2 and what in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "v8.npz").exists() and not (tmp_path / "c.png").exists()


def test_second_commands_read_what_the_first_left(places, two_files, tmp_path, caplog):
    """Between commands: rank's output inside its database folder was read as a database image
    (31 of 30); `table` reused the cache of other images whose folders had the same names;
    an extract resumed with the checkpoint typed another way was refused; a traverse missing
    a frame was paired by position without a word."""
    import shutil

    db = tmp_path / "photos"
    shutil.copytree(places / "db", db)
    for _ in range(2):
        code, _, err = run_cli(["rank", str(db), str(db), "--out", str(db / "rank"), "--top-k", "2",
                                "--vocabulary", str(two_files["vocab"]), *MODEL])
        assert code == 0, err
        doc = json.loads((db / "rank" / "predictions.json").read_text())
        assert doc["num_database"] == N and doc["num_queries"] == N  # matches.png of the first run left out
    a, b = tmp_path / "a" / "winter", tmp_path / "b" / "winter"  # both datasets are winter-vs-summer
    for root, shift in ((tmp_path / "a", 0), (tmp_path / "b", 3)):
        for side in ("winter", "summer"):
            (root / side).mkdir(parents=True)
            for i in range(N):
                shutil.copy(places / "db" / f"{(i + shift) % N:02d}.png", root / side / f"{i:02d}.png")
    recalls = []
    caplog.set_level("INFO")
    for root in (a.parent, b.parent):
        spec = f"traverses:{root / 'winter'},{root / 'summer'}"
        code, _, err = run_cli(["table", "--dataset", spec, "--methods", "hog", "--out", str(tmp_path / "tb")])
        assert code == 0, err
        recalls.append(json.loads((tmp_path / "tb" / "table.json").read_text()))
    assert "reused" not in caplog.text  # other images: described again
    ckpt = tmp_path / "m.pth"
    save_checkpoint(_fitted(two_files), ckpt)
    out = tmp_path / "ck.h5"
    assert run_cli(["extract", str(places / "db"), "--checkpoint", str(ckpt), "--out", str(out), "--resize", "64x48"])[0] == 0
    old = os.getcwd()
    os.chdir(tmp_path)
    try:
        code, _, err = run_cli(["extract", str(places / "db"), "--checkpoint", "m.pth", "--out", "ck.h5", "--resize", "64x48"])
    finally:
        os.chdir(old)
    assert code == 0, err
    (b / "03.png").unlink()
    shutil.copy(places / "db" / "00.png", b / "09.png")  # one frame missing, one more at the end
    caplog.clear()
    from mrnetvlad.data.registry import load_dataset

    load_dataset(f"traverses:{b},{b.parent / 'summer'}")
    assert "are at other positions" in caplog.text and "paired by sorted position" in caplog.text


def _fitted(two_files) -> MRNetVLAD:
    from mrnetvlad.pipelines.common import make_model
    from mrnetvlad.training.clustering import load_vocabulary_file

    model = make_model("random", None, "1,2", "64x48")
    load_vocabulary_file(model, two_files["vocab"])
    return model
