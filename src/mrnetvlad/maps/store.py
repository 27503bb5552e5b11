"""The files of a map directory and their low-level reading and writing.

Layout (``docs/maps.md``)::

    MAP/manifest.json        format, version, model fingerprint, variant, dim, dtype, index settings
    MAP/model.pth            the map's model (a mrnetvlad checkpoint: weights, vocabulary, PCA, config)
    MAP/meta.sqlite          images (row, name, metadata) and state (count, generation, files, threshold);
                             a rollback journal, so that users who cannot write the map can read it
    MAP/descriptors.G.f16    descriptors, row-major, float16 (or .f32), memory-mapped
    MAP/index.G.faiss        the trained faiss index (compressed indices only; an exact map has none)
    MAP/lock                 the writers' lock (fcntl.flock, :mod:`mrnetvlad.maps.locks`)

The SQLite transaction that writes ``state`` is the commit point of every change: descriptors
are appended (or a new file written) and the new index file written *before* it, so a crash
leaves the previous state complete and the next writer drops the uncommitted tail.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import shutil
import sqlite3
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mrnetvlad.errors import MRNetVLADError, NotPermitted, Unavailable
from mrnetvlad.io import atomic_path, write_json
from mrnetvlad.io.modes import like_folder, open_for_update, remove_empty, settle
from mrnetvlad.maps.metadata import FIELDS

log = logging.getLogger(__name__)

FORMAT = "mrnetvlad-map"
VERSION = 1
MANIFEST = "manifest.json"
MODEL = "model.pth"
DATABASE = "meta.sqlite"
DTYPES = {"float16": (np.float16, "f16"), "float32": (np.float32, "f32")}


def read_manifest(root: Path) -> dict:
    """The manifest of map ``root``, its format and version checked."""
    path = Path(root) / MANIFEST
    if not Path(root).is_dir():
        raise MRNetVLADError(f"map {root}: no such directory")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MRNetVLADError(f"map {root}: has no {MANIFEST} (not a mrnetvlad map, or its build was interrupted)") from None
    except PermissionError:  # another user's private map: not "not readable JSON"
        raise MRNetVLADError(f"map {root}: this user cannot read it (Permission denied: {path})") from None
    except (OSError, ValueError) as err:
        raise MRNetVLADError(f"map {root}: {MANIFEST} is not readable JSON ({type(err).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise MRNetVLADError(f"map {root}: {MANIFEST} is not a mrnetvlad map manifest (no format '{FORMAT}')")
    if data.get("version") != VERSION:
        raise MRNetVLADError(
            f"map {root}: format version {data.get('version')!r} is not supported (this mrnetvlad reads version "
            f"{VERSION}); use the mrnetvlad that wrote it, or rebuild the map"
        )
    for key, kind in (("model_fingerprint", str), ("variant", str), ("dim", int), ("dtype", str), ("index", dict)):
        if not isinstance(data.get(key), kind):
            raise MRNetVLADError(f"map {root}: {MANIFEST} field {key!r} is missing or not a {kind.__name__}")
    if data["dtype"] not in DTYPES:
        raise MRNetVLADError(f"map {root}: {MANIFEST} dtype {data['dtype']!r}, expected one of {', '.join(DTYPES)}")
    return data


def write_manifest(root: Path, manifest: dict) -> None:
    """Write the manifest (atomically)."""
    write_json(Path(root) / MANIFEST, manifest)


# -- SQLite --------------------------------------------------------------------------------------
SCHEMA = (
    "CREATE TABLE IF NOT EXISTS images (row INTEGER PRIMARY KEY, name TEXT NOT NULL UNIQUE, "
    + ", ".join(f"{k} {t}" for k, t in FIELDS.items()) + ")",
    "CREATE TABLE IF NOT EXISTS state (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
)


def identity(root: Path) -> tuple[int, int, str]:
    """Which map ``root`` holds now: its database file's (device, inode) and a digest of its
    manifest (written once, by the build: its model, its creation time and build id). A map
    rebuilt, moved or copied to the same path, even over the old one's files, differs in one;
    commits, adds and removes keep both (SQLite writes in place)."""
    try:
        st = os.stat(Path(root) / DATABASE)
        manifest = (Path(root) / MANIFEST).read_bytes()
    except OSError as err:
        raise Unavailable(f"map {root}: has no {Path(err.filename or DATABASE).name}") from None
    return st.st_dev, st.st_ino, hashlib.sha256(manifest).hexdigest()


def connect(root: Path, create: bool = False) -> sqlite3.Connection:
    """A connection to the map's SQLite database (rollback journal, full sync: a commit survives
    a crash).

    Not WAL: a WAL database can be read only by a user who may create its ``-shm`` file in the
    map's folder, so a map built by a service account, or kept on read-only storage, could not be
    queried by anyone else ("attempt to write a readonly database"). A rollback-journal database
    needs only read access to be read. Maps made in WAL mode are converted by the first
    connection that may write them while nothing else has them open."""
    path = Path(root) / DATABASE
    if not create and not path.is_file():
        raise Unavailable(f"map {root}: has no {DATABASE}")
    try:
        con = sqlite3.connect(path, timeout=30, isolation_level=None)
        con.execute("PRAGMA synchronous=FULL")
        if create:
            for stmt in SCHEMA:
                con.execute(stmt)
            settle(path)  # SQLite makes its files 0644 less the umask: a group's map gets the map's mode
        elif con.execute("PRAGMA journal_mode").fetchone()[0] == "wal":
            _leave_wal(con, path)
    except sqlite3.DatabaseError as err:
        if _in_wal_mode(path) and not os.access(path.parent, os.W_OK):
            raise Unavailable(
                f"map {root}: {DATABASE} cannot be read by this user ({err}): it is in WAL mode (maps built by an earlier "
                f"mrnetvlad) and {root} is not writable here; have its owner run `mrnetvlad map verify {root}` once, "
                "which converts it") from None
        raise Unavailable(f"map {root}: {DATABASE} is not a readable SQLite database ({err})") from None
    return con


def _in_wal_mode(path: Path) -> bool:
    """Whether an SQLite file's header says WAL (file format versions 2 at offsets 18-19)."""
    try:
        with open(path, "rb") as fh:
            header = fh.read(20)
    except OSError:
        return False
    return len(header) == 20 and header[18] == 2 and header[19] == 2


def _leave_wal(con: sqlite3.Connection, path: Path) -> None:
    """Switch a WAL map database to the rollback journal where this user may (see :func:`connect`)."""
    if not (os.access(path, os.W_OK) and os.access(path.parent, os.W_OK)):
        return  # read as it is (its owner's next connection converts it)
    con.execute("PRAGMA busy_timeout=0")  # another process has it open: convert another time, do not wait
    try:
        con.execute("PRAGMA journal_mode=DELETE")
    except sqlite3.OperationalError:
        pass
    finally:
        con.execute("PRAGMA busy_timeout=30000")


def db_error(root: Path, err: sqlite3.Error) -> MRNetVLADError:
    """A one-line error for an SQLite failure on map ``root`` (the service answers 503)."""
    return Unavailable(f"map {root}: {DATABASE} is corrupt or not a map database ({type(err).__name__}: {err})")


def read_state(con: sqlite3.Connection) -> dict:
    """The state table as a dict of decoded JSON values."""
    return {k: json.loads(v) for k, v in con.execute("SELECT key, value FROM state")}


def read_committed(root: Path, key: str, default: object = None) -> object:
    """One decoded key of the committed state of map ``root`` (``default`` when it is unset),
    on a connection of its own; an unreadable database is one error line."""
    con = connect(root)
    try:
        row = con.execute("SELECT value FROM state WHERE key = ?", (key,)).fetchone()
    except sqlite3.DatabaseError as err:
        raise db_error(root, err) from None
    finally:
        con.close()
    return json.loads(row[0]) if row else default


def write_state(con: sqlite3.Connection, **values) -> None:
    """Set state keys (inside the caller's transaction)."""
    con.executemany("INSERT OR REPLACE INTO state (key, value) VALUES (?, ?)",
                    [(k, json.dumps(v)) for k, v in values.items()])


COLUMNS = ("row", "name", *FIELDS)


def read_rows(con: sqlite3.Connection, count: int) -> list[dict]:
    """The first ``count`` image rows, ordered by row."""
    cur = con.execute(f"SELECT {', '.join(COLUMNS)} FROM images WHERE row < ? ORDER BY row", (count,))
    return [dict(zip(COLUMNS, r)) for r in cur]


def read_snapshot(root: Path) -> tuple[dict, list[dict]]:
    """The committed state and the image rows of the map at ``root``, read in one transaction."""
    con = connect(root)
    try:
        con.execute("BEGIN")
        state = read_state(con)
        if not {"count", "generation", "descriptors"} <= set(state):
            raise MRNetVLADError(f"map {root}: {DATABASE} has no map state (count, generation)")
        rows = read_rows(con, int(state["count"]))
        con.execute("COMMIT")
    except sqlite3.DatabaseError as err:
        raise db_error(root, err) from None
    finally:
        con.close()
    count = int(state["count"])
    if [r["row"] for r in rows] != list(range(count)):
        raise MRNetVLADError(
            f"map {root}: {DATABASE} holds {len(rows)} image rows, but its state counts {count} "
            "(metadata count mismatch)"
        )
    return state, rows


def insert_rows(con: sqlite3.Connection, start: int, names: list[str], metadata: list[dict]) -> None:
    """Insert images ``start, start+1, ...`` (inside the caller's transaction)."""
    cols = ", ".join(COLUMNS)
    marks = ", ".join("?" * len(COLUMNS))
    con.executemany(f"INSERT INTO images ({cols}) VALUES ({marks})",
                    [(start + i, n, *(m.get(k) for k in FIELDS)) for i, (n, m) in enumerate(zip(names, metadata))])


def update_rows(con: sqlite3.Connection, records: dict[str, dict]) -> None:
    """Set the metadata fields each record of ``records`` (by image name) has, None clearing one,
    inside the caller's transaction (field names: :data:`FIELDS`, checked by the caller)."""
    by_fields: dict[tuple[str, ...], list[tuple]] = {}
    for name, record in records.items():
        keys = tuple(k for k in FIELDS if k in record)
        by_fields.setdefault(keys, []).append((*(record[k] for k in keys), name))
    for keys, rows in by_fields.items():
        if keys:
            con.executemany(f"UPDATE images SET {', '.join(f'{k} = ?' for k in keys)} WHERE name = ?", rows)


# -- descriptors and index -----------------------------------------------------------------------
def descriptor_file(dtype: str, generation: int) -> str:
    return f"descriptors.{generation}.{DTYPES[dtype][1]}"


def index_file(generation: int) -> str:
    return f"index.{generation}.faiss"


def open_descriptors(root: Path, name: str, dtype: str, dim: int, count: int) -> np.ndarray:
    """The first ``count`` descriptors, memory-mapped read-only."""
    path = Path(root) / name
    np_dtype = DTYPES[dtype][0]
    need = count * dim * np.dtype(np_dtype).itemsize
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise MRNetVLADError(f"map {root}: descriptor file {name} is missing") from None
    if size < need:
        raise MRNetVLADError(
            f"map {root}: {name} holds {size // (dim * np.dtype(np_dtype).itemsize)} descriptors, but the metadata "
            f"counts {count} (descriptor/metadata count mismatch)"
        )
    if count == 0:
        return np.zeros((0, dim), dtype=np_dtype)
    return np.memmap(path, dtype=np_dtype, mode="r", shape=(count, dim))


def append_descriptors(root: Path, name: str, dtype: str, dim: int, count: int, rows: np.ndarray) -> None:
    """Write ``rows`` after the first ``count`` descriptors (dropping any uncommitted tail), synced."""
    np_dtype = DTYPES[dtype][0]
    path = Path(root) / name
    keep = count * dim * np.dtype(np_dtype).itemsize
    try:
        fd = open_for_update(path)  # a new file gets the map's mode, not the umask's
    except PermissionError:
        raise NotPermitted(f"map {root}: this user cannot change it (Permission denied: {path})") from None
    with os.fdopen(fd, "r+b") as fh:
        fh.truncate(keep)
        fh.seek(keep)
        fh.write(np.ascontiguousarray(rows, dtype=np_dtype).tobytes())
        fh.flush()
        os.fsync(fh.fileno())


def write_index_file(root: Path, name: str, fidx) -> None:
    """Write a faiss index atomically (temporary file, synced, renamed)."""
    import faiss

    with atomic_path(Path(root) / name, ".faiss.tmp") as tmp:
        faiss.write_index(fidx, str(tmp))


#: Prefixes of the files a commit names (descriptors, index, patch segments); others are stale.
GENERATION_FILES = ("descriptors.", "index.", "patches.")


def committed_files(root: Path) -> set[str] | None:
    """The files the committed state names (call as the writer: nothing changes it meanwhile);
    None when the state cannot be read."""
    try:
        con = connect(root)
    except MRNetVLADError:
        return None
    try:
        state = read_state(con)
    except sqlite3.DatabaseError:
        return None
    finally:
        con.close()
    return {str(f) for f in [state.get("descriptors"), state.get("index"), *(state.get("patch_segments") or [])] if f}


#: Where the service keeps the images added through it (for thumbnails), by name.
UPLOADS = "uploads"


def keep_uploads(root: Path, images: Sequence[tuple[str, Path]]) -> None:
    """Copy ``(name, image file)`` into ``MAP/uploads/NAME`` (the service page's thumbnails), in
    the map's mode. A copy that fails costs the thumbnail only, and is logged."""
    with like_folder(root):
        for name, src in images:
            try:
                with atomic_path(Path(root) / UPLOADS / name) as out:
                    shutil.copyfile(src, out)
            except (OSError, MRNetVLADError) as err:
                log.warning("upload %s: kept in the map, but its thumbnail could not be saved (%s)", name, err)


def remove_uploads(root: Path, names: Sequence[str]) -> None:
    """Delete the kept uploads of images removed from the map, and the folders they leave empty
    (an upload left behind blocked a later name: 'st' after 'st/r.jpg' was removed)."""
    base = Path(root) / UPLOADS
    for name in names:
        path = base / name
        with contextlib.suppress(OSError):
            path.unlink()
        remove_empty([d for d in path.parents if d != base and d.is_relative_to(base)])


#: The name of a generation file (``descriptors.3.f16``, ``index.4.faiss``, ``patches.2.h5``):
#: only these are ever deleted as stale (``index.html`` beside them is the user's).
GENERATION_NAME = re.compile(r"(?:descriptors\.(\d+)\.(?:f16|f32)|index\.(\d+)\.faiss|patches\.(\d+)\.h5)")


def generation_of(name: str) -> int | None:
    """The generation in a generation file's name, None for any other name."""
    m = GENERATION_NAME.fullmatch(name)
    return None if m is None else int(next(g for g in m.groups() if g is not None))


def stale_files(root: Path, keep: set[str] = frozenset()) -> list[Path]:
    """Generation files (and their temporary files) that neither ``keep`` nor the committed state
    names (none when the state cannot be read)."""
    committed = committed_files(root)
    if committed is None:
        return []  # without the committed state nothing is known to be stale
    keep = set(keep) | committed
    temp = tuple("." + g for g in GENERATION_FILES)
    return sorted(p for p in Path(root).iterdir() if p.is_file() and (
        p.name.startswith(temp) or (generation_of(p.name) is not None and p.name not in keep)))


def remove_stale(root: Path, keep: set[str]) -> None:
    """Delete the :func:`stale_files` (the writer does, under its lock)."""
    for p in stale_files(root, keep):
        with contextlib.suppress(OSError):
            p.unlink()
