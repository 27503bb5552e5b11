"""A map built by one user is read by another: queried, listed and verified, never changed.

The map database was in SQLite's WAL mode, which only a user who may create files in the map's
folder can read: a map built by a service account (or kept on read-only storage) failed every
query of anyone else with "attempt to write a readonly database". Tests run as root, whom file
modes do not stop, so the reading process drops to ``nobody`` once its modules are loaded;
run as another user, the map's files are made read-only instead.
"""

from __future__ import annotations

import json
import os
import sqlite3
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from mrnetvlad.cli.main import main
from mrnetvlad.maps import store
from tests.maps_fixtures import REPO, tiny_checkpoint, write_place_images

NOBODY = 65534

# Runs in a child: a first query loads every module while the process may still read them all,
# then the process becomes `nobody` (or the map is read-only) and does what a reader does.
READER = r"""
import contextlib, io, json, os, sys
from mrnetvlad.cli.main import main
m, q, drop = sys.argv[1], sys.argv[2], sys.argv[3] == "1"
for argv in (["map", "query", m, q, "--top-k", "1"], ["map", "info", m], ["map", "verify", m]):
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(argv) == 0
if drop:
    os.setgid(65534)
    os.setuid(65534)
said = {}
for name, argv in {"query": ["map", "query", m, q, "--top-k", "1"], "info": ["map", "info", m],
                   "verify": ["map", "verify", m], "add": ["map", "add", m, q, "--prefix", "n/"]}.items():
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()) as out:
        code = main(argv)
    said[name] = [code, out.getvalue(), err.getvalue()]
from pathlib import Path
from mrnetvlad.errors import NotPermitted
from mrnetvlad.maps.locks import file_lock
try:
    with file_lock(Path(m)):
        said["lock"] = "taken"
except NotPermitted as err:  # what the service answers 403 for
    said["lock"] = [type(err).__name__, err.status]
print("RESULT " + json.dumps(said))
"""


@pytest.fixture()
def shared_map():
    # under /tmp itself: pytest's own temporary folders are 0700, closed to any other user
    with tempfile.TemporaryDirectory(prefix="mrnetvlad-shared-") as tmp:
        root = Path(tmp)
        os.chmod(root, 0o755)
        refs = write_place_images(root / "refs", 5, seed=3)
        query = write_place_images(root / "q", 1, seed=4)[0]
        ckpt = tiny_checkpoint(root / "tiny.pth", refs)
        assert main(["map", "build", str(root / "refs"), "--out", str(root / "map"), "--checkpoint", str(ckpt),
                     "--resize", "64x48"]) == 0
        yield root / "map", query


def _journal_mode(m: Path) -> str:
    con = sqlite3.connect(m / store.DATABASE)
    try:
        return con.execute("PRAGMA journal_mode").fetchone()[0]
    finally:
        con.close()


def _read_only(path: Path) -> None:
    for p in [path, *path.rglob("*")]:
        p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))


def test_another_user_queries_a_map_and_cannot_change_it(shared_map):
    m, query = shared_map
    before = {p.name: p.read_bytes() for p in m.iterdir() if p.is_file() and p.name != store.MODEL}
    drop = os.geteuid() == 0
    if not drop:
        _read_only(m)
    env = {**os.environ, "MRNETVLAD_CACHE_DIR": "off", "PYTHONPATH": os.pathsep.join([str(REPO / "src"), str(REPO)])}
    proc = subprocess.run([sys.executable, "-c", READER, str(m), str(query), "1" if drop else "0"],
                          capture_output=True, text=True, env=env, timeout=300, cwd=m.parent)
    if not drop:
        for p in [m, *m.rglob("*")]:
            p.chmod(p.stat().st_mode | stat.S_IWUSR)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stderr[-3000:]
    said = json.loads(lines[0].removeprefix("RESULT "))
    for name in ("query", "info", "verify"):
        code, out, err = said[name]
        assert code == 0, f"{name}: {err}"
    best = said["query"][1].strip().split("\t")
    assert len(best) == 3 and best[2].split()[0].endswith(".png"), said["query"]  # name, accepted, its best match
    assert "5 images" in said["verify"][1]
    code, _, err = said["add"]
    assert code == 2 and f"map {m}: this user cannot change it" in err and "Traceback" not in err, err
    assert said["lock"] == ["NotPermitted", 403]
    assert {p.name: p.read_bytes() for p in m.iterdir() if p.is_file() and p.name != store.MODEL} == before


def test_a_wal_map_of_an_earlier_release_is_converted_by_its_owner(shared_map):
    m, query = shared_map
    assert _journal_mode(m) == "delete"  # built in the rollback journal
    con = sqlite3.connect(m / store.DATABASE)
    con.execute("PRAGMA journal_mode=WAL")  # what earlier releases wrote
    con.close()
    assert _journal_mode(m) == "wal"
    assert main(["map", "verify", str(m)]) == 0  # the owner's connection converts it
    assert _journal_mode(m) == "delete"
    assert not [p.name for p in m.iterdir() if p.name.endswith(("-wal", "-shm"))]
