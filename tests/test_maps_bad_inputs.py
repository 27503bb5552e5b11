"""Maps given bad input through the CLI: one line, exit code 2, the map unchanged; a second
writer is told "map is locked" at once."""

from __future__ import annotations

import json
import shutil
import sqlite3
import time
from pathlib import Path

import pytest

from mrnetvlad.cli.main import main
from mrnetvlad.maps import store
from mrnetvlad.maps.locks import file_lock
from tests.maps_fixtures import digest, tiny_checkpoint, write_place_images


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("bad")
    refs = write_place_images(root / "refs", 6, seed=3)
    write_place_images(root / "new", 2, seed=4, prefix="n")
    ckpt = tiny_checkpoint(root / "tiny.pth", refs)
    assert main(["map", "build", str(root / "refs"), "--out", str(root / "map"), "--checkpoint", str(ckpt),
                 "--resize", "64x48"]) == 0
    other = tiny_checkpoint(root / "other.pth", write_place_images(root / "o", 6, seed=9))
    return {"root": root, "map": root / "map", "new": root / "new", "refs": root / "refs", "other": other}


def _set_state(m: Path, **values) -> None:
    con = sqlite3.connect(m / store.DATABASE)
    con.executemany("UPDATE state SET value = ? WHERE key = ?", [(json.dumps(v), k) for k, v in values.items()])
    con.commit()
    con.close()


def _delete_row(m: Path) -> None:
    con = sqlite3.connect(m / store.DATABASE)
    con.execute("DELETE FROM images WHERE row = 5")
    con.commit()
    con.close()


def _manifest(m: Path, **changes) -> None:
    data = json.loads((m / store.MANIFEST).read_text())
    data.update(changes)
    (m / store.MANIFEST).write_text(json.dumps(data))


CASES = {
    "missing manifest": (lambda m, w: (m / store.MANIFEST).unlink(), "has no manifest.json"),
    "corrupt manifest": (lambda m, w: (m / store.MANIFEST).write_text('{"format": "mrnetvlad-map", "vers'),
                         "not readable JSON"),
    "other format version": (lambda m, w: _manifest(m, version=99), "format version 99 is not supported"),
    "corrupt sqlite": (lambda m, w: (m / store.DATABASE).write_bytes(b"not a database at all" * 100),
                       "not a readable SQLite database"),
    "descriptor count mismatch": (lambda m, w: _truncate(m / "descriptors.0.f16"), "descriptor/metadata count mismatch"),
    "metadata count mismatch": (lambda m, w: _delete_row(m), "metadata count mismatch"),
    "state count mismatch": (lambda m, w: _set_state(m, count=9), "count mismatch"),
    "wrong fingerprint": (lambda m, w: shutil.copyfile(w["other"], m / store.MODEL), "wrong fingerprint"),
}


def _truncate(path: Path) -> None:
    with open(path, "r+b") as fh:
        fh.truncate(path.stat().st_size // 2)


@pytest.mark.parametrize("case", list(CASES))
def test_broken_map_one_line_exit_2_unchanged(pristine, tmp_path: Path, capsys, case: str) -> None:
    m = tmp_path / "map"
    shutil.copytree(pristine["map"], m)
    breaks, expected = CASES[case]
    breaks(m, pristine)
    before = digest(m)
    for argv in (["map", "verify", str(m)], ["map", "add", str(m), str(pristine["new"])],
                 ["map", "query", str(m), str(pristine["new"])]):
        capsys.readouterr()
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expected in err[0] and str(m) in err[0], (argv, err)
    assert digest(m) == before


def test_duplicate_names_on_add(pristine, tmp_path: Path, capsys) -> None:
    m = tmp_path / "map"
    shutil.copytree(pristine["map"], m)
    before = digest(m)
    capsys.readouterr()
    assert main(["map", "add", str(m), str(pristine["refs"])]) == 2  # every name is there already
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'000.png': already in map" in err[0]
    twice = tmp_path / "twice"
    (twice / "a").mkdir(parents=True)
    (twice / "b").mkdir()
    shutil.copy(pristine["new"] / "n000.png", twice / "a" / "x.png")
    shutil.copy(pristine["new"] / "n001.png", twice / "b" / "x.png")
    assert main(["map", "add", str(m), str(twice / "a" / "x.png"), str(twice / "b" / "x.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'x.png': given twice" in err[0]
    assert main(["map", "remove", str(m), "nope.png"]) == 2
    assert "'nope.png': not in map" in capsys.readouterr().err
    bad_csv = tmp_path / "m.csv"
    bad_csv.write_text("name,frame\nn000.png,seven\n")
    assert main(["map", "add", str(m), str(pristine["new"]), "--metadata", str(bad_csv)]) == 2
    assert "frame: expected an integer" in capsys.readouterr().err
    assert digest(m) == before


def test_build_over_existing_map_refused(pristine, capsys) -> None:
    before = digest(pristine["map"])
    assert main(["map", "build", str(pristine["refs"]), "--out", str(pristine["map"]), "--weights", "random"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert digest(pristine["map"]) == before


def test_second_writer_is_told_map_is_locked_at_once(pristine, tmp_path: Path, capsys) -> None:
    m = tmp_path / "map"
    shutil.copytree(pristine["map"], m)
    before = digest(m)
    with file_lock(m):  # the first writer
        capsys.readouterr()
        t0 = time.monotonic()
        assert main(["map", "add", str(m), str(pristine["new"])]) == 2
        waited = time.monotonic() - t0
        err = capsys.readouterr().err.strip().splitlines()
        assert main(["map", "remove", str(m), "000.png"]) == 2
        assert main(["map", "threshold", str(m), "--similarity", "0.5"]) == 2
    assert len(err) == 1 and f"map {m} is locked" in err[0]
    assert waited < 30  # it does not wait for the lock (opening the model is all it does first)
    assert digest(m) == before
    assert main(["map", "add", str(m), str(pristine["new"])]) == 0  # released: the next writer goes ahead


def test_two_builds_of_one_map_at_once(pristine, tmp_path: Path, capsys, monkeypatch) -> None:
    """The second to finish ended in a traceback (renaming its folder onto the first's map)."""
    import mrnetvlad.maps.build as build

    m, real = tmp_path / "map", build._write_parts

    def the_other_build_finishes_first(*args, **kwargs):
        shutil.copytree(pristine["map"], m)
        return real(*args, **kwargs)

    monkeypatch.setattr(build, "_write_parts", the_other_build_finishes_first)
    capsys.readouterr()
    assert main(["map", "build", str(pristine["refs"]), "--out", str(m), "--checkpoint", str(pristine["root"] / "tiny.pth"),
                 "--resize", "64x48"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"map {m}: another build made it while this one ran" in err[0], err
    assert digest(m) == digest(pristine["map"])  # the first build's map, untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map"]  # this build's folder is gone


def test_a_killed_builds_folder_is_removed_by_the_next_build(pristine, tmp_path: Path) -> None:
    """SIGKILL skips a build's cleanup: its hidden folder (the size of the map) stayed beside it.
    The next build of the map removes it; the folder of a build still running (its lock held) stays."""
    from mrnetvlad.maps.build import BUILDING

    killed, running, named = (tmp_path / f".map.build-{s}" for s in ("killed01", "running1", "backup01"))
    for folder in (killed, running):
        shutil.copytree(pristine["map"], folder)  # what a build killed just before its rename leaves
        (folder / BUILDING).touch()
    shutil.copytree(pristine["map"], named)  # a map its user named like a build's folder: never removed
    with file_lock(running):
        assert main(["map", "build", str(pristine["refs"]), "--out", str(tmp_path / "map"), "--checkpoint",
                     str(pristine["root"] / "tiny.pth"), "--resize", "64x48"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [".map.build-backup01", ".map.build-running1", "map"]
    assert main(["map", "verify", str(tmp_path / "map")]) == 0


def test_merging_maps_of_one_checkpoint_at_two_sizes_says_why(pristine, tmp_path: Path, capsys, caplog) -> None:
    """`map build --checkpoint` describes at --resize (640x480 unless given), not at the size the
    checkpoint was made at: said when they differ, and a merge refused for it names the setting."""
    import logging

    caplog.set_level(logging.INFO, logger="mrnetvlad")
    ckpt = pristine["root"] / "tiny.pth"
    assert main(["map", "build", str(pristine["refs"]), "--out", str(tmp_path / "big"), "--checkpoint", str(ckpt),
                 "--resize", "96x72"]) == 0
    assert f"checkpoint {ckpt}: made at 64x48; describing at 96x72 (--resize; give --resize 64x48" in caplog.text
    capsys.readouterr()
    assert main(["map", "merge", str(pristine["map"]), str(tmp_path / "big"), "--out", str(tmp_path / "m")]) == 2
    assert "(their models differ in resize): made by different models" in capsys.readouterr().err
