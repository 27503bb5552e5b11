"""A map through Python, as a library user drives it: an add on a map opened before another
writer's, names and metadata as the CLI and the service check them, the recorded precision, a
feature file of changed images, and what `verify` reports after a kill (a newcomer's probe)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mrnetvlad.cli.main import main
from mrnetvlad.errors import MRNetVLADError, Unavailable
from mrnetvlad.maps import open_map, store, verify_map
from mrnetvlad.maps.build import create_map
from tests.maps_fixtures import tiny_checkpoint, write_place_images


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("maps-api")
    refs = write_place_images(root / "refs", 6, seed=1)
    write_place_images(root / "new", 3, seed=2, prefix="n")
    ckpt = tiny_checkpoint(root / "tiny.pth", refs)
    return {"root": root, "refs": root / "refs", "new": root / "new", "ckpt": ckpt}


def build(world, out: Path) -> Path:
    assert main(["map", "build", str(world["refs"]), "--out", str(out), "--checkpoint", str(world["ckpt"]),
                 "--resize", "64x48"]) == 0
    return out


def test_an_add_on_a_map_opened_before_another_writer_keeps_its_rows(world, tmp_path: Path) -> None:
    """The map object still counted 6 rows after a CLI add of 3: its add truncated the
    descriptors there and the map no longer opened ("holds 7 descriptors, the metadata counts 9")."""
    m_dir = build(world, tmp_path / "map")
    mp = open_map(m_dir)
    assert main(["map", "add", str(m_dir), str(world["new"]), "--prefix", "cli/"]) == 0
    desc = mp.describe([world["new"] / "n000.png"])
    assert mp.add(["py/n000.png"], desc) == 1  # outside writer(): it takes the writer for the call
    assert mp.count == 10 and verify_map(m_dir)["images"] == 10
    again = open_map(m_dir)
    assert again.names()[6:9] == ["cli/n000.png", "cli/n001.png", "cli/n002.png"] and again.names()[-1] == "py/n000.png"
    np.testing.assert_allclose(np.asarray(again.descriptors()[-1], np.float32), desc[0], atol=2e-3)


def test_names_and_metadata_through_python_are_checked_as_the_service_checks_them(world, tmp_path: Path) -> None:
    m_dir = build(world, tmp_path / "map")
    mp = open_map(m_dir)
    desc = mp.describe(sorted(world["new"].iterdir()))
    with pytest.raises(MRNetVLADError, match="names: expected a list of image names, got the string 'abc'"):
        mp.add("abc", desc)  # was three images a, b and c
    with pytest.raises(MRNetVLADError, match="match: 3 query descriptors, expected a list of as many names"):
        mp.match(desc, ["a"], 2)  # zip dropped two queries
    for record, msg in (({"latitude": 999}, r"metadata\[0\].latitude: 999 is out of range"),
                        ({"frame": "seven"}, r"metadata\[0\].frame: expected an integer"),
                        ({"colour": 1}, r"metadata\[0\]: unknown field 'colour'"),
                        ({"name": "x.png"}, r"metadata\[0\].name: an image's name is given in names")):
        with pytest.raises(MRNetVLADError, match=msg):
            mp.add(["a.png"], desc[:1], metadata=[record])
        with pytest.raises(MRNetVLADError, match=msg):
            create_map(tmp_path / "other", mp.model, mp.variant, ["a.png"], desc[:1], metadata=[record])
    with pytest.raises(MRNetVLADError, match="metadata: 1 record"):
        mp.add(["a.png", "b.png"], desc[:2], metadata=[{}])
    assert mp.count == 6 and not (tmp_path / "other").exists()
    # a pose as stored (a JSON list) passes again, as merge hands it on
    mp.add(["a.png"], desc[:1], metadata=[{"pose": "[1.0, 2.0, 3.0]", "frame": 7, "latitude": 35.5}])
    row = open_map(m_dir).rows()[-1]
    assert row["frame"] == 7 and row["latitude"] == 35.5 and row["pose"] == "[1.0, 2.0, 3.0]"


def test_create_map_records_the_precision_its_model_ran_in(world, tmp_path: Path) -> None:
    mp = open_map(build(world, tmp_path / "map"))
    desc = np.asarray(mp.descriptors(), np.float32)
    mp.model.set_precision("bf16")
    made = create_map(tmp_path / "bf", mp.model, mp.variant, mp.names(), desc)
    assert made.manifest["precision"] == "bf16" and store.read_manifest(tmp_path / "bf")["precision"] == "bf16"


def test_a_feature_file_of_images_changed_since_is_refused(world, tmp_path: Path, capsys) -> None:
    """`map add --features` stored a replaced image's old descriptor under its name."""
    m_dir = build(world, tmp_path / "map")
    imgs = tmp_path / "imgs"
    shutil.copytree(world["new"], imgs)
    feats = tmp_path / "f.h5"
    assert main(["extract", str(imgs), "--out", str(feats), "--checkpoint", str(world["ckpt"]),
                 "--resize", "64x48"]) == 0
    shutil.copyfile(world["refs"] / "000.png", imgs / "n001.png")  # another image, another size
    capsys.readouterr()
    for argv in (["map", "add", str(m_dir), "--features", str(feats)],
                 ["map", "query", str(m_dir), "--features", str(feats), "--json", str(tmp_path / "q.json")]):
        assert main(argv) == 2
        assert "n001.png was described from" in capsys.readouterr().err
    assert open_map(m_dir).count == 6 and not (tmp_path / "q.json").exists()


def test_verify_names_what_a_kill_left_and_a_moved_map_is_unavailable(world, tmp_path: Path) -> None:
    m_dir = build(world, tmp_path / "map")
    (m_dir / ".index.9.faiss.abc-1.tmpxyz.faiss.tmp").write_bytes(b"x" * 100)  # a killed rewrite's temporary
    (m_dir / store.UPLOADS).mkdir()
    (m_dir / store.UPLOADS / "killed.png").write_bytes(b"png")  # a service add killed before its commit
    doc = verify_map(m_dir)
    assert doc["uncommitted_files"] == [".index.9.faiss.abc-1.tmpxyz.faiss.tmp"] and doc["uncommitted_file_bytes"] == 100
    assert doc["uploads_without_image"] == ["killed.png"]
    assert main(["map", "remove", str(m_dir), "000.png"]) == 0  # generation 1
    (m_dir / "index.0.faiss").write_bytes(b"x")  # an older generation's file (a reader's, maybe): not uncommitted
    assert verify_map(m_dir)["uncommitted_files"] == []
    mp = open_map(m_dir)
    one = np.asarray(mp.descriptors()[:1], np.float32)
    m_dir.rename(tmp_path / "moved")
    with pytest.raises(Unavailable, match="has no meta.sqlite"):  # a traceback from like_folder (a 500)
        mp.add(["x.png"], one)


def test_the_client_sends_relative_names_and_says_when_no_service_answers(tmp_path: Path) -> None:
    from mrnetvlad.client import Client, ServiceError, encode_multipart, sent_name

    assert [sent_name(p) for p in ("seq2/0001.jpg", "./a.jpg", "/abs/x.jpg", "../x.jpg")] == [
        "seq2/0001.jpg", "a.jpg", "x.jpg", "x.jpg"]  # two sequences' 0001.jpg were one name
    with pytest.raises(MRNetVLADError, match="images: expected a list of image files, got one str 'q.jpg'"):
        encode_multipart("q.jpg", {})  # sent as the files q, ., j, p, g
    with pytest.raises(ServiceError, match="no answer") as err:  # a raw URLError before
        Client("http://127.0.0.1:9", timeout=5).health()
    assert err.value.status is None


def test_a_reader_that_leaves_early_is_no_traceback(world, tmp_path: Path) -> None:
    """`mrnetvlad map info M | head -c 1`: a BrokenPipeError traceback once the disk-full handler
    (an OSError) came before its own."""
    import subprocess

    from tests.maps_fixtures import cli, env

    m_dir = build(world, tmp_path / "map")
    proc = subprocess.Popen(cli("map", "info", m_dir, "--json"), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=env())
    proc.stdout.close()  # before the child writes: its first write meets a closed pipe
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141 and "Traceback" not in err, err


def test_map_query_prints_every_match_and_names_a_repeated_image_apart(world, tmp_path: Path, capsys) -> None:
    """Without --json the best match alone was printed (--top-k 3 had no effect) with Python's
    None; one image given twice gave two results of one name."""
    import json

    m_dir = build(world, tmp_path / "map")
    img = str(world["refs"] / "001.png")
    capsys.readouterr()
    assert main(["map", "query", str(m_dir), img, "--top-k", "3"]) == 0
    line = capsys.readouterr().out.strip()
    fields = line.split("\t")
    assert fields[0] == "001.png" and fields[1] == "accepted=-" and len(fields) == 2 + 3
    assert fields[2].startswith("001.png 1.0000") and "None" not in line
    assert main(["map", "query", str(m_dir), img, img, "--json", str(tmp_path / "q.json"), "--pairs",
                 str(tmp_path / "p.txt")]) == 0
    names = [q["name"] for q in json.loads((tmp_path / "q.json").read_text())["queries"]]
    assert len(set(names)) == 2 and names[1].endswith("#2")
    assert "#" not in (tmp_path / "p.txt").read_text()  # hloc reads images by these names: file names
