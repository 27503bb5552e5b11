"""``map query --sequence L`` (a stream's last L frames against a map's ordered frames) and
``map query --rerank`` (patches stored in the map), on tiny images."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import PATCH_KEYS, TINY_MAP
from mrnetvlad.cli.main import main
from mrnetvlad.evaluation.sequence import match_last_frames, sequence_scores, top_k
from mrnetvlad.maps import open_map, store, verify_map
from mrnetvlad.maps.sequence import similarity_rows
from tests.maps_fixtures import query_json, tiny_checkpoint, write_place_images

L = 4


def _error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert err and "\n" not in err, err
    return err


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> dict:
    """12 map frames inserted out of frame order (metadata ``frame``), and a query stream of the
    same places, noisy, named f0..f11 (not zero-padded: sorted by path, f10 comes before f2)."""
    root = tmp_path_factory.mktemp("seq")
    refs = write_place_images(root / "refs", 12, seed=1)
    perm = np.random.default_rng(3).permutation(12)  # frame of ref i
    (root / "meta.csv").write_text("name,sequence,frame\n" + "".join(f"{p.name},s1,{perm[i]}\n"
                                                                     for i, p in enumerate(refs)))
    rng = np.random.default_rng(4)
    (root / "q").mkdir()
    for i, p in enumerate(refs):
        img = np.asarray(Image.open(p), dtype=np.int16) + rng.integers(-25, 26, (48, 64, 3))
        Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(root / "q" / f"f{perm[i]}.png")
    ckpt = tiny_checkpoint(root / "tiny.pth", refs)
    m_dir = root / "map"
    assert main(["map", "build", str(root / "refs"), "--out", str(m_dir), "--checkpoint", str(ckpt), "--resize",
                 "64x48", "--metadata", str(root / "meta.csv")]) == 0
    return {"root": root, "map": m_dir, "perm": perm, "ckpt": ckpt, "refs": refs}


def test_sequence_query_is_the_whole_traverse_search_of_its_last_frames(frames, tmp_path: Path) -> None:
    doc = query_json(frames["map"], frames["root"] / "q", tmp_path / "s.json", "--sequence", str(L), "--frame-order",
                 "name", "--top-k", "3")
    names = [q["name"] for q in doc["queries"]]
    assert names == [f"f{t}.png" for t in range(12)]  # the stream by name, digits as numbers
    assert doc["sequence"]["map_order"] == "sequence,frame" and doc["sequence"]["method"] == "seqslam"
    assert doc["sequence"]["length"] == L and doc["sequence"]["threshold"] is None
    m = open_map(frames["map"])
    order = np.argsort([r["frame"] for r in m.rows()])  # map rows in frame order
    sims = similarity_rows(m, m.describe([frames["root"] / "q" / n for n in names]))[:, order]
    idx, val = top_k(sequence_scores(sims, L, "seqslam"), 3)
    map_names = [m.names()[i] for i in order]
    for j, q in enumerate(doc["queries"]):
        assert q["frames"] == min(L, j + 1) and q["accepted"] is None
        if j >= L - 1:  # a whole sequence: the score evaluate's whole-traverse search gives this query
            want, scores = [map_names[i] for i in idx[j]], val[j]
        else:  # the first frames: the frames seen so far
            i, scores = match_last_frames(sims[: j + 1], "seqslam", k=3)
            want = [map_names[c] for c in i]
        assert [h["name"] for h in q["matches"]] == want
        np.testing.assert_allclose([h["score"] for h in q["matches"]], scores, atol=2e-5)
        best = next(r for r in m.rows() if r["name"] == q["matches"][0]["name"])
        assert best["frame"] == j and q["matches"][0]["frame"] == j  # the right place, its metadata
        np.testing.assert_allclose(q["matches"][0]["similarity"], sims[j, order.tolist().index(best["row"])],
                                   atol=1e-5)
    # seqmatch and explicit velocities go through the same search
    doc2 = query_json(frames["map"], frames["root"] / "q", tmp_path / "s2.json", "--sequence", "3", "--frame-order",
                  "name", "--seq-method", "seqmatch", "--velocities", "1", "--top-k", "1")
    idx2, val2 = top_k(sequence_scores(sims, 3, "seqmatch", [1.0]), 1)
    assert [q["matches"][0]["name"] for q in doc2["queries"][2:]] == [map_names[i] for i in idx2[2:, 0]]
    np.testing.assert_allclose([q["matches"][0]["score"] for q in doc2["queries"][2:]], val2[2:, 0], atol=2e-5)


def test_sequences_of_a_map_are_searched_apart(tmp_path: Path, frames) -> None:
    """Two sequences inserted one after the other: the stream a3 a4 a5 b0 would run straight
    from a into b if the rows were one traverse; per sequence it cannot."""
    a = write_place_images(tmp_path / "db" / "a", 6, seed=7)
    b = write_place_images(tmp_path / "db" / "b", 6, seed=8)
    (tmp_path / "meta.csv").write_text("name,sequence\n" + "".join(f"a/{p.name},a\n" for p in a)
                                       + "".join(f"b/{p.name},b\n" for p in b))
    m_dir = tmp_path / "map"
    assert main(["map", "build", str(tmp_path / "db"), "--out", str(m_dir), "--checkpoint", str(frames["ckpt"]),
                 "--resize", "64x48", "--metadata", str(tmp_path / "meta.csv")]) == 0
    stream = [a[3], a[4], a[5], b[0]]
    assert main(["map", "query", str(m_dir), *map(str, stream), "--sequence", str(L), "--top-k", "12", "--json",
                 str(tmp_path / "s.json")]) == 0
    doc = json.loads((tmp_path / "s.json").read_text())
    assert doc["sequence"]["map_order"] == "insertion" and doc["sequence"]["sequences"] == 2
    m = open_map(m_dir)
    sims = similarity_rows(m, m.describe(stream))
    last = doc["queries"][-1]
    want = []
    for g in (np.arange(6), np.arange(6, 12)):
        i, v = match_last_frames(sims[:, g], "seqslam", k=6)
        want += [(float(s), m.names()[g[c]]) for c, s in zip(i, v)]
    want.sort(key=lambda t: -t[0])
    assert [h["name"] for h in last["matches"]] == [n for _, n in want]
    np.testing.assert_allclose([h["score"] for h in last["matches"]], [s for s, _ in want], atol=2e-5)
    # as one traverse, the trajectory a3 a4 a5 b0 would score higher than anything per sequence
    _, joined = match_last_frames(sims, "seqslam", k=1)
    assert joined[0] > last["matches"][0]["score"] + 0.1


def test_sequence_threshold_is_stored_per_settings(frames, tmp_path: Path, capsys) -> None:
    import shutil

    m_dir = tmp_path / "map"
    shutil.copytree(frames["map"], m_dir)
    q = frames["root"] / "q"
    base = query_json(m_dir, q, tmp_path / "a.json", "--sequence", str(L), "--frame-order", "name")
    scores = sorted(r["matches"][0]["score"] for r in base["queries"][L - 1:])
    cut = scores[len(scores) // 2]
    assert main(["map", "threshold", str(m_dir), "--sequence", str(L), "--score", str(cut)]) == 0
    capsys.readouterr()
    assert main(["map", "info", str(m_dir), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["sequence_thresholds"] == [{"method": "seqslam", "length": L, "velocities": [0.8, 1.0, 1.25],
                                            "window": 10, "score": cut}]
    doc = query_json(m_dir, q, tmp_path / "b.json", "--sequence", str(L), "--frame-order", "name")
    assert doc["sequence"]["threshold"] == cut
    for r in doc["queries"]:
        full = r["frames"] == L
        assert r["accepted"] is (full and r["matches"][0]["score"] >= cut)  # fewer than L frames: never
    assert sum(r["accepted"] for r in doc["queries"]) >= 4
    # other settings have no threshold; the single-frame threshold is another one
    other = query_json(m_dir, q, tmp_path / "c.json", "--sequence", "3", "--frame-order", "name")
    assert all(r["accepted"] is None for r in other["queries"])
    assert open_map(m_dir).threshold is None
    assert main(["map", "threshold", str(m_dir), "--score", "1"]) == 2  # --score needs --sequence
    assert "--score goes with --sequence" in _error(capsys)
    assert main(["map", "threshold", str(m_dir), "--similarity", "0.5", "--seq-window", "5"]) == 2  # not dropped
    assert "--seq-window 5 set sequence matching" in _error(capsys) and open_map(m_dir).threshold is None
    assert main(["map", "threshold", str(m_dir), "--sequence", str(L), "--clear"]) == 0
    doc = query_json(m_dir, q, tmp_path / "d.json", "--sequence", str(L))
    assert all(r["accepted"] is None for r in doc["queries"])
    assert verify_map(m_dir)["ok"]


def test_a_clipped_window_is_recorded_as_it_ran(frames, tmp_path: Path) -> None:
    q = frames["root"] / "q"
    wide = query_json(frames["map"], q, tmp_path / "w.json", "--sequence", "3", "--seq-window", "50")
    fit = query_json(frames["map"], q, tmp_path / "f.json", "--sequence", "3", "--seq-window", "11")
    assert (wide["sequence"]["window"], wide["sequence"]["window_asked"]) == (11, 50)  # 12 frames: 11 each side
    assert fit["sequence"]["window"] == 11 and "window_asked" not in fit["sequence"]
    assert [r["matches"] for r in wide["queries"]] == [r["matches"] for r in fit["queries"]]


def test_frame_order_of_build_and_add_and_the_out_of_order_warning(frames, tmp_path: Path, caplog) -> None:
    import logging
    import shutil

    q, ckpt = frames["root"] / "q", str(frames["ckpt"])
    plain, named = tmp_path / "plain", tmp_path / "named"
    for m_dir, extra in ((plain, []), (named, ["--frame-order", "name"])):
        assert main(["map", "build", str(q), "--out", str(m_dir), "--checkpoint", ckpt, "--resize", "64x48",
                     *extra]) == 0
    assert open_map(plain).names()[:4] == ["f0.png", "f1.png", "f10.png", "f11.png"]  # sorted by path
    assert open_map(named).names() == [f"f{t}.png" for t in range(12)]
    more = tmp_path / "more"
    more.mkdir()
    for t in (1, 10, 2):
        shutil.copy(q / f"f{t}.png", more / f"g{t}.png")
    assert main(["map", "add", str(named), str(more), "--frame-order", "name"]) == 0
    assert open_map(named).names()[-3:] == ["g1.png", "g2.png", "g10.png"]
    with caplog.at_level(logging.WARNING, logger="mrnetvlad"):
        query_json(plain, q, tmp_path / "p.json", "--sequence", "3", "--frame-order", "name")
        query_json(plain, q, tmp_path / "p2.json", "--sequence", "3", "--frame-order", "name")
    said = [r.getMessage() for r in caplog.records if "insertion order" in r.getMessage()]
    assert len(said) == 1 and "'f11.png' comes before 'f2.png'" in said[0], said  # once per map and process
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="mrnetvlad"):
        query_json(named, q, tmp_path / "n.json", "--sequence", "3", "--frame-order", "name")
    assert not [r for r in caplog.records if "insertion order" in r.getMessage()]


@pytest.mark.parametrize(("args", "msg"), [
    (["--sequence", "0"], "length 0 must be an integer >= 1"),
    (["--sequence", "13"], "longer than the map's longest sequence (12 frames"),
    (["--sequence", "3", "--velocities", "0,1"], "velocities: 0.0 is not > 0"),
    (["--sequence", "3", "--velocities", ","], "velocities: empty"),
    (["--sequence", "3", "--velocities", "fast"], "--velocities: 'fast' is not a comma-separated list"),
    (["--sequence", "3", "--seq-method", "dtw"], "seq_method: unknown 'dtw'"),
    (["--sequence", "3", "--seq-window", "0"], "seq_window: 0 must be >= 1"),
    (["--sequence", "3", "--rerank", "patches"], "--sequence and --rerank do not combine"),
    (["--frame-order", "time"], "frame_order: unknown 'time'"),
    (["--seq-method", "seqmatch"], "--seq-method seqmatch set sequence matching, which runs only with --sequence L"),
])
def test_bad_sequence_queries_are_one_line(frames, tmp_path: Path, capsys, args: list[str], msg: str) -> None:
    out = tmp_path / "q.json"
    assert main(["map", "query", str(frames["map"]), str(frames["root"] / "q"), "--json", str(out), *args]) == 2
    assert msg in _error(capsys)
    assert not out.exists()


def test_sequence_refused_on_maps_too_large_or_half_ordered(frames, tmp_path: Path, capsys, monkeypatch) -> None:
    import mrnetvlad.maps.sequence as seq

    monkeypatch.setattr(seq, "MAX_SEQUENCE_CELLS", 40)
    out = tmp_path / "q.json"
    argv = ["map", "query", str(frames["map"]), str(frames["root"] / "q"), "--json", str(out), "--sequence", "4"]
    assert main(argv) == 2
    assert "4 frames x 12 map images = 48 similarity cells per query, above the limit of 40" in _error(capsys)
    monkeypatch.undo()
    half = tmp_path / "half"
    (tmp_path / "meta.csv").write_text("name,frame\n000.png,0\n001.png,1\n")
    assert main(["map", "build", str(frames["root"] / "refs"), "--out", str(half), "--checkpoint", str(frames["ckpt"]),
                 "--resize", "64x48", "--metadata", str(tmp_path / "meta.csv")]) == 0
    assert main(["map", "query", str(half), str(frames["root"] / "q"), "--sequence", "3"]) == 2
    assert "2 of its 12 images have a frame index" in _error(capsys)


# -- patches ---------------------------------------------------------------------------------------
def test_rerank_query_gives_evaluates_reranked_order(patch_map, tmp_path: Path) -> None:
    root = patch_map["root"]
    out = tmp_path / "r.json"
    spec = f"traverses:{root / 'data' / 'q'},{root / 'data' / 'db'},0"
    assert main(["evaluate", "--dataset", spec, *TINY_MAP, "--bootstrap", "20", "--rerank", f"patches:{PATCH_KEYS},k=4",
                 "--json", str(out)]) == 0
    ev = json.loads(out.read_text())
    rr = np.load(tmp_path / ev["predictions_file"])["indices"]
    gl = np.load(tmp_path / ev["global_predictions_file"])["indices"]
    db = sorted(p.name for p in patch_map["db"].iterdir())
    doc = query_json(patch_map["map"], patch_map["q"], tmp_path / "q.json", "--rerank", "patches:k=4", "--top-k", "5")
    glob = query_json(patch_map["map"], patch_map["q"], tmp_path / "g.json", "--top-k", "5")
    assert doc["rerank"]["k"] == 4 and doc["rerank"]["sizes"] == [2, 3]
    for i, (q, g) in enumerate(zip(doc["queries"], glob["queries"])):
        assert [h["name"] for h in g["matches"]] == [db[c] for c in gl[i, :5]]  # the same global ranking
        assert [h["name"] for h in q["matches"]] == [db[c] for c in rr[i, :5]]  # the same re-ranked ranking
        assert [h["name"] for h in q["matches"]][4:] == [h["name"] for h in g["matches"]][4:]
    assert any(q["matches"][0]["name"] != g["matches"][0]["name"] for q, g in zip(doc["queries"], glob["queries"])) \
        or ev["recalls"] == ev["global_recalls"]
    # a subset of the stored sizes re-ranks with those only
    one = query_json(patch_map["map"], patch_map["q"], tmp_path / "o.json", "--rerank", "patches:k=4,sizes=3,scoring=rapid")
    assert one["rerank"]["sizes"] == [3] and one["rerank"]["scoring"] == "rapid"
    # the k that ran (k=500 over a map of 6 was recorded 500) and every setting, as evaluate records them
    wide = query_json(patch_map["map"], patch_map["q"], tmp_path / "w.json", "--rerank",
                      "patches:k=500,weights=1,2,global_weight=0.5", "--top-k", "3")
    count = len(db)
    assert wide["rerank"]["k"] == count and wide["rerank"]["settings"]["k"] == count
    assert wide["rerank"]["settings"]["weights"] == [1.0, 2.0] and wide["rerank"]["settings"]["global_weight"] == 0.5


def test_patches_follow_the_maps_commits(patch_map, tmp_path: Path, capsys, monkeypatch) -> None:
    import shutil

    m_dir = tmp_path / "map"
    shutil.copytree(patch_map["map"], m_dir)
    info = verify_map(m_dir)
    assert info["patch_images"] == 6 and info["patch_segments"] == 1 and info["uncommitted_patch_files"] == 0
    new = tmp_path / "new"
    new.mkdir()
    shutil.copy(patch_map["q"] / "02.png", new / "n02.png")
    # a crash before the commit: the new segment is on disk, but the map is as it was and verifies
    import mrnetvlad.maps.store as st

    real = st.insert_rows

    def crash(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(st, "insert_rows", crash)
    assert main(["map", "add", str(m_dir), str(new)]) not in (0, 2)  # "interrupted"
    monkeypatch.setattr(st, "insert_rows", real)
    info = verify_map(m_dir)
    assert info["images"] == 6 and info["patch_images"] == 6 and info["uncommitted_patch_files"] == 1
    assert "n02.png" not in open_map(m_dir).names()
    # the add again: the image and its patches commit together, the stale segment is gone
    assert main(["map", "add", str(m_dir), str(new)]) == 0
    info = verify_map(m_dir)
    assert info["images"] == 7 and info["patch_images"] == 7 and info["patch_segments"] == 2
    assert info["uncommitted_patch_files"] == 0
    doc = query_json(m_dir, new / "n02.png", tmp_path / "q.json", "--rerank", "patches:k=4", "--top-k", "2")
    assert doc["queries"][0]["matches"][0]["name"] == "n02.png"
    # remove rewrites the patches of the kept images into one segment
    assert main(["map", "remove", str(m_dir), "00.png"]) == 0
    info = verify_map(m_dir)
    assert info["images"] == 6 and info["patch_images"] == 6 and info["patch_segments"] == 1
    gen = open_map(m_dir).generation  # build 0, add 1, remove 2
    assert gen == 2 and sorted(p.name for p in m_dir.glob("patches.*")) == [f"patches.{gen}.h5"]
    capsys.readouterr()
    assert main(["map", "info", str(m_dir), "--json"]) == 0
    sizes = json.loads(capsys.readouterr().out)["sizes_bytes"]
    assert sizes["patches"] > 0
    # a segment of another model is refused by verify and by a query
    from mrnetvlad.io.features import read_patch_file, write_patch_file

    seg = m_dir / f"patches.{gen}.h5"
    pf = read_patch_file(seg)
    write_patch_file(seg, pf.images, "0" * 16, pf.config, {})
    assert main(["map", "verify", str(m_dir)]) == 2
    assert "made by different models" in _error(capsys)
    assert main(["map", "query", str(m_dir), str(new), "--rerank", "patches:k=4"]) == 2
    assert "made by different models" in _error(capsys)


def test_bad_patch_inputs_are_one_line(patch_map, frames, tmp_path: Path, capsys) -> None:
    q = str(patch_map["q"])
    cases = [
        (["map", "query", str(frames["map"]), q, "--rerank", "patches"], "stores no patches, so it cannot re-rank; "
         "rebuild it with `mrnetvlad map build ... --patches"),
        (["map", "query", str(patch_map["map"]), q, "--rerank", "patches:sizes=5"], "patch size 5 is not stored"),
        (["map", "query", str(patch_map["map"]), q, "--rerank", "patches:dim=4"], "stores patches made with dim=6"),
        (["map", "query", str(patch_map["map"]), q, "--rerank", "patches:levels=2"], "level 2 is not stored"),
        (["map", "query", str(patch_map["map"]), q, "--rerank", "patches:k=0"], "k=0: expected at least 1"),
        (["map", "query", str(patch_map["map"]), q, "--rerank", "patches:cache=x.h5"], "keeps its patches itself"),
        (["map", "build", str(patch_map["db"]), "--out", str(tmp_path / "b"), *TINY_MAP, "--patches", "k=3"],
         "--patches k: a query setting"),
        (["map", "build", str(patch_map["db"]), "--out", str(tmp_path / "b"), *TINY_MAP, "--patches", "sizes=9"],
         "patch size 9: larger than the 4x4"),
        (["map", "add", str(patch_map["map"]), "--features", str(tmp_path / "f.h5")], "stores patches"),
    ]
    before = {p.name: p.stat().st_mtime_ns for p in patch_map["map"].iterdir()}
    for argv, msg in cases:
        assert main(argv) == 2, argv
        assert msg in _error(capsys), argv
    assert not (tmp_path / "b").exists()
    assert {p.name: p.stat().st_mtime_ns for p in patch_map["map"].iterdir() if p.name != "lock"} == \
        {k: v for k, v in before.items() if k != "lock"}
    # the Python API (and the service's /add) cannot add to a map with patches without them
    m = open_map(patch_map["map"])
    with m.writer(), pytest.raises(Exception, match="stores patches"):
        m.add(["x.png"], np.zeros((1, m.dim), np.float32))
    assert store.read_manifest(patch_map["map"])["patches"]["config"]["dim"] == 6
