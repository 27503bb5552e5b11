"""A map that several users change keeps the map's file modes, whoever writes next.

Every file written into a map used to take the writing user's umask: in a group's setgid
folder, a map built under umask 002 lost the folder's set-group-id bit (its files then belonged
to the builder's own group, so nobody else in the group could add), SQLite made ``meta.sqlite``
0644 whatever the umask, and a member with umask 077 who added or removed images wrote
descriptor files the rest of the group could not read.
"""

from __future__ import annotations

import contextlib
import os
import stat
from pathlib import Path

import pytest

from mrnetvlad.cli.main import main
from tests.maps_fixtures import tiny_checkpoint, write_place_images


@contextlib.contextmanager
def umask(mask: int):
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def _modes(m: Path) -> dict[str, int]:
    return {p.name: stat.S_IMODE(p.stat().st_mode) for p in m.iterdir()}


@pytest.fixture()
def group_folder(tmp_path: Path):
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o2775)  # a group's folder: new entries take its group
    refs = write_place_images(tmp_path / "refs", 4, seed=31)
    more = write_place_images(tmp_path / "more", 2, seed=32, prefix="m")
    return shared, tiny_checkpoint(tmp_path / "tiny.pth", refs), tmp_path / "refs", more


def test_a_group_map_keeps_its_modes_under_another_umask(group_folder):
    shared, ckpt, refs, more = group_folder
    m = shared / "map"
    with umask(0o002):
        assert main(["map", "build", str(refs), "--out", str(m), "--checkpoint", str(ckpt), "--resize", "64x48"]) == 0
    assert stat.S_IMODE(m.stat().st_mode) == 0o2775  # the setgid bit kept: the group's files
    assert set(_modes(m).values()) == {0o664}, _modes(m)  # meta.sqlite too (SQLite made it 0644)
    (m / "lock").unlink()  # as after a copy that left it out: the next writer makes it
    with umask(0o077):  # another member, private by habit
        assert main(["map", "add", str(m), *map(str, more)]) == 0
        assert main(["map", "remove", str(m), "000.png"]) == 0  # a new descriptor file
        assert main(["map", "threshold", str(m), "--similarity", "0.5"]) == 0  # a new manifest
    files = _modes(m)
    assert set(files.values()) == {0o664}, files
    assert any(n.startswith("descriptors.") and not n.startswith("descriptors.0") for n in files), files
    assert main(["map", "verify", str(m)]) == 0


@pytest.mark.skipif(os.geteuid() != 0, reason="changing files' owner needs root")
def test_root_adding_to_a_users_map_leaves_that_user_owner(group_folder):
    shared, ckpt, refs, more = group_folder
    m = shared / "map"
    assert main(["map", "build", str(refs), "--out", str(m), "--checkpoint", str(ckpt), "--resize", "64x48"]) == 0
    for p in [m, *m.iterdir()]:
        os.chown(p, 65534, 65534)
    assert main(["map", "add", str(m), *map(str, more)]) == 0
    assert main(["map", "remove", str(m), "000.png"]) == 0
    owners = {p.name: (p.stat().st_uid, p.stat().st_gid) for p in m.iterdir()}
    assert set(owners.values()) == {(65534, 65534)}, owners  # else the user could not extend them
