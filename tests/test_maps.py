"""Place maps: the lifecycle through the CLI, h5 features of the map's model, shards and merge,
compressed maps, file modes, and the atomic commit (an interrupted write leaves the map whole)."""

from __future__ import annotations

import json
import os
import shutil
import stat
from pathlib import Path

import numpy as np
import pytest

from mrnetvlad.cli.main import main
from mrnetvlad.io.feature_parts import PartWriter
from mrnetvlad.maps import open_map, store, verify_map
from tests.maps_fixtures import digest, tiny_checkpoint, write_place_images

TINY = ["--weights", "random", "--resize", "64x48", "--scales", "1", "--num-clusters", "4"]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("maps")
    refs = write_place_images(root / "refs", 10, seed=1)
    new = write_place_images(root / "new" / "seq2", 3, seed=2, prefix="n")
    ckpt = tiny_checkpoint(root / "tiny.pth", refs)
    return {"root": root, "refs": root / "refs", "new": root / "new", "ckpt": ckpt, "ref_paths": refs, "new_paths": new}


def build(world, out: Path, *extra: str) -> Path:
    assert main(["map", "build", str(world["refs"]), "--out", str(out), "--checkpoint", str(world["ckpt"]),
                 "--resize", "64x48", *extra]) == 0
    return out


def test_lifecycle_build_query_add_remove_threshold(world, tmp_path: Path, capsys, caplog) -> None:
    old = os.umask(0o022)
    try:
        csv = tmp_path / "meta.csv"
        csv.write_text("name,timestamp,sequence,frame,utm_easting,utm_northing,pose\n"
                       "003.png,2024-01-01T10:00:00,s1,3,500.5,4200.25,1 2 3 0 0 0 1\n")
        m_dir = tmp_path / "map"
        # no checkpoint: the model is fitted once on the map's images
        assert main(["map", "build", str(world["refs"]), "--out", str(m_dir), *TINY, "--metadata", str(csv),
                     "--threshold", "0.9"]) == 0
        capsys.readouterr()
        assert main(["map", "info", str(m_dir), "--json"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["images"] == 10 and info["dtype"] == "float16" and info["model"]["num_clusters"] == 4
        assert info["index"]["factory"] == "Flat" and info["threshold"] == 0.9
        assert info["sizes_bytes"]["descriptors"] == 10 * info["dim"] * 2

        out = tmp_path / "q.json"
        pairs = tmp_path / "pairs.txt"
        assert main(["map", "query", str(m_dir), str(world["refs"]), "--top-k", "3", "--json", str(out),
                     "--pairs", str(pairs)]) == 0
        doc = json.loads(out.read_text())
        assert doc["model_fingerprint"] == info["model_fingerprint"] and len(doc["queries"]) == 10
        for q in doc["queries"]:  # every map image finds itself first
            assert q["matches"][0]["name"] == q["name"] and q["matches"][0]["similarity"] > 0.99
            assert len(q["matches"]) == 3 and q["accepted"] is True
        hit = next(q for q in doc["queries"] if q["name"] == "003.png")["matches"][0]
        assert hit["sequence"] == "s1" and hit["frame"] == 3 and hit["pose"] == [1, 2, 3, 0, 0, 0, 1]
        assert hit["utm_easting"] == 500.5 and hit["timestamp"] == "2024-01-01T10:00:00"
        assert pairs.read_text().splitlines()[0] == "000.png 000.png" and len(pairs.read_text().splitlines()) == 30

        assert main(["map", "add", str(m_dir), str(world["new"])]) == 0
        m = open_map(m_dir)
        assert m.count == 13 and m.names()[-3:] == ["seq2/n000.png", "seq2/n001.png", "seq2/n002.png"]
        res = m.match(m.describe(world["new_paths"]), ["a", "b", "c"], 1)
        assert [r["matches"][0]["name"] for r in res] == m.names()[-3:]

        assert main(["map", "threshold", str(m_dir), "--similarity", "1.0"]) == 0
        assert main(["map", "query", str(m_dir), str(world["new_paths"][0]), "--json", str(out)]) == 0
        q = json.loads(out.read_text())["queries"][0]
        assert q["name"] == "n000.png" and q["accepted"] is (q["matches"][0]["similarity"] >= 1.0)
        assert main(["map", "threshold", str(m_dir), "--clear"]) == 0
        caplog.set_level("WARNING", logger="mrnetvlad")
        assert main(["map", "query", str(m_dir), str(world["new_paths"][0]), "--json", str(out),
                     "--precision", "bf16"]) == 0
        assert json.loads(out.read_text())["queries"][0]["accepted"] is None
        assert "described in fp32, queried in bf16" in caplog.text  # --precision reaches the map's model

        assert main(["map", "remove", str(m_dir), "003.png", "seq2/n001.png"]) == 0
        assert main(["map", "verify", str(m_dir)]) == 0
        m = open_map(m_dir)
        assert m.count == 11 and "003.png" not in m.names() and m.names()[-2:] == ["seq2/n000.png", "seq2/n002.png"]
        res = m.match(m.describe([world["new_paths"][2]]), ["x"], 1)
        assert res[0]["matches"][0]["name"] == "seq2/n002.png"
        caplog.clear()
        assert main(["map", "add", str(m_dir), str(world["refs"] / "003.png"), "--precision", "bf16"]) == 0
        assert "described in fp32, queried in bf16" in caplog.text and open_map(m_dir).count == 12
        for p in list(m_dir.iterdir()) + [m_dir, out, pairs]:  # files respect the umask
            want = 0o755 if p.is_dir() else 0o644
            assert stat.S_IMODE(p.stat().st_mode) == want, p
    finally:
        os.umask(old)


def _h5(path: Path, names: list[str], desc: np.ndarray, fingerprint: str) -> Path:
    """An h5 feature file as ``extract`` writes it, carrying ``fingerprint`` (its attribute)."""
    writer = PartWriter(path, {"variant": "BR", "fingerprint": fingerprint}, fingerprint)
    writer.write(0, names, desc)
    writer.finalise(1)
    return path


def test_h5_features_of_the_map_model_only(world, tmp_path: Path, capsys, caplog) -> None:
    m_dir = build(world, tmp_path / "map")
    m = open_map(m_dir)
    desc = m.describe(world["new_paths"])
    names = [f"h5/{p.name}" for p in world["new_paths"]]
    assert main(["map", "add", str(m_dir), "--features", str(_h5(tmp_path / "new.h5", names, desc, m.fingerprint))]) == 0
    m = open_map(m_dir)
    assert m.count == 13 and m.names()[10:] == names
    np.testing.assert_allclose(np.asarray(m.descriptors()[10:], dtype=np.float32), desc, atol=2e-3)
    out = tmp_path / "q.json"
    assert main(["map", "query", str(m_dir), "--features", str(tmp_path / "new.h5"), "--json", str(out)]) == 0
    assert [q["matches"][0]["name"] for q in json.loads(out.read_text())["queries"]] == names
    # a file of another model, or of unknown origin, is refused: one line each, nothing changed
    other = _h5(tmp_path / "other.h5", ["o1.png", "o2.png", "o3.png"], desc, "0123456789abcdef")
    unknown = _h5(tmp_path / "unknown.h5", ["u1.png", "u2.png", "u3.png"], desc, None)
    before = digest(m_dir)
    capsys.readouterr()
    assert main(["map", "query", str(m_dir), "--features", str(other)]) == 2
    assert main(["map", "add", str(m_dir), "--features", str(other)]) == 2
    assert main(["map", "add", str(m_dir), "--features", str(unknown)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all("different models" in e for e in err[:2]) and "no model fingerprint" in err[2]
    # the file's descriptors were made already: --precision beside them is refused, not dropped
    for command in ("query", "add"):
        assert main(["map", command, str(m_dir), "--features", str(tmp_path / "new.h5"), "--precision", "bf16"]) == 2
        assert "--precision bf16 is not used" in capsys.readouterr().err
    assert digest(m_dir) == before
    # a file of the map's model made in another precision is allowed and said
    made = _h5(tmp_path / "bf16.h5", names, desc, m.fingerprint)
    import h5py

    with h5py.File(made, "a") as fh:
        fh.attrs["mrnetvlad_config"] = json.dumps(json.loads(fh.attrs["mrnetvlad_config"]) | {"precision": "bf16"})
    assert main(["map", "query", str(m_dir), "--features", str(made)]) == 0
    assert "described in bf16, map" in caplog.text


def test_shards_merge_like_one_build(world, tmp_path: Path, capsys, caplog) -> None:
    whole = open_map(build(world, tmp_path / "whole"))
    parts = [build(world, tmp_path / f"s{i}", "--shard", f"{i}/3") for i in (0, 2)]
    capsys.readouterr()
    assert main(["map", "merge", str(parts[0]), str(parts[1]), "--out", str(tmp_path / "bad")]) == 2
    assert "shard 1/3 is missing" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    parts.insert(1, build(world, tmp_path / "s1", "--shard", "1/3"))
    assert [open_map(p).count for p in parts] == [3, 3, 4]
    assert main(["map", "merge", str(parts[2]), str(parts[0]), str(parts[1]), "--out", str(tmp_path / "merged")]) == 0
    merged = open_map(tmp_path / "merged")
    assert merged.names() == whole.names() and merged.fingerprint == whole.fingerprint
    np.testing.assert_array_equal(np.asarray(merged.descriptors()), np.asarray(whole.descriptors()))
    assert "map merge: the parts'" not in caplog.text
    # parts stored or thresholded differently: merged without rounding or a borrowed threshold, and said
    odd = build(world, tmp_path / "s1f", "--shard", "1/3", "--float32", "--threshold", "0.5")
    assert main(["map", "merge", str(parts[0]), str(odd), str(parts[2]), "--out", str(tmp_path / "mixed")]) == 0
    mixed = open_map(tmp_path / "mixed")
    assert mixed.manifest["dtype"] == "float32" and mixed.threshold is None
    assert "descriptor dtypes differ (float16, float32)" in caplog.text and "accept thresholds differ" in caplog.text
    np.testing.assert_array_equal(np.asarray(mixed.descriptors())[3:6], np.asarray(open_map(odd).descriptors()))
    assert main(["map", "build", str(world["refs"]), "--out", str(tmp_path / "x"), "--shard", "0/2", *TINY]) == 2
    assert "--checkpoint" in capsys.readouterr().err
    # one CSV of the whole folder serves each shard (a row of another shard's image was refused)
    csv = tmp_path / "all.csv"
    csv.write_text("name,frame\n" + "".join(f"{n},{i}\n" for i, n in enumerate(whole.names())))
    with_meta = open_map(build(world, tmp_path / "m1", "--shard", "1/3", "--metadata", str(csv)))
    assert [r["frame"] for r in with_meta.rows()] == [3, 4, 5]
    csv.write_text("name,frame\nnot-there.png,1\n")
    assert main(["map", "build", str(world["refs"]), "--out", str(tmp_path / "m2"), "--checkpoint", str(world["ckpt"]),
                 "--resize", "64x48", "--shard", "1/3", "--metadata", str(csv)]) == 2  # a misspelt name still refused


def test_ivfpq_refine_map_add_remove(world, tmp_path: Path) -> None:
    refs = write_place_images(tmp_path / "many", 40, seed=7)
    ckpt = world["ckpt"]
    m_dir = tmp_path / "ivf"
    assert main(["map", "build", str(tmp_path / "many"), "--out", str(m_dir), "--checkpoint", str(ckpt), "--resize",
                 "64x48", "--index", "ivfpq-refine", "--index-param", "sketch_dim=32", "--index-param", "nlist=2", "--index-param", "k_factor=8"]) == 0
    m = open_map(m_dir)
    assert m.manifest["index"]["factory"].startswith("PCA32,IVF2,") and m.snapshot_index_file() is not None
    top = m.match(m.describe(refs[:5]), ["q"] * 5, 1)
    assert [r["matches"][0]["name"] for r in top] == [p.name for p in refs[:5]]
    assert main(["map", "add", str(m_dir), str(world["new"])]) == 0
    assert main(["map", "remove", str(m_dir), "000.png"]) == 0
    assert verify_map(m_dir)["images"] == 42
    m = open_map(m_dir)
    top = m.match(m.describe(world["new_paths"]), ["q"] * 3, 1)
    assert [r["matches"][0]["name"] for r in top] == [f"seq2/n{i:03d}.png" for i in range(3)]
    assert sorted(p.name for p in m_dir.glob("index.*")) == [m.snapshot_index_file()]


def test_interrupted_write_leaves_the_last_commit(world, tmp_path: Path) -> None:
    """What a kill between the descriptor append and the commit leaves: a tail and an index file
    that no state names. Readers ignore both; the next writer drops them."""
    m_dir = build(world, tmp_path / "map")
    m = open_map(m_dir)
    desc = m_dir / m.snapshot_descriptor_file()
    with open(desc, "ab") as fh:
        fh.write(b"\x07" * 1000)
    (m_dir / "index.9.faiss").write_bytes(b"partial")
    left = verify_map(m_dir)
    assert left["uncommitted_bytes"] == 1000 and left["uncommitted_files"] == ["index.9.faiss"]
    assert open_map(m_dir).count == 10
    assert main(["map", "add", str(m_dir), str(world["new"])]) == 0
    assert desc.stat().st_size == 13 * m.dim * 2 and not (m_dir / "index.9.faiss").exists()
    assert verify_map(m_dir) == {"map": str(m_dir), "images": 13, "generation": 1, "uncommitted_bytes": 0, "index_file_rows": None,
                               "uncommitted_files": [], "uncommitted_file_bytes": 0, "uploads_without_image": [], "ok": True}


def test_store_layout_constants_name_real_files(world, tmp_path: Path) -> None:
    m_dir = build(world, tmp_path / "map")
    names = {p.name for p in m_dir.iterdir()}
    assert {store.MANIFEST, store.MODEL, store.DATABASE, "descriptors.0.f16"} <= names
    manifest = json.loads((m_dir / store.MANIFEST).read_text())
    assert manifest["format"] == store.FORMAT and manifest["version"] == store.VERSION
    assert manifest["image_root"] == str(world["refs"].resolve())


def test_map_add_prefix_keeps_a_second_traverse_apart(world, tmp_path: Path, capsys) -> None:
    """A second traverse whose files are named like the map's (0000.png ...) was refused with no
    way to add it but renaming; ``--prefix`` names them apart, for images and feature files."""
    m_dir = build(world, tmp_path / "map")
    capsys.readouterr()
    assert main(["map", "add", str(m_dir), str(world["refs"])]) == 2  # the same names again
    assert "map add --prefix NAME/ keeps new names apart" in capsys.readouterr().err
    assert main(["map", "add", str(m_dir), str(world["refs"]), "--prefix", "night/"]) == 0
    m = open_map(m_dir)
    assert m.count == 20 and m.names()[10:] == [f"night/{n}" for n in m.names()[:10]]
    h5 = _h5(tmp_path / "n.h5", ["a.png"], m.describe(world["new_paths"][:1]), m.fingerprint)
    assert main(["map", "add", str(m_dir), "--features", str(h5), "--prefix", "h5/"]) == 0
    assert open_map(m_dir).names()[-1] == "h5/a.png"
    for bad in ("/abs/", "a b/", "../up/"):
        assert main(["map", "add", str(m_dir), str(world["refs"]), "--prefix", bad]) == 2
    assert open_map(m_dir).count == 21


def test_query_files_of_one_name_from_two_folders_keep_apart(world, tmp_path: Path) -> None:
    """`map query M a/x.png b/x.png`: both results were named "x.png"."""
    m_dir = build(world, tmp_path / "map")
    for folder, src in (("a", world["ref_paths"][0]), ("b", world["ref_paths"][1])):
        (tmp_path / folder).mkdir()
        shutil.copyfile(src, tmp_path / folder / "x.png")
    out = tmp_path / "q.json"
    assert main(["map", "query", str(m_dir), str(tmp_path / "a" / "x.png"), str(tmp_path / "b" / "x.png"),
                 "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert [q["name"] for q in doc["queries"]] == ["a/x.png", "b/x.png"]


def test_metadata_is_set_in_place_and_seen_by_an_open_map(world, tmp_path: Path, capsys) -> None:
    """``map metadata``: the CSV's columns of the images it lists change (an empty cell clears
    one), other fields and images stay; a map opened before (a service) sees it on refresh."""
    m_dir = tmp_path / "map"
    (tmp_path / "meta.csv").write_text("name,latitude,longitude,sequence\n000.png,10,20,a\n001.png,11,21,a\n")
    build(world, m_dir, "--metadata", str(tmp_path / "meta.csv"))
    served = open_map(m_dir)
    (tmp_path / "fix.csv").write_text("name,latitude,frame\n000.png,12.5,5\n001.png,,6\n004.png,-1,7\n")
    assert main(["map", "metadata", str(m_dir), str(tmp_path / "fix.csv")]) == 0
    assert "set latitude, frame of 3 images" in capsys.readouterr().out
    assert served.refresh() is True
    rows = {r["name"]: r for r in served.rows()}
    assert (rows["000.png"]["latitude"], rows["000.png"]["longitude"], rows["000.png"]["frame"]) == (12.5, 20.0, 5)
    assert (rows["001.png"]["latitude"], rows["001.png"]["sequence"], rows["001.png"]["frame"]) == (None, "a", 6)
    assert (rows["004.png"]["latitude"], rows["004.png"]["longitude"]) == (-1.0, None)
    assert rows["002.png"]["latitude"] is None and served.count == 10
    assert verify_map(m_dir)["images"] == 10
    # refused, nothing changed: a short line (its missing cells cleared those fields), a column given
    # twice (the last one was stored); a byte-order mark (Excel's UTF-8) is read as UTF-8
    for text, msg in (("name,latitude,frame\n000.png,1\n", "line 2 has fewer values than the header"),
                      ("name,latitude,latitude\n000.png,1,2\n", "column 'latitude' appears twice")):
        (tmp_path / "bad.csv").write_text(text)
        assert main(["map", "metadata", str(m_dir), str(tmp_path / "bad.csv")]) == 2
        assert msg in capsys.readouterr().err
    (tmp_path / "bom.csv").write_bytes(b"\xef\xbb\xbfname,sequence\n002.png,b\n")
    assert main(["map", "metadata", str(m_dir), str(tmp_path / "bom.csv")]) == 0
    assert served.refresh() and {r["name"]: r for r in served.rows()}["002.png"]["sequence"] == "b"
    assert {r["name"]: r for r in served.rows()}["000.png"]["latitude"] == 12.5
    hit = served.match(served.describe([world["refs"] / "000.png"]), ["q"], 1)[0]["matches"][0]
    assert hit["name"] == "000.png" and hit["latitude"] == 12.5 and hit["frame"] == 5


def test_commands_that_describe_nothing_leave_the_model_unloaded(world, tmp_path: Path, capsys, monkeypatch) -> None:
    """``map info / threshold / metadata / remove`` edit the manifest or SQLite only: they loaded
    the map's model (VGG-16 weights) for nothing, and failed on a model file they never use."""
    import mrnetvlad.maps.map as map_module

    m_dir = build(world, tmp_path / "map")

    def refuse(*_args, **_kwargs):
        raise AssertionError("the model was loaded")

    monkeypatch.setattr(map_module, "load_map_model", refuse)
    (tmp_path / "meta.csv").write_text("name,frame\n000.png,3\n")
    for argv in (["info", str(m_dir)], ["threshold", str(m_dir), "--similarity", "0.5"],
                 ["metadata", str(m_dir), str(tmp_path / "meta.csv")], ["remove", str(m_dir), "009.png"]):
        assert main(["map", *argv]) == 0, argv
    capsys.readouterr()
    monkeypatch.undo()
    info = verify_map(m_dir)
    assert info["images"] == 9
    m = open_map(m_dir)
    assert m.threshold == 0.5 and {r["name"]: r for r in m.rows()}["000.png"]["frame"] == 3



def test_query_outputs_stay_out_of_the_map_and_apart(world, tmp_path: Path, capsys) -> None:
    """``map query --pairs MAP/model.pth`` (or ``--json MAP/manifest.json``) destroyed the map;
    ``--json o.txt --pairs o.txt`` kept only the pairs, both reported written."""
    m_dir = build(world, tmp_path / "map")
    before = digest(m_dir)
    q = world["ref_paths"][1]
    capsys.readouterr()
    for extra, msg in ((["--pairs", str(m_dir / "model.pth")], "lies inside"),
                       (["--json", str(m_dir / "manifest.json")], "lies inside"),
                       (["--json", str(tmp_path / "o.txt"), "--pairs", str(tmp_path / "o.txt")], "is also --json"),
                       (["--json", str(q)], "which this command reads")):
        assert main(["map", "query", str(m_dir), str(q), *extra]) == 2, extra
        assert msg in capsys.readouterr().err
    assert digest(m_dir) == before and not (tmp_path / "o.txt").exists()


def test_verify_info_and_sequence_threshold_keys(world, tmp_path: Path, capsys) -> None:
    """``verify`` names files an interrupted write left (a 7 MB descriptors file was not
    mentioned); ``info`` lists sequence thresholds (only --json did); velocities in another
    order are the same search (they found another threshold, or none)."""
    from mrnetvlad.maps.sequence import SequenceSettings, _same_key

    m_dir = build(world, tmp_path / "map", "--metadata", str(_frames_csv(tmp_path, 10)))
    (m_dir / "descriptors.99.f16").write_bytes(b"\0" * 4096)  # as a remove killed before its commit leaves
    capsys.readouterr()
    assert main(["map", "verify", str(m_dir)]) == 0
    assert "1 file(s) of an interrupted write (4096 bytes: descriptors.99.f16)" in capsys.readouterr().out
    assert main(["map", "threshold", str(m_dir), "--sequence", "3", "--velocities", "1.25,1,0.8", "--score", "1.5"]) == 0
    capsys.readouterr()
    assert main(["map", "info", str(m_dir)]) == 0
    assert "sequence threshold: seqslam L=3 velocities=0.8,1,1.25 window=10 score 1.5" in capsys.readouterr().out
    a, b = SequenceSettings(3, velocities=(1.25, 1.0, 0.8)), SequenceSettings(3, velocities=(0.8, 1.0, 1.25))
    assert a.key() == b.key()
    assert _same_key({**a.key(), "velocities": [1.25, 1.0, 0.8], "score": 1.0}, b.key())  # stored before the sort
    (m_dir / "index.html").write_text("the user's")  # not a generation file: never reported, never removed
    assert main(["map", "remove", str(m_dir), "009.png"]) == 0
    assert not (m_dir / "descriptors.99.f16").exists() and (m_dir / "index.html").is_file()  # the remove swept it


def _frames_csv(tmp_path: Path, n: int) -> Path:
    path = tmp_path / "frames.csv"
    path.write_text("name,frame\n" + "".join(f"{i:03d}.png,{i}\n" for i in range(n)))
    return path
