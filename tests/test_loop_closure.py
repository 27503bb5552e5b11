"""Precision-recall, accept thresholds and sequence matching (evaluation.pr, evaluation.sequence,
evaluate's loop-closure options)."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from mrnetvlad.cli.main import main
from mrnetvlad.evaluation.pr import (
    auc_pr,
    multi_match_curve,
    precision_at_recall,
    recall_at_100_precision,
    single_match_curve,
    threshold_for_precision,
)
from mrnetvlad.evaluation.sequence import (
    contrast_enhance,
    distance_matrix,
    match_last_frames,
    sequence_scores,
    top_k,
)
from tests.conftest import write_random_images


# -- the VPR tutorial's definitions, written out with explicit thresholds -------------------
def tutorial_pr(S: np.ndarray, GT: np.ndarray, matching: str, n_thresh: int) -> tuple[np.ndarray, np.ndarray]:
    """createPR of Schubert et al.'s VPR tutorial (S, GT: database x queries)."""
    GT = GT.astype(bool)
    if matching == "single":
        gtp = np.count_nonzero(GT.any(0))
        GT = GT[np.argmax(S, axis=0), np.arange(GT.shape[1])]
        S = np.max(S, axis=0)
    else:
        gtp = np.count_nonzero(GT)
    R, P = [0.0], [1.0]
    for t in np.linspace(S.max(), S.min(), n_thresh):
        B = S >= t
        tp, fp = np.count_nonzero(GT & B), np.count_nonzero(~GT & B)
        P.append(tp / (tp + fp))
        R.append(tp / gtp)
    return np.asarray(P), np.asarray(R)


def _fixture(seed: int = 0, nq: int = 60, nd: int = 50):
    rng = np.random.default_rng(seed)
    sim = rng.normal(0.3, 0.1, (nq, nd))
    positives = []
    for j in range(nq):
        if j % 7 == 3:  # a few queries without any positive
            positives.append(np.zeros(0, dtype=np.int64))
            continue
        c = j * nd // nq
        pos = np.arange(max(0, c - 1), min(nd, c + 2))
        sim[j, pos] += rng.uniform(0.0, 0.35, len(pos))
        positives.append(pos)
    return sim, positives


def _best(sim, positives):
    best = sim.argmax(1)
    correct = np.array([b in p for b, p in zip(best, positives, strict=True)])
    return sim.max(1), correct, np.array([len(p) > 0 for p in positives])


@pytest.mark.parametrize("seed", [0, 1])
def test_single_match_equals_vpr_tutorial_with_many_thresholds(seed):
    sim, positives = _fixture(seed)
    gt = np.zeros(sim.shape, dtype=bool)
    for j, p in enumerate(positives):
        gt[j, p] = True
    P, R = tutorial_pr(sim.T, gt.T, "single", 20000)
    curve = single_match_curve(*_best(sim, positives))
    assert abs(auc_pr(curve) - float(np.sum(np.diff(R) * (P[1:] + P[:-1]) / 2))) < 1e-3
    assert abs(recall_at_100_precision(curve) - R[P == 1].max()) < 1e-3
    assert 0 < auc_pr(curve) < 1


def test_multi_match_equals_vpr_tutorial_with_many_thresholds():
    sim, positives = _fixture(2, 30, 25)
    gt = np.zeros(sim.shape, dtype=bool)
    for j, p in enumerate(positives):
        gt[j, p] = True
    P, R = tutorial_pr(sim.T, gt.T, "multi", 20000)
    curve = multi_match_curve(sim, positives)
    assert abs(auc_pr(curve) - float(np.sum(np.diff(R) * (P[1:] + P[:-1]) / 2))) < 1e-3
    assert abs(recall_at_100_precision(curve) - R[P == 1].max()) < 1e-3


def test_hand_computed_tiny_case():
    # best matches 0.9 right, 0.8 wrong, 0.7 right, 0.6 right; 4 queries with positives
    curve = single_match_curve(np.array([0.9, 0.8, 0.7, 0.6]), np.array([True, False, True, True]))
    assert curve.recall.tolist() == [0, 0.25, 0.25, 0.5, 0.75]
    assert np.allclose(curve.precision, [1, 1, 0.5, 2 / 3, 0.75])
    assert auc_pr(curve) == pytest.approx(55 / 96, abs=1e-12)
    assert recall_at_100_precision(curve) == 0.25
    assert precision_at_recall(curve, 0.5) == 0.75
    assert precision_at_recall(curve, 0.9) is None
    # halfway to the first score rejected (1e-3 below the lowest when all are accepted): the
    # boundary score itself was rejected again by a map, its float16 descriptors moving it
    assert threshold_for_precision(np.array([0.9, 0.8, 0.7, 0.6]), np.array([1, 0, 1, 1]), 0.75) == \
        pytest.approx((0.5995, 0.75))
    assert threshold_for_precision(np.array([0.9, 0.8, 0.7, 0.6]), np.array([1, 0, 1, 1]), 0.8) == \
        pytest.approx((0.85, 0.25))
    sims, right = np.array([0.9, 0.8, 0.7, 0.6]), np.array([True, False, True, True])
    thr, _ = threshold_for_precision(sims, right, 0.8)
    moved = sims + np.array([-1e-6, 0, 0, 0])  # the boundary match stored in float16: still accepted
    assert ((moved >= thr) == (sims >= thr)).all() and (sims >= thr).tolist() == [True, False, False, False]
    thr, rec = threshold_for_precision(np.array([0.9, 0.8]), np.array([0, 1]), 1.0)
    assert thr == float("inf") and rec == 0.0
    # of the sets with the most recall, the strictest: 0.7's false accept adds no recall (0.6995 took it)
    assert threshold_for_precision(np.array([0.9, 0.8, 0.7]), np.array([1, 1, 0]), 0.6) == pytest.approx((0.75, 2 / 3))


def test_ties_are_one_threshold():
    curve = single_match_curve(np.array([0.5, 0.5, 0.2]), np.array([True, False, True]))
    assert curve.recall.tolist() == [0, 1 / 3, 2 / 3]
    assert curve.precision.tolist() == [1, 0.5, 2 / 3]
    assert recall_at_100_precision(curve) == 0


# -- sequence matching --------------------------------------------------------------------------
def reference_scores(sim, length, velocities, enhance, window):
    """Per-cell loops: the mean cost of the best straight trajectory ending at (j, d)."""
    cost = distance_matrix(sim).astype(np.float64)
    if enhance:
        cost = contrast_enhance(cost.astype(np.float32), window).astype(np.float64)
    nq, nd = cost.shape
    out = np.full((nq, nd), -np.inf)
    for j in range(nq):
        for d in range(nd):
            for v in velocities:
                cells = [cost.mean()] * (length - min(length, j + 1))
                for k in range(min(length, j + 1)):
                    i = d - int(np.rint(v * k))
                    cells.append(cost[j - k, i] if i >= 0 else cost[j - k].max())
                out[j, d] = max(out[j, d], -np.mean(cells))
    return out


@pytest.mark.parametrize("method,velocities,enhance", [("seqslam", (0.8, 1.0, 1.25), True), ("seqmatch", (1.0,), False)])
def test_vectorised_sequence_search_equals_per_cell_loops(method, velocities, enhance):
    rng = np.random.default_rng(3)
    sim = rng.uniform(-0.2, 0.9, (14, 17)).astype(np.float32)
    got = sequence_scores(sim, 4, method, velocities, window=3)
    assert np.allclose(got, reference_scores(sim, 4, velocities, enhance, 3), atol=1e-5)


def test_last_frames_of_a_stream_match_as_in_the_traverse():
    rng = np.random.default_rng(6)
    sim = rng.uniform(-0.2, 0.9, (30, 25)).astype(np.float32)
    full = sequence_scores(sim, 5, "seqslam", window=4)
    idx, val = match_last_frames(sim[12:17], "seqslam", window=4, k=3)
    assert idx.tolist() == np.argsort(-full[16])[:3].tolist()
    assert np.allclose(val, np.sort(full[16])[::-1][:3], atol=1e-5)


def test_traverse_centring_is_centring_the_query_descriptors():
    rng = np.random.default_rng(8)
    q, db = rng.normal(size=(20, 6)), rng.normal(size=(15, 6))
    q[:, 0] += 3.0  # a condition every query shares
    got = sequence_scores((q @ db.T).astype(np.float32), 4, "seqslam", window=3, centre=True)
    want = sequence_scores(((q - q.mean(0)) @ db.T).astype(np.float32), 4, "seqslam", window=3)
    assert np.allclose(got, want, atol=1e-4)
    assert not np.allclose(got, sequence_scores((q @ db.T).astype(np.float32), 4, "seqslam", window=3), atol=1e-2)


def test_contrast_enhancement_is_a_local_z_score():
    rng = np.random.default_rng(4)
    d = rng.uniform(0, 2, (3, 40)).astype(np.float32)
    z = contrast_enhance(d, 5)
    win = d[:, 10:21]
    assert np.allclose(z[:, 15], (d[:, 15] - win.mean(1)) / win.std(1), atol=1e-4)


def test_sequences_recover_a_noisy_traverse():
    rng = np.random.default_rng(5)
    n = 200
    sim = rng.normal(0.5, 0.05, (n, n)).astype(np.float32)
    sim[np.arange(n), np.arange(n)] += 0.08  # too weak for single frames
    single = (sim.argmax(1) == np.arange(n)).mean()
    for method in ("seqslam", "seqmatch"):
        preds, _ = top_k(sequence_scores(sim, 15, method), 5)
        assert (preds[20:, 0] == np.arange(20, n)).mean() > 0.9 > single + 0.3


# -- evaluate on a tiny traverse -----------------------------------------------------------------
def run_cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 2
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def traverse(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("trav")
    write_random_images(root / "q", 8, (64, 64), seed=1)
    write_random_images(root / "db", 8, (64, 64), seed=2)
    return root


def _evaluate(traverse: Path, out: Path, *extra: str, dataset: str | None = None) -> tuple[int, str, str]:
    spec = dataset or f"traverses:{traverse / 'q'},{traverse / 'db'},1"
    return run_cli(["evaluate", "--dataset", spec, "--weights", "random", "--resize", "64x64", "--scales", "1",
                    "--bootstrap", "20", "--json", str(out / "r.json"), *extra])


def test_evaluate_sequence_pr_threshold_and_similarity(traverse, tmp_path, monkeypatch):
    code, out, err = _evaluate(traverse, tmp_path, "--sequence", "3", "--seq-method", "seqmatch",
                               "--target-precision", "0.5", "--multi-match", "--seq-centre")
    assert code == 0, err
    doc = json.loads((tmp_path / "r.json").read_text())
    for key in ("auc_pr", "recall_at_100_precision", "precision_at_recall", "accept_threshold", "pr_curve", "multi_match"):
        assert key in doc
    seq = doc["sequence"]["3"]
    assert seq["method"] == "seqmatch" and seq["velocities"] == [1.0] and seq["centred"] is True
    z = np.load(tmp_path / seq["predictions_file"])
    assert z["indices"].shape[0] == 8 and np.all(np.diff(z["similarities"], axis=1) <= 0)
    assert "seqmatch L=3" in out and "AUC" in out
    monkeypatch.chdir(tmp_path)
    code, _, err = _evaluate(traverse, tmp_path, "--save-similarity", "S.npy")
    assert code == 0, err
    S = np.load(tmp_path / "S.npy")
    pred = np.load(tmp_path / "r.BR.predictions.npz")
    assert S.dtype == np.float32 and S.shape == (8, 8)
    assert np.allclose(S.max(1), pred["similarities"][:, 0], atol=1e-5)
    # recorded absolute: a relative --save-similarity is the working folder's, not the JSON's
    assert json.loads((tmp_path / "r.json").read_text())["similarity_file"] == str(tmp_path / "S.npy")
    assert run_cli(["plot", "pr", str(tmp_path / "r.json"), "--out", str(tmp_path / "pr.png")])[0] == 0
    assert (tmp_path / "pr.png").stat().st_size > 1000


def test_a_window_over_the_database_is_recorded_as_it_ran(traverse, tmp_path):
    code, _, err = _evaluate(traverse, tmp_path, "--sequence", "3", "--seq-window", "20")
    assert code == 0, err
    seq = json.loads((tmp_path / "r.json").read_text())["sequence"]["3"]
    assert seq["window"] == 7 and seq["window_asked"] == 20  # 8 database frames: 7 each side at most
    code, _, err = _evaluate(traverse, tmp_path, "--sequence", "3", "--seq-window", "7")
    seq7 = json.loads((tmp_path / "r.json").read_text())["sequence"]["3"]
    assert code == 0 and seq7["window"] == 7 and "window_asked" not in seq7
    assert seq7["recalls"] == seq["recalls"]  # the same search
    # the sequence run is read as a run of its own (its predictions checked by their SHA-256)
    code, out, err = run_cli(["recall", f"{tmp_path / 'r.json'}#seq3"])
    assert code == 0 and "r BR seq3" in out and "matches the file's recalls exactly" in out, err
    code, out, _ = run_cli(["compare", f"{tmp_path / 'r.json'}#BR", f"{tmp_path / 'r.json'}#BR/seq3"])
    assert code == 0 and "8 paired queries" in out
    code, _, err = run_cli(["recall", f"{tmp_path / 'r.json'}#BR/seq4"])
    assert code == 2 and "holds sequence lengths 3, not seq4" in err
    pred = tmp_path / seq7["predictions_file"]
    pred.write_bytes(pred.read_bytes()[:-1] + b"x")
    assert run_cli(["recall", f"{tmp_path / 'r.json'}#seq3"])[0] == 2


@pytest.mark.parametrize("extra,words", [
    (["--sequence", "0"], "length 0"),
    (["--sequence", "9"], "longer than the traverse"),
    (["--sequence", "3", "--velocities", "0,1"], "velocities: 0.0 is not > 0"),
    (["--sequence", "3", "--velocities", ""], "velocities: empty"),
    (["--sequence", "3", "--velocities", "1,1"], "velocities: 1 is given twice"),  # taken and recorded as [1, 1]
    (["--sequence", "3", "--seq-method", "seqmatch", "--seq-window", "5"],  # recorded, never used
     "seqmatch enhances no contrast"),
    (["--sequence", "3", "--save-similarity", "S.npy"], "cannot be combined"),
    (["--target-precision", "0"], "outside (0, 1]"),
    (["--target-precision", "1.5"], "outside (0, 1]"),
    (["--save-similarity", "S.npy", "--max-similarity-bytes", "100"], "max_similarity_bytes=100"),
    (["--max-similarity-bytes", "1000"], "no similarity matrix is made"),  # recorded, nothing it bounds
    (["--sequence", "0", "--seq-method", "seqmatch"], "length 0"),  # said --sequence was missing
    (["--sequence", "3", "--dataset-not-ordered"], "not ordered frames"),
    (["--velocities", "1,2"], "--velocities 1,2 set sequence matching, which runs only with --sequence L"),
    (["--seq-method", "seqmatch", "--seq-window", "5", "--seq-centre"],
     "--seq-method seqmatch, --seq-window 5, --seq-centre set sequence"),
])
def test_bad_loop_closure_input_is_one_line_and_writes_nothing(traverse, tmp_path, extra, words):
    dataset = None
    if "--dataset-not-ordered" in extra:
        extra = [e for e in extra if e != "--dataset-not-ordered"]
        (tmp_path / "q.csv").write_text("".join(f"{traverse / 'q' / f'{i}.png'},{i},0\n" for i in range(8)))
        (tmp_path / "db.csv").write_text("".join(f"{traverse / 'db' / f'{i}.png'},{i},0\n" for i in range(8)))
        dataset = f"csv:{tmp_path / 'q.csv'},{tmp_path / 'db.csv'}"
    out = tmp_path / "out"
    out.mkdir()
    extra = [str(out / e) if e.endswith(".npy") else e for e in extra]
    code, _, err = _evaluate(traverse, out, *extra, dataset=dataset)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and words in lines[0], err
    assert list(out.iterdir()) == []


def test_equal_database_images_tie_exactly_in_the_similarity_matrix():
    """A float32 GEMM summed two equal columns in different orders (1.2e-7 apart), so a duplicate
    database image did not enter the multi-match curve together with its twin."""
    from mrnetvlad.pipelines.loop_closure import similarity_matrix

    rng = np.random.default_rng(0)
    db = rng.normal(size=(700, 256)).astype(np.float32)
    db[650] = db[5]
    q = rng.normal(size=(600, 256)).astype(np.float32)
    S = similarity_matrix(q, db)
    assert S.dtype == np.float32 and np.array_equal(S[:, 5], S[:, 650])
    np.testing.assert_allclose(S, q.astype(np.float64) @ db.astype(np.float64).T, rtol=1e-6, atol=1e-5)


def test_a_similarity_matrix_with_nan_or_inf_is_refused():
    """One NaN cell made every seqslam score NaN (the missing history costs the matrix's mean):
    R@1 77.5 -> 4.5; an infinite best score was taken for "no match" (AUC 0.824 -> 0.8145)."""
    from mrnetvlad.errors import MRNetVLADError
    from mrnetvlad.evaluation.pr import ranking_pr

    sim = np.random.default_rng(0).uniform(-1, 1, (12, 12)).astype(np.float32)
    sim[3, 5] = np.nan
    for call in (lambda: sequence_scores(sim, 3), lambda: match_last_frames(sim[:4], k=2)):
        with pytest.raises(MRNetVLADError, match="similarity: holds NaN or inf \\(first at row 3, column 5\\)"):
            call()
    positives = [np.array([0]), np.array([1])]
    with pytest.raises(MRNetVLADError, match="best_similarity: 1 score"):
        ranking_pr(np.array([0, 0]), np.array([np.inf, 0.5]), positives)
    assert ranking_pr(np.array([0, 0]), np.array([np.nan, 0.5]), positives)["auc_pr"] >= 0  # NaN: no match, as before
