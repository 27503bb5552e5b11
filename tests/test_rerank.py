"""Patch matching and re-ranking: mutual nearest neighbours, spatial scoring on synthetic matches
with a known homography, score fusion, the ``--rerank`` settings, the patch file, and
``evaluate --rerank`` end to end on tiny images."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import write_scene_traverses
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.patches import PatchSet
from mrnetvlad.pipelines.rerank_settings import parse_rerank
from mrnetvlad.retrieval import rerank as rerank_module
from mrnetvlad.retrieval.rerank import (
    MatchSettings,
    SizeGroup,
    candidate_scores,
    fuse,
    matmul_precision,
    mutual_matches,
    ransac_counts,
    ransac_inliers,
    rapid_score,
    rerank_query,
    score_pair,
    size_groups,
    standardise,
)

H = np.array([[0.9, 0.08, 30.0], [-0.05, 1.1, -12.0], [2e-4, -1e-4, 1.0]])


def _apply(h: np.ndarray, xy: np.ndarray) -> np.ndarray:
    p = np.c_[xy, np.ones(len(xy))] @ h.T
    return p[:, :2] / p[:, 2:]


def test_mutual_matches() -> None:
    sims = torch.tensor([[0.9, 0.1, 0.0],
                         [0.8, 0.2, 0.1],   # best is 0, but 0's best is query 0: not mutual
                         [0.0, 0.3, 0.7]])
    q, c = mutual_matches(sims)
    assert q.tolist() == [0, 2] and c.tolist() == [0, 2]
    assert mutual_matches(torch.zeros(0, 3))[0].size == 0


def _reference_mutual(sims: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours the plain way: argmax both ways (first of equal maxima)."""
    fw, bw = sims.argmax(1), sims.argmax(0)
    q = np.flatnonzero(bw[fw] == np.arange(len(fw)))
    return q, fw[q]


def test_mutual_matches_equal_the_reference_also_with_equal_descriptors() -> None:
    rng = np.random.default_rng(5)
    for trial in range(20):
        q = rng.standard_normal((int(rng.integers(1, 40)), 8)).astype(np.float32)
        c = rng.standard_normal((int(rng.integers(1, 40)), 8)).astype(np.float32)
        if trial % 2:  # repeated patches (dark image borders): exactly equal rows and columns
            q[rng.integers(0, len(q), len(q) // 2)] = q[0]
            c[rng.integers(0, len(c), len(c) // 2)] = c[-1]
        sims = q @ c.T
        got, want = mutual_matches(torch.from_numpy(sims)), _reference_mutual(sims)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def _random_groups(rng: np.random.Generator, sizes: tuple[int, ...], k: int) -> tuple[list, list]:
    """A query and ``k`` candidates, per size: some candidates see the query's patches shifted
    (descriptors slightly noisy), the rest scattered; patch counts differ between candidates."""
    grid = np.stack(np.meshgrid(np.arange(10) * 16.0, np.arange(7) * 16.0), -1).reshape(-1, 2)
    query, cands = [], [[] for _ in range(k)]
    for s in sizes:
        desc = rng.standard_normal((len(grid), 32)).astype(np.float32)
        desc /= np.linalg.norm(desc, axis=1, keepdims=True)
        desc[:5] = desc[5]  # equal patches
        steps = np.full(len(grid), 16.0 * s)
        query.append(SizeGroup(torch.from_numpy(desc), grid.copy(), steps))
        for i in range(k):
            keep = np.sort(rng.choice(len(grid), len(grid) - int(rng.integers(0, 3)) * 4, replace=False))
            xy = grid[keep] + [16.0 * (i % 3), 16.0] if i % 2 else rng.permutation(grid)[keep]
            d = desc[keep] + 0.3 * rng.standard_normal((len(keep), 32)).astype(np.float32)
            cands[i].append(SizeGroup(torch.from_numpy(d), xy, steps[keep]))
    return query, cands


@pytest.mark.parametrize("scoring", ["ransac", "rapid"])
@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_candidate_scores_equal_a_per_candidate_reference(scoring: str, dtype: str,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """The chunked products, the block reductions and the batched RANSAC give what matching and
    scoring each candidate alone gives (products of the descriptors rounded as ``dtype`` rounds)."""
    monkeypatch.setattr(rerank_module, "BLOCK_ELEMENTS", 3 * 70 * 70)  # blocks of ~3, and blocks cut by patch count
    rng = np.random.default_rng(6)
    query, cands = _random_groups(rng, (2, 5), 11)
    settings = MatchSettings(scoring=scoring, iterations=64, matmul_dtype=dtype)
    got = candidate_scores(query, cands, settings)
    # torch takes bfloat16 only where the CPU has it and the product is large enough: probe the
    # smallest product of the chunks (one candidate of 62 patches against 70)
    a, b = torch.randn(62, 32), torch.randn(70, 32)
    with matmul_precision(dtype):
        rounds = torch.equal(a @ b.T, a.bfloat16().float() @ b.bfloat16().float().T)
    cast = (lambda t: t.bfloat16().float()) if rounds else (lambda t: t)
    want = np.zeros_like(got)
    for i, cand in enumerate(cands):
        for j, (qg, cg) in enumerate(zip(query, cand, strict=True)):
            qi, ci = _reference_mutual(cast(qg.descriptors).numpy() @ cast(cg.descriptors).numpy().T)
            want[i, j] = score_pair(qg, cg, qi, ci, settings)
    assert np.array_equal(got, want) if scoring == "ransac" else np.allclose(got, want, rtol=1e-12)
    assert (got[1::2, 0] > got[0::2, 0].max()).all() if scoring == "ransac" else got.std() > 0  # not vacuous


def test_matmul_precision_is_restored_and_checked() -> None:
    knob = torch.backends.mkldnn.matmul
    before = knob.fp32_precision
    with matmul_precision("bfloat16"):
        assert knob.fp32_precision == "bf16"
    assert knob.fp32_precision == before
    with pytest.raises(MRNetVLADError, match="matmul_dtype 'half'"):
        rerank_query([], [[]], MatchSettings(matmul_dtype="half"), [])


def test_ransac_counts_equal_each_list_alone() -> None:
    rng = np.random.default_rng(7)
    pairs = []
    for n in [0, 2, 3, 4, 9, 40, 41, 120, 40, 300]:
        c = rng.uniform(0, 640, (n, 2))
        q = _apply(H, c) + rng.normal(0, 1.0, (n, 2))
        q[: n // 3] = rng.uniform(0, 640, (n // 3, 2))
        pairs.append((q, c, rng.uniform(1.0, 4.0, n)))
    for model in ("homography", "affine"):
        alone = [int(ransac_inliers(*p, model=model, iterations=128).sum()) for p in pairs]
        assert ransac_counts(pairs, model, iterations=128).tolist() == alone
        masks = [ransac_inliers(*p, model=model, iterations=128) for p in pairs]
        with matmul_precision("bfloat16"):  # the residual products stay float32 whatever the caller's setting
            assert ransac_counts(pairs, model, iterations=128).tolist() == alone
            assert all(np.array_equal(ransac_inliers(*p, model=model, iterations=128), m) for p, m in zip(pairs, masks))
        assert alone[-1] > (120 if model == "homography" else 20) and alone[0] == alone[1] == 0  # found; too few: none


@pytest.mark.parametrize("model", ["homography", "affine"])
def test_ransac_finds_the_inliers_of_a_known_map(model: str) -> None:
    rng = np.random.default_rng(1)
    cand = rng.uniform(0, 640, (120, 2))
    h = H if model == "homography" else np.vstack([H[:2], [0, 0, 1]])
    query = _apply(h, cand)
    outliers = rng.choice(120, 48, replace=False)  # 40% of the matches are wrong
    query[outliers] = rng.uniform(0, 640, (48, 2))
    truth = np.ones(120, dtype=bool)
    truth[outliers] = np.abs(query[outliers] - _apply(h, cand[outliers])).max(1) < 2.0  # lucky outliers
    inl = ransac_inliers(query, cand, 2.0, model=model, iterations=512)
    assert (inl == truth).all()
    assert not ransac_inliers(query[:3], cand[:3], 2.0, model="homography").any()  # fewer than 4 matches


def test_rapid_scoring_prefers_a_consistent_shift() -> None:
    rng = np.random.default_rng(2)
    q = rng.uniform(0, 600, (50, 2))
    steps, extent = np.full(50, 16.0), np.array([38.0, 28.0])
    shifted = rapid_score(q, q + [48.0, -16.0], steps, extent, 100)
    scattered = rapid_score(q, rng.uniform(0, 600, (50, 2)), steps, extent, 100)
    assert shifted == pytest.approx(50 * (38.0**2 + 28.0**2) / 100)  # every residual 0
    assert scattered < shifted and rapid_score(q[:0], q[:0], steps[:0], extent, 100) == 0.0


def test_fusion_standardises_each_size() -> None:
    scores = np.array([[1.0, 5.0], [3.0, 5.0], [2.0, 5.0]])
    z = standardise(scores)
    assert np.allclose(z[:, 1], 0) and np.allclose(z[:, 0].mean(), 0) and np.allclose(z[:, 0].std(), 1)
    fused = fuse(scores, [0.5, 0.5], global_sims=np.array([0.0, 0.0, 9.0]), global_weight=1.0)
    assert np.argmax(fused) == 2 and np.argmin(fused) == 0
    with pytest.raises(MRNetVLADError, match="weights >= 0 with a positive sum"):
        fuse(scores, [-1.0, -1.0])


def _patches(xy: np.ndarray, desc: np.ndarray, size: int = 2) -> PatchSet:
    n = len(xy)
    return PatchSet(desc.astype(np.float32), xy.astype(np.float32), np.full(n, size, np.int16), np.ones(n, np.int16))


@pytest.mark.parametrize("scoring", ["ransac", "rapid"])
def test_rerank_puts_the_geometrically_consistent_candidate_first(scoring: str) -> None:
    rng = np.random.default_rng(3)
    grid = np.stack(np.meshgrid(np.arange(10) * 16.0 + 15.5, np.arange(8) * 16.0 + 15.5), -1).reshape(-1, 2)
    desc = rng.standard_normal((80, 16))
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    query = _patches(grid, desc)
    # the true place: the same patches seen shifted by two cells (its descriptors, slightly noisy)
    shift = np.array([32.0, 16.0])
    true = _patches(grid + shift, desc + 0.05 * rng.standard_normal(desc.shape))
    # distractors: the same descriptors at shuffled places (appearance alone cannot tell them apart)
    wrong = [_patches(grid[rng.permutation(80)], desc + 0.05 * rng.standard_normal(desc.shape)) for _ in range(3)]
    steps = {(2, 1): 16.0}
    groups = [size_groups(p, [2], steps) for p in [*wrong, true]]
    order, scores = rerank_query(size_groups(query, [2], steps), groups, MatchSettings(scoring=scoring), [2])
    assert order[0] == 3 and scores[0] > scores[1]


def test_patch_pca_from_a_patch_file_projects_as_the_fitted_one() -> None:
    from mrnetvlad.models.whitening import PCAWhitening
    from mrnetvlad.pipelines.patch_files import pca_from_arrays

    x = np.random.default_rng(4).standard_normal((30, 12)).astype(np.float32)
    pca = PCAWhitening.fit(x, dim=5)
    again = pca_from_arrays({"pca_weight": pca.proj.weight.detach().numpy(), "pca_bias": pca.proj.bias.detach().numpy()})
    t = torch.from_numpy(x)
    assert torch.allclose(pca(t), again(t))


def test_an_empty_slot_of_a_compressed_index_is_not_reranked() -> None:
    """A -1 candidate (faiss's empty slot) was re-ranked as db_names[-1], the last image."""
    from mrnetvlad.pipelines.patch_files import PatchStore
    from mrnetvlad.pipelines.rerank import rerank_predictions
    from mrnetvlad.pipelines.rerank_settings import RerankSettings

    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(np.arange(4) * 16.0, np.arange(4) * 16.0), -1).reshape(-1, 2)
    desc = rng.standard_normal((16, 8))
    store = PatchStore({n: _patches(grid, desc + 0.1 * rng.standard_normal(desc.shape)) for n in ("q", "a", "b")},
                       {}, 16)  # no patches for "last": reading them was a KeyError
    preds = np.array([[1, 0, -1]])
    new, sims, _ = rerank_predictions(store, ["q"], ["a", "b", "last"], preds, np.array([[0.9, 0.8, -np.inf]]),
                                      RerankSettings(k=3, sizes=[2], scoring="rapid"), progress=False)
    assert new[0, 2] == -1 and sorted(new[0, :2]) == [0, 1] and sims[0, 2] == -np.inf


def test_rerank_settings_parse_lists_over_commas() -> None:
    s = parse_rerank("patches:sizes=2,5,8,levels=1,2,4,k=20,scoring=rapid,whiten=false,weights=1,1,2")
    assert (s.sizes, s.levels, s.k, s.scoring, s.whiten, s.weights) == ([2, 5, 8], [1, 2, 4], 20, "rapid", False,
                                                                         [1.0, 1.0, 2.0])
    assert s.spec().strides == (1, 1, 1)
    assert parse_rerank("patches").k == 100


@pytest.mark.parametrize(("spec", "msg"), [
    ("patches:k=0", "k=0: expected at least 1"),
    ("patches:sizes=0,2", "patch sizes"),
    ("patches:levels=1,0", "patch levels"),
    ("patches:sizes=2,x", "sizes=x: expected an integer"),
    ("patches:size=2", "size: unknown key"),
    ("patches:weights=1,2", "weights: expected one per size"),
    ("patches:scoring=best", "scoring=best"),
    ("patches:model=projective", "model=projective"),
    ("patches:matmul_dtype=half", "matmul_dtype=half"),
    ("patches:strides=1,1", "strides=1,1: expected one stride or one per size"),
    ("patches:sizes=2,5,weights=-1,-1", "expected weights >= 0 with a positive sum"),  # 1e12 times, reversed
    ("patches:global_weight=-5", "global_weight >= 0"),
    ("patches:dim=100000", "dim=100000: the PCA needs more than 100000 patch samples"),  # after describing
    ("sift:k=3", "unknown re-ranking 'sift'"),
])
def test_bad_rerank_settings(spec: str, msg: str) -> None:
    with pytest.raises(MRNetVLADError, match=msg):
        parse_rerank(spec)


# -- end to end ---------------------------------------------------------------------------------
def _scenes(root: Path, n: int = 6) -> str:
    """The scene traverses of ``write_scene_traverses`` and their dataset spec."""
    write_scene_traverses(root, n)
    return f"traverses:{root / 'q'},{root / 'db'},0"


TINY = ["--weights", "random", "--resize", "64x64", "--scales", "1", "--bootstrap", "20"]
PATCHES = "patches:sizes=2,3,k=4,dim=6,pca_samples=40,pca_images=6"


def test_evaluate_rerank_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from mrnetvlad.cli.main import main
    from mrnetvlad.io.features import read_patch_file

    spec = _scenes(tmp_path / "data")
    out = tmp_path / "r.json"
    assert main(["evaluate", "--dataset", spec, *TINY, "--rerank", PATCHES, "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert set(doc["global_recalls"]) == set(doc["recalls"]) and doc["rerank"]["k"] == 4
    assert doc["rerank"]["settings"]["weights"] == [0.45, 1.0]  # applied (Patch-NetVLAD's for 2, else 1): was []
    assert doc["rerank"]["patches_per_image"] == 9 + 4  # 4x4 map: 3x3 windows of 2, 2x2 of 3
    glob = json.loads((tmp_path / "r.global.json").read_text())
    assert glob["recalls"] == doc["global_recalls"] and "rerank" not in glob
    for key in ("auc_pr", "recall_at_100_precision", "precision_at_recall", "pr_curve"):  # the global run's PR
        assert doc[f"global_{key}"] == glob[key], key
    pf = read_patch_file(tmp_path / doc["rerank"]["patch_file"])
    assert pf.fingerprint == doc["fingerprint"] and len(pf.images) == 12
    first = next(iter(pf.images.values()))
    assert first["patch_descriptors"].dtype == np.float16 and first["patch_descriptors"].shape == (13, 6)
    # predictions: the top 4 re-ordered, every other column as the global run's
    rr = np.load(tmp_path / doc["predictions_file"])["indices"]
    gl = np.load(tmp_path / doc["global_predictions_file"])["indices"]
    assert (np.sort(rr[:, :4], 1) == np.sort(gl[:, :4], 1)).all() and (rr[:, 4:] == gl[:, 4:]).all()
    assert "before re-ranking" in capsys.readouterr().out
    # the patch file as features and patches: nothing described again, same re-ranked recalls
    pfile = str(tmp_path / doc["rerank"]["patch_file"])
    again = tmp_path / "again.json"
    assert main(["evaluate", "--dataset", spec, "--features", f"{pfile},{pfile}", "--bootstrap", "20", "--rerank",
                 f"patches:sizes=2,k=4,dim=6,pca_samples=40,pca_images=6,cache={pfile}", "--json", str(again)]) == 0
    doc2 = json.loads(again.read_text())
    assert doc2["global_recalls"] == doc["global_recalls"] and doc2["rerank"]["patches_per_image"] == 9
    # the describing run re-ranks with the float16 patches it stores: as this run from its file does
    assert (np.load(tmp_path / doc2["predictions_file"])["indices"] == rr).all()
    # an image missing from the patch file is described again with the file's PCA: same patches
    import h5py

    name = sorted(pf.images)[0]
    with h5py.File(pfile, "a") as fh:
        del fh[name]
    assert main(["evaluate", "--dataset", spec, *TINY, "--rerank", PATCHES + f",cache={pfile}",
                 "--json", str(tmp_path / "third.json")]) == 0
    pf3 = read_patch_file(pfile)
    assert set(pf3.images) == set(pf.images) and pf3.images[name]["patch_descriptors"].shape == (13, 6)
    assert all(np.array_equal(pf3.arrays[k], pf.arrays[k]) for k in ("pca_weight", "pca_bias"))  # not refitted
    other = sorted(pf.images)[1]  # images the file had are kept as they were
    assert np.array_equal(pf3.images[other]["patch_descriptors"], pf.images[other]["patch_descriptors"])
    # the matched patches of a query and its re-ranked top candidate
    png = tmp_path / "m.png"
    assert main(["plot", "matches", str(out), "--query", "1", "--out", str(png)]) == 0
    from PIL import Image

    assert Image.open(png).size[0] > 300
    assert main(["plot", "matches", str(tmp_path / "r.global.json"), "--out", str(png)]) == 2  # not re-ranked
    assert "not a re-ranked run" in capsys.readouterr().err


def _error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err, err
    return err


def test_evaluate_rerank_bad_inputs_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from mrnetvlad.cli.main import main

    spec = _scenes(tmp_path / "data", n=4)
    base = ["evaluate", "--dataset", spec, *TINY]
    assert main([*base, "--rerank", "patches:k=0"]) == 2
    assert "k=0: expected at least 1 candidate" in _error(capsys)
    assert main([*base, "--rerank", "patches:sizes=5,k=2,dim=4,pca_samples=20", "--json", str(tmp_path / "x.json")]) == 2
    assert "patch size 5: larger than the 4x4" in _error(capsys)
    assert not (tmp_path / "x.json").exists()
    assert main(["evaluate", "--dataset", spec, "--method", "hog", "--rerank", "patches"]) == 2  # not TINY: HOG refuses its --weights/--scales first
    assert "method 'hog' has none" in _error(capsys)
    # a patch file of another model is refused; so are sizes and levels it does not hold
    import h5py

    tiny = "patches:sizes=2,k=2,dim=4,pca_samples=20,pca_images=4"
    cache = tmp_path / "p.h5"
    assert main([*base, "--rerank", f"{tiny},cache={cache}"]) == 0
    capsys.readouterr()
    feats = ["evaluate", "--dataset", spec, "--features", f"{cache},{cache}", "--bootstrap", "0"]
    other = tmp_path / "other.h5"
    other.write_bytes(cache.read_bytes())
    with h5py.File(other, "a") as fh:
        fh.attrs["mrnetvlad_fingerprint"] = "0123456789abcdef"
    assert main([*feats, "--rerank", f"{tiny},cache={other}"]) == 2
    assert "made by different models" in _error(capsys)
    assert main([*feats, "--rerank", f"{tiny},cache={cache},levels=2"]) == 2
    assert "level 2 is not in patch file" in _error(capsys)
    assert main([*feats, "--rerank", f"patches:sizes=3,k=2,dim=4,pca_samples=20,pca_images=4,cache={cache}"]) == 2
    assert "patch size 3 is not in patch file" in _error(capsys)
    assert main([*feats, "--rerank", f"patches:sizes=2,k=2,dim=8,pca_samples=20,pca_images=4,cache={cache}"]) == 2
    assert "dim=8: patch file" in _error(capsys)


def test_patch_description_resumes_after_a_kill(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    """A run killed while describing patches keeps the parts it finished (``CACHE.parts/``); the
    re-run describes only the rest, fits no PCA again, and writes what an uninterrupted run writes."""
    import mrnetvlad.pipelines.patch_files as pfiles
    from mrnetvlad.cli.main import main
    from mrnetvlad.io.features import read_patch_file
    from mrnetvlad.io.locks import writer_lock

    spec = _scenes(tmp_path / "data")
    monkeypatch.setattr(pfiles, "PART_IMAGES", 4)  # 12 images: 3 parts
    real, calls = pfiles.describe_patches, []

    def describe(model, paths, *a, **k):
        calls.append(len(paths))
        if len(calls) == 3 and k.get("desc") is None:
            raise KeyboardInterrupt  # killed while describing the last part
        return real(model, paths, *a, **k)

    monkeypatch.setattr(pfiles, "describe_patches", describe)
    cache = tmp_path / "c.h5"
    run = ["evaluate", "--dataset", spec, *TINY, "--rerank", PATCHES + f",cache={cache}"]
    assert main([*run, "--json", str(tmp_path / "a.json")]) not in (0, 2)  # interrupted
    assert not cache.exists() and len(list((tmp_path / "c.h5.parts").glob("part_*.h5"))) == 2
    import mrnetvlad.pipelines.evaluate as evaluate_module

    described = evaluate_module.method_descriptors
    monkeypatch.setattr(evaluate_module, "method_descriptors", lambda *a, **k: pytest.fail("described, then refused"))
    with writer_lock(tmp_path / "c.h5.parts" / "lock", "", str):  # another run describes into it: refused at once
        assert main([*run, "--json", str(tmp_path / "x.json")]) == 2
    monkeypatch.setattr(evaluate_module, "method_descriptors", described)
    assert "c.h5: another run (process " in capsys.readouterr().err
    assert len(list((tmp_path / "c.h5.parts").glob("part_*.h5"))) == 2 and not (tmp_path / "x.json").exists()
    calls.clear()
    monkeypatch.setattr(pfiles, "fit_patch_pca", lambda *a, **k: pytest.fail("the PCA was fitted again"))
    assert main([*run, "--json", str(tmp_path / "b.json")]) == 0
    assert calls == [4] and not (tmp_path / "c.h5.parts").exists()
    monkeypatch.undo()
    whole = tmp_path / "whole.h5"
    assert main(["evaluate", "--dataset", spec, *TINY, "--rerank", PATCHES + f",cache={whole}",
                 "--json", str(tmp_path / "w.json")]) == 0
    got, want = read_patch_file(cache), read_patch_file(whole)
    assert set(got.images) == set(want.images) and len(got.images) == 12
    assert all(np.array_equal(got.arrays[k], want.arrays[k]) for k in want.arrays)
    for n, d in want.images.items():
        assert all(np.array_equal(got.images[n][k], d[k]) for k in d), n
    assert json.loads((tmp_path / "b.json").read_text())["recalls"] == json.loads((tmp_path / "w.json").read_text())["recalls"]
