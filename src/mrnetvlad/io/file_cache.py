"""Values computed from a file's content, remembered across processes until the file changes.

Hashing a checkpoint's 59 MB of VGG-16 for its model fingerprint costs 0.05-0.1 s in every
command that loads it (a tenth of a bf16 ``extract`` of 32 images). The digest is kept here,
keyed by the file's resolved path and identity: device, inode, size, and modification and
status-change times in nanoseconds. Any write to the file changes the last two, and the
status-change time cannot be set back by ``touch``, ``cp -p`` or ``os.utime`` (a stricter check
than Python's own ``.pyc`` one, which trusts size and mtime).

Stored in SQLite (``digests.sqlite3``) in ``$MRNETVLAD_CACHE_DIR``, else
``$XDG_CACHE_HOME/mrnetvlad``, else ``~/.cache/mrnetvlad``; ``MRNETVLAD_CACHE_DIR=off`` turns it
off. The cache only saves time: one that cannot be created, read or written is skipped without
a word, and a value is never used for a file whose identity differs from the one it was computed
for. Entries of files that no longer exist are dropped at each write.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import sqlite3
from pathlib import Path

ENV = "MRNETVLAD_CACHE_DIR"
FILE = "digests.sqlite3"
_SCHEMA = "CREATE TABLE IF NOT EXISTS digests (path TEXT, name TEXT, identity TEXT, value TEXT, PRIMARY KEY (path, name))"


def cache_dir() -> Path | None:
    """The cache folder, or None when ``MRNETVLAD_CACHE_DIR`` is ``off`` (or empty)."""
    env = os.environ.get(ENV)
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "none") else Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "mrnetvlad"


def file_identity(path: str | Path) -> str | None:
    """``dev:ino:size:mtime_ns:ctime_ns`` of ``path`` (None when it cannot be read)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return f"{st.st_dev}:{st.st_ino}:{st.st_size}:{st.st_mtime_ns}:{st.st_ctime_ns}"


def files_digest(paths) -> str:
    """A digest of files by real path and :func:`file_identity` (sizes, modification times): a
    cache keyed on it is not reused for other files of the same names, or files changed in place."""
    h = hashlib.sha256()
    for p in paths:
        h.update(f"{os.path.realpath(p)}\0{file_identity(p)}\n".encode("utf-8", "surrogateescape"))
    return h.hexdigest()[:16]


def _connect(create: bool) -> sqlite3.Connection | None:
    folder = cache_dir()
    if folder is None or (not create and not (folder / FILE).is_file()):
        return None
    if create:
        folder.mkdir(parents=True, exist_ok=True)
        # made here, 0666 less the umask: SQLite makes its files 0644 less it (0644 under umask 002,
        # a group's shared cache its members could not write); its journals copy this mode
        with contextlib.suppress(FileExistsError):
            os.close(os.open(folder / FILE, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    con = sqlite3.connect(folder / FILE, timeout=1.0)
    con.execute(_SCHEMA)
    return con


def lookup(path: str | Path, identity: str, name: str) -> str | None:
    """The value stored for ``name`` of the file at ``path`` when it had ``identity``."""
    try:
        con = _connect(create=False)
        if con is None:
            return None
        with contextlib.closing(con):
            row = con.execute("SELECT value FROM digests WHERE path = ? AND name = ? AND identity = ?",
                              (str(Path(path).resolve()), name, identity)).fetchone()
        return None if row is None else str(row[0])
    except (OSError, sqlite3.Error):
        return None


def store(path: str | Path, identity: str, name: str, value: str) -> None:
    """Remember ``value`` for ``name`` of the file at ``path`` with ``identity`` (replacing the
    value of an earlier version of that file)."""
    try:
        con = _connect(create=True)
        if con is None:
            return
        with contextlib.closing(con), con:
            con.execute("INSERT OR REPLACE INTO digests VALUES (?, ?, ?, ?)",
                        (str(Path(path).resolve()), name, identity, value))
            # forget files that are gone (temporary checkpoints), so the table stays small
            gone = [(p,) for (p,) in con.execute("SELECT DISTINCT path FROM digests") if not os.path.exists(p)]
            con.executemany("DELETE FROM digests WHERE path = ?", gone)
    except (OSError, sqlite3.Error):
        return
