"""Results files and the recall / compare / plot commands, on files ``evaluate`` writes and on
the paper's files."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from mrnetvlad.cli.main import main
from mrnetvlad.data.dataset import Dataset
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.intervals import bootstrap_recall_intervals, mcnemar_exact
from mrnetvlad.evaluation.reader import load_all_results, load_results
from mrnetvlad.evaluation.recall import correct_at_n, first_correct_rank
from mrnetvlad.evaluation.writer import (
    RESULTS_FORMAT,
    RESULTS_VERSION,
    write_predictions,
    write_results,
)
from mrnetvlad.io import atomic_path
from mrnetvlad.pipelines.evaluate import EvaluateConfig, score_and_write
from mrnetvlad.pipelines.methods import MethodOutput
from mrnetvlad.pipelines.score import compare_runs, dataset_ground_truth


def _dataset(nq=40, ndb=60, seed=0):
    rng = np.random.default_rng(seed)
    pos = [np.sort(rng.choice(ndb, size=2, replace=False)) for _ in range(nq)]
    return Dataset(name="toy", queries=[f"q{i}.jpg" for i in range(nq)],
                   database=[f"d{i}.jpg" for i in range(ndb)], positives=pos)


def _predictions(ds, p_hit, seed):
    rng = np.random.default_rng(seed)
    preds = np.empty((ds.num_queries, 10), dtype=np.int64)
    for i, pos in enumerate(ds.positives):
        others = np.setdiff1d(np.arange(ds.num_database), pos)
        row = rng.choice(others, 10, replace=False)
        if rng.random() < p_hit:
            row[rng.integers(0, 3)] = pos[0]
        preds[i] = row
    return preds


def _evaluate(path, ds, rankings, sims=None, n_boot=0, seed=0):
    """Write ``path`` the way ``mrnetvlad evaluate`` does, from given rankings (``{variant: preds}``
    or one array for BR): the method's own ranking stands in for the search."""
    if not isinstance(rankings, dict):
        rankings = {"BR": rankings}
    outputs = {v: MethodOutput(v, np.zeros((ds.num_queries, 4), np.float32), np.zeros((ds.num_database, 4), np.float32),
                               {"note": "test ranking"}, (p, np.ones(p.shape, np.float32) if sims is None else sims))
               for v, p in rankings.items()}
    conf = EvaluateConfig(dataset=ds.name, variants=list(rankings), method="hog", bootstrap=n_boot, seed=seed)
    score_and_write(ds, outputs, conf, path)
    return path


def test_evaluate_file_reloads(tmp_path):
    ds = _dataset()
    preds = _predictions(ds, 0.6, 1)
    sims = np.sort(np.random.default_rng(0).random(preds.shape).astype(np.float32), axis=1)[:, ::-1]
    out = _evaluate(tmp_path / "run.json", ds, preds, sims, n_boot=300)
    doc = json.loads(out.read_text())
    assert list(doc)[:2] == ["format", "version"]
    assert (doc["format"], doc["version"]) == (RESULTS_FORMAT, RESULTS_VERSION) == ("mrnetvlad-results", 1)
    assert set(doc["recalls"]) == {"1", "5", "10"}  # 20 > k dropped
    assert doc["num_queries"] == 40 and doc["predictions_file"] == "run.BR.predictions.npz"
    assert doc["config"]["bootstrap"] == 300 and doc["config"]["dataset"] == "toy"
    assert set(doc) == {"format", "version", "dataset", "variant", "method", "recalls", "intervals", "num_queries",
                        "num_database", "descriptor_dim", "fingerprint", "index", "predictions_file",
                        "predictions_sha256", "config",
                        "auc_pr", "recall_at_100_precision", "precision_at_recall", "pr_curve"}
    run = load_results(out)
    assert run.source == "mrnetvlad" and run.has_predictions and run.version == 1
    np.testing.assert_array_equal(run.predictions, preds)
    np.testing.assert_array_equal(run.similarities, sims)
    assert all(np.array_equal(a, b) for a, b in zip(run.positives, ds.positives, strict=True))
    ranks = first_correct_rank(preds, ds.positives)
    assert doc["recalls"]["1"] == np.mean(ranks == 0)
    # the stored intervals are the scorer's: same resamples, same seed, same bounds
    assert doc["intervals"] == bootstrap_recall_intervals(ranks, (1, 5, 10), 300, seed=0)
    assert not list(tmp_path.glob(".*tmp"))


def test_recall_rescores_an_evaluate_file_to_its_own_numbers(tmp_path):
    ds = _dataset()
    out = _evaluate(tmp_path / "run.json", ds, _predictions(ds, 0.6, 2), n_boot=400, seed=3)
    stored = json.loads(out.read_text())
    rc = main(["recall", str(out), "--ns", "1,5,10", "--bootstrap", "400", "--seed", "3",
               "--json", str(tmp_path / "s.json")])
    doc = json.loads((tmp_path / "s.json").read_text())
    assert rc == 0 and doc["recalls"] == stored["recalls"] and doc["matches_stored"] is True
    assert doc["intervals"]["recalls"] == stored["intervals"]


def test_multi_variant_file_has_the_version_at_the_top(tmp_path):
    ds = _dataset()
    out = _evaluate(tmp_path / "run.json", ds, {"BR": _predictions(ds, 0.5, 1), "BR+MLR": _predictions(ds, 0.8, 2)})
    doc = json.loads(out.read_text())
    assert list(doc) == ["format", "version", "variants", "config"]
    assert all("version" not in e for e in doc["variants"].values())
    assert (tmp_path / "run.BR_MLR.predictions.npz").is_file()
    runs = load_all_results(out)
    assert [r.label for r in runs] == ["run BR", "run BR+MLR"] and all(r.version == 1 for r in runs)
    assert load_results(f"{out}#BR+MLR").recalls == doc["variants"]["BR+MLR"]["recalls"]
    assert load_results(f"{out}#br+mlr").recalls == doc["variants"]["BR+MLR"]["recalls"]  # the spelling is plain
    with pytest.raises(MRNetVLADError, match=r"holds variants BR, BR\+MLR; #BR\+SPC is not one of them"):
        load_results(f"{out}#BR+SPC")


@pytest.mark.parametrize("fields,msg", [
    ({"version": 2}, "results version 2 is newer than this mrnetvlad reads (up to 1)"),
    ({"version": "1"}, "'version' must be an integer >= 1"),
    ({"format": "other-results", "version": 1}, "'format' is 'other-results'"),
])
def test_reader_refuses_unknown_versions(tmp_path, capsys, fields, msg):
    f = tmp_path / "r.json"
    f.write_text(json.dumps({**fields, "recalls": {"1": 0.5}, "num_queries": 2}))
    with pytest.raises(MRNetVLADError, match="r.json: " + msg.replace("(", r"\(").replace(")", r"\)")):
        load_results(f)
    assert main(["recall", str(f)]) == 2
    err = capsys.readouterr().err.strip()
    assert msg in err and "\n" not in err


def test_results_writer_is_atomic_and_validates(tmp_path):
    target = tmp_path / "r.json"
    write_results(target, {"recalls": {"1": 0.5}, "num_queries": 2})
    before = target.read_text()
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half written")
        raise RuntimeError("crash mid-write")
    assert target.read_text() == before  # failed write left the old file untouched
    assert not list(tmp_path.glob(".r.json.*"))  # and no temp file behind
    with pytest.raises(RuntimeError), atomic_path(tmp_path / "new" / "sub" / "m.onnx"):
        raise RuntimeError("tracing failed")  # `export --out new/sub/m.onnx` left new/sub/ behind
    assert not (tmp_path / "new").exists()
    doc = write_results(target, {"recalls": {"1": 0.75}, "num_queries": 4})
    assert json.loads(target.read_text()) == doc and doc["recalls"] == {"1": 0.75} and doc["version"] == 1
    with pytest.raises(MRNetVLADError, match="'version' is reserved"):
        write_results(target, {"version": 3, "recalls": {}})
    with pytest.raises(MRNetVLADError, match="3 ground-truth rows for 2 queries"):
        write_predictions(tmp_path / "p.npz", np.zeros((2, 3), dtype=np.int64),
                          positives=[np.array([0])] * 3)


def test_reader_accepts_unversioned_files(tmp_path):
    """Older results: no version fields, an npz with 'predictions'/'queries' keys; read as version 1."""
    preds = np.array([[0, 1], [1, 0]])
    np.savez(tmp_path / "x.predictions.npz", predictions=preds, similarities=np.ones((2, 2), np.float32),
             queries=np.array(["a", "b"]), db_group_size=np.int64(1),
             positives_flat=np.array([0, 0]), positives_offsets=np.array([0, 1, 2]))
    doc = {"variants": {"BR": {"recalls": {"1": 0.5}, "intervals": {"1": [0.1, 0.9]}, "num_queries": 2,
                               "predictions_file": "x.predictions.npz", "config": {}}}}
    (tmp_path / "x.json").write_text(json.dumps(doc))
    run = load_results(tmp_path / "x.json")
    assert run.version is None and run.recalls == {"1": 0.5}
    assert run.query_names == ["a", "b"] and run.intervals["recalls"]["1"] == [0.1, 0.9]
    assert list(first_correct_rank(run.predictions, run.positives)) == [0, 1]
    with pytest.raises(MRNetVLADError, match="choose one"):
        load_results(tmp_path / "x.json", variant="BR+MLR")


def test_reader_rebuilds_missing_ground_truth_from_dataset_spec(tmp_path):
    from PIL import Image

    root = tmp_path / "vpr"
    for sub in ("query", "ref"):
        for i in range(3):
            (root / sub).mkdir(parents=True, exist_ok=True)
            Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(root / sub / f"{i}.jpg")
    gt = np.empty((3, 2), dtype=object)
    for i in range(3):
        gt[i, 0], gt[i, 1] = i, [i]
    np.save(root / "ground_truth_new.npy", gt, allow_pickle=True)
    np.savez(tmp_path / "p.npz", predictions=np.array([[0, 1], [2, 1], [0, 2]]),
             queries=np.array([str(root / "query" / f"{i}.jpg") for i in range(3)]))
    doc = {"variants": {"BR": {"recalls": {"1": 1 / 3}, "num_queries": 3, "predictions_file": "p.npz",
                               "config": {"dataset": f"vprbench:{root}"}},
                        "BR+MLR": {"recalls": {"1": 1 / 3}, "num_queries": 3, "predictions_file": "p.npz",
                                   "config": {"dataset": f"vprbench:{root}"}}}}
    (tmp_path / "r.json").write_text(json.dumps(doc))
    assert load_results(f"{tmp_path / 'r.json'}#BR").positives is None  # the reader loads no dataset
    run = load_results(f"{tmp_path / 'r.json'}#BR", ground_truth=dataset_ground_truth)
    assert [list(p) for p in run.positives] == [[0], [1], [2]]
    assert list(first_correct_rank(run.predictions, run.positives)) == [0, 1, 1]
    rc = main(["recall", str(tmp_path / "r.json"), "--ns", "1,2", "--bootstrap", "0",
               "--json", str(tmp_path / "s.json")])
    out = json.loads((tmp_path / "s.json").read_text())
    assert rc == 0 and [r["recalls"] for r in out["runs"]] == [{"1": 1 / 3, "2": 1.0}] * 2
    assert all(r["matches_stored"] for r in out["runs"])


def test_compare_refuses_different_queries(tmp_path):
    ds = _dataset()
    a = _evaluate(tmp_path / "a.json", ds, _predictions(ds, 0.5, 1))
    ds2 = _dataset(seed=5)
    b = _evaluate(tmp_path / "b.json", ds2, _predictions(ds2, 0.5, 2))
    with pytest.raises(MRNetVLADError, match="positives of query"):
        compare_runs(load_results(a), load_results(b), ns=(1,), n_boot=10)
    rc = main(["compare", str(a), str(b), "--bootstrap", "10"])
    assert rc == 2


def test_cli_recall_on_our_file(tmp_path, capsys):
    ds = _dataset()
    preds = _predictions(ds, 0.7, 3)
    run = _evaluate(tmp_path / "run.json", ds, preds, n_boot=100)
    rc = main(["recall", str(run), "--json", str(tmp_path / "score.json"), "--ns", "1,5", "--bootstrap", "200"])
    assert rc == 0
    doc = json.loads((tmp_path / "score.json").read_text())
    assert doc["matches_stored"] is True and set(doc["recalls"]) == {"1", "5"}
    assert "matches the file's recalls exactly" in capsys.readouterr().out


def test_default_ns_are_those_the_predictions_reach(tmp_path, capsys):
    """A run with 10 candidates per query: recall and compare score it at 1, 5, 10 as evaluate
    did (recall refused it for Recall@20; compare printed R@20..100 as R@10's value)."""
    ds = _dataset()
    a = _evaluate(tmp_path / "a.json", ds, _predictions(ds, 0.7, 3))
    b = _evaluate(tmp_path / "b.json", ds, _predictions(ds, 0.4, 4))
    assert main(["recall", str(a), "--bootstrap", "0", "--json", str(tmp_path / "s.json")]) == 0
    assert set(json.loads((tmp_path / "s.json").read_text())["recalls"]) == {"1", "5", "10"}
    assert main(["compare", str(a), str(b), "--bootstrap", "10", "--json", str(tmp_path / "c.json")]) == 0
    assert set(json.loads((tmp_path / "c.json").read_text())["difference"]) == {"1", "5", "10"}
    capsys.readouterr()
    for argv in (["recall", str(a)], ["compare", str(a), str(b)]):
        assert main([*argv, "--ns", "1,20", "--bootstrap", "10"]) == 2
        assert "hold 10 candidates per query; cannot compute Recall@20" in capsys.readouterr().err


def test_predictions_of_another_run_or_broken_are_one_line(tmp_path, capsys):
    """A predictions file replaced by another run's (copied over, or a second run to the same --json)
    was scored as this run's (recall said DIFFERS, exit 0; compare and export took it); a broken one
    was a traceback; kapture's score column was written as 0.000000 when no similarities were kept."""
    ds = _dataset()
    a = _evaluate(tmp_path / "a.json", ds, _predictions(ds, 0.7, 3))
    b = _evaluate(tmp_path / "b.json", ds, _predictions(ds, 0.4, 4))
    npz = tmp_path / "a.BR.predictions.npz"
    good = npz.read_bytes()
    capsys.readouterr()

    def refused(argv, *msg):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "Traceback" not in err and all(m in err for m in msg), err

    npz.write_bytes((tmp_path / "b.BR.predictions.npz").read_bytes())
    for argv in (["recall", str(a)], ["compare", str(a), str(b), "--bootstrap", "10"],
                 ["export-predictions", str(a), "--out", str(tmp_path / "p.txt")]):
        refused(argv, str(npz), "is not the one", "a.json")
    npz.write_bytes(good[:1000])
    doc = json.loads(a.read_text())
    del doc["predictions_sha256"]  # a file of an earlier release: no digest, still read with care
    a.write_text(json.dumps(doc))
    refused(["recall", str(a)], str(npz), "cannot read")
    arrays = dict(np.load(io.BytesIO(good)))
    arrays["indices"] = np.where(arrays["indices"] == 0, np.nan, arrays["indices"])
    with open(npz, "wb") as fh:
        np.savez(fh, **arrays)
    refused(["export-predictions", str(a), "--out", str(tmp_path / "p.txt")], "'indices' must be", "integer")
    arrays = dict(np.load(io.BytesIO(good)))
    del arrays["similarities"]
    with open(npz, "wb") as fh:
        np.savez(fh, **arrays)
    refused(["export-predictions", str(a), "--format", "kapture", "--out", str(tmp_path / "k.txt")], "no similarities")
    assert main(["export-predictions", str(a), "--format", "hloc", "--out", str(tmp_path / "h.txt")]) == 0
    assert not (tmp_path / "p.txt").exists() and not (tmp_path / "k.txt").exists()


def test_outputs_that_are_inputs_are_refused(tmp_path, capsys):
    """`recall a.json --json a.json` replaced the run with its scores (the run was gone); the
    same for compare, plot and export-predictions over the results or its predictions file."""
    ds = _dataset()
    a = _evaluate(tmp_path / "a.json", ds, _predictions(ds, 0.7, 3))
    b = _evaluate(tmp_path / "b.json", ds, _predictions(ds, 0.4, 4))
    npz = tmp_path / "a.BR.predictions.npz"
    (tmp_path / "link.json").symlink_to(a)
    before = {f: f.read_bytes() for f in (a, b, npz)}
    capsys.readouterr()
    for argv in (["recall", str(a), "--json", str(a)], ["recall", f"{a}#BR", "--json", str(npz)],
                 ["recall", str(a), "--json", str(tmp_path / "link.json")],
                 ["compare", str(a), str(b), "--json", str(b)], ["plot", "recall", str(a), "--out", str(a)],
                 ["plot", "pr", str(a), "--out", str(npz)], ["export-predictions", str(a), "--out", str(npz)]):
        assert main([*argv, *{"recall": ["--bootstrap", "0"], "compare": ["--bootstrap", "10"]}.get(argv[0], [])]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert "which this command reads" in err and "\n" not in err, err
    assert {f: f.read_bytes() for f in (a, b, npz)} == before
    assert main(["recall", str(a), "--bootstrap", "0", "--json", str(tmp_path / "s.json")]) == 0


def test_a_rerun_killed_before_its_results_keeps_the_earlier_run(tmp_path, caplog):
    """A re-run to the same --json replaced each predictions file, then wrote the results: killed
    in between, the earlier results named replaced predictions (refused: the run was lost)."""
    ds = _dataset()
    first = _predictions(ds, 0.7, 3)
    run = _evaluate(tmp_path / "a.json", ds, first)
    want = load_results(run).recalls
    npz = tmp_path / "a.BR.predictions.npz"
    write_predictions(npz, _predictions(ds, 0.2, 9), positives=ds.positives)  # the re-run's first write; killed here
    write_predictions(npz, _predictions(ds, 0.4, 5), positives=ds.positives)  # a second re-run, killed too
    again = load_results(run)
    assert again.recalls == want and np.array_equal(again.predictions, first)
    assert "replaced by a re-run that did not finish" in caplog.text
    _evaluate(run, ds, _predictions(ds, 0.2, 9))  # a re-run that finishes: its own, and no copy left
    assert load_results(run).recalls != want
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.BR.predictions.npz", "a.json"]
    two = {"BR": first, "BR+SPC": _predictions(ds, 0.5, 4)}
    _evaluate(run, ds, two)
    write_predictions(tmp_path / "a.BR_SPC.predictions.npz", first, positives=ds.positives)  # killed re-run
    _evaluate(run, ds, {"BR": first})  # then one of BR only: the BR+SPC copy is no one's, removed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.BR.predictions.npz", "a.BR_SPC.predictions.npz", "a.json"]


def test_cli_evaluate_then_recall_and_compare(tmp_path, capsys):
    """The commands end to end on a tiny VPR-Bench folder: evaluate writes, recall and compare read."""
    from PIL import Image

    root = tmp_path / "vpr"
    rng = np.random.default_rng(0)
    scenes = rng.integers(0, 256, (6, 48, 64, 3), dtype=np.uint8)
    for i, scene in enumerate(scenes):
        for sub, noise in (("ref", 0), ("query", 12)):
            (root / sub).mkdir(parents=True, exist_ok=True)
            img = np.clip(scene.astype(int) + rng.integers(-noise, noise + 1, scene.shape), 0, 255).astype(np.uint8)
            Image.fromarray(img).save(root / sub / f"{i:02d}.png")
    gt = np.empty((6, 2), dtype=object)
    for i in range(6):
        gt[i, 0], gt[i, 1] = i, [i]
    np.save(root / "ground_truth_new.npy", gt, allow_pickle=True)
    run = tmp_path / "run.json"
    assert main(["evaluate", "--dataset", f"vprbench:{root}", "--method", "hog", "--resize", "64x48",
                 "--bootstrap", "50", "--json", str(run)]) == 0
    doc = json.loads(run.read_text())
    assert (doc["format"], doc["version"], doc["num_queries"], doc["method"]) == ("mrnetvlad-results", 1, 6, "hog")
    assert main(["recall", str(run), "--ns", "1,5", "--bootstrap", "50", "--json", str(tmp_path / "s.json")]) == 0
    scored = json.loads((tmp_path / "s.json").read_text())
    assert scored["matches_stored"] is True and scored["intervals"]["recalls"] == doc["intervals"]
    assert main(["compare", str(run), str(run), "--bootstrap", "20", "--json", str(tmp_path / "c.json")]) == 0
    cmp = json.loads((tmp_path / "c.json").read_text())
    assert cmp["num_queries"] == 6 and cmp["difference"]["1"]["difference"] == 0.0
    assert "McNemar" in capsys.readouterr().out


def test_cli_errors_are_one_line(tmp_path, capsys):
    rc = main(["recall", str(tmp_path / "missing.json")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "missing.json" in err and "\n" not in err


@pytest.mark.realdata
def test_cli_recall_paper_file(reference_dir, tmp_path, capsys):
    f = reference_dir / "paper-results" / "10L_MR-NetVLAD" / "BR" / "tokyo247_recall.json"
    rc = main(["recall", str(f), "--json", str(tmp_path / "out.json"), "--ns", "1-100", "--bootstrap", "0"])
    assert rc == 0
    doc = json.loads((tmp_path / "out.json").read_text())
    released = json.loads(json.loads(f.read_text()))["recalls"]
    assert [doc["recalls"][str(n)] for n in range(1, 101)] == released
    assert doc["matches_stored"] is True and doc["num_queries"] == 315
    out = capsys.readouterr().out
    assert "61.59%" in out


@pytest.mark.realdata
def test_cli_compare_paper_files(reference_dir, tmp_path, capsys):
    base = reference_dir / "paper-results"
    a, b = base / "10L_MR-NetVLAD" / "BR" / "tokyo247_recall.json", base / "1L_MR-NetVLAD" / "tokyo247_recall.json"
    rc = main(["compare", str(a), str(b), "--json", str(tmp_path / "cmp.json"), "--bootstrap", "2000"])
    assert rc == 0
    cmp = json.loads((tmp_path / "cmp.json").read_text())
    ra, rb = load_results(a), load_results(b)
    ca = correct_at_n(first_correct_rank(ra.predictions, ra.positives), 1)
    cb = correct_at_n(first_correct_rank(rb.predictions, rb.positives), 1)
    assert cmp["mcnemar_r1"] == mcnemar_exact(ca, cb)
    d1 = cmp["difference"]["1"]
    assert d1["difference"] == pytest.approx(ra.recalls["1"] - rb.recalls["1"])
    assert d1["low"] < d1["difference"] < d1["high"]
    assert "McNemar" in capsys.readouterr().out
    # Kudamm (280) vs Tokyo (315): different queries, refused
    rc = main(["compare", str(a), str(base / "1L_MR-NetVLAD" / "berlinKudamm_recall.json")])
    assert rc == 2 and "different queries" in capsys.readouterr().err


@pytest.mark.realdata
def test_cli_plot_recall_mixes_ours_and_paper(reference_dir, tmp_path):
    ds = _dataset()
    ours = _evaluate(tmp_path / "ours.json", ds, _predictions(ds, 0.6, 4), n_boot=100)
    paper = reference_dir / "paper-results" / "DenseVLAD" / "pittsburgh30k-test_recall.json"  # recalls only
    out = tmp_path / "curves.png"
    rc = main(["plot", "recall", str(ours), str(paper), "--out", str(out), "--title", "test"])
    assert rc == 0 and out.stat().st_size > 2000


def test_edited_results_files_are_refused_where_they_would_mislead(tmp_path, capsys):
    """Found by a newcomer's probe: a word in 'recalls' was a ValueError traceback, percent was
    printed as 8740.00%, `plot recall` drew an edited R@1 its predictions contradict, and
    `compare` paired runs on two databases."""
    ds = _dataset()
    a = _evaluate(tmp_path / "a.json", ds, _predictions(ds, 0.5, 1))
    doc = json.loads(a.read_text())
    for key, value, shown in (("1", "high", "'high'"), ("1", 87.4, "87.4"), ("1", True, "True"), ("0", 0.5, "0.5"),
                              ("\u0661", 0.5, "0.5")):  # N 0, and an Arabic-Indic digit isdecimal() took
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps({**doc, "recalls": {**doc["recalls"], key: value}}))
        assert main(["recall", str(bad), "--bootstrap", "0"]) == 2
        assert f"recalls[{key!r}] is {shown}, expected N >= 1 mapped to a fraction in [0, 1]" in capsys.readouterr().err
    edited = tmp_path / "edited.json"
    edited.write_text(json.dumps({**doc, "recalls": {**doc["recalls"], "1": 0.123}}))
    assert main(["plot", "recall", str(a), str(edited), "--out", str(tmp_path / "p.png")]) == 2
    assert "stores R@1 0.1230, but its predictions give" in capsys.readouterr().err
    assert not (tmp_path / "p.png").exists()
    assert main(["plot", "recall", str(a), str(a), "--out", str(tmp_path / "p.png")]) == 0  # labels apart by file
    other_db = tmp_path / "grouped.json"
    preds = np.load(tmp_path / doc["predictions_file"])
    np.savez(tmp_path / "g.npz", **{**dict(preds), "db_group_size": np.int64(2)})
    import hashlib

    sha = hashlib.sha256((tmp_path / "g.npz").read_bytes()).hexdigest()
    other_db.write_text(json.dumps({**doc, "predictions_file": "g.npz", "predictions_sha256": sha}))
    with pytest.raises(MRNetVLADError, match="runs are on different databases: 1 entries per place"):
        compare_runs(load_results(a), load_results(other_db), ns=(1,), n_boot=10)
