"""One writer at a time across processes: an exclusive, non-blocking ``fcntl.flock`` on a file.

Used by maps (``MAP/lock``) and by ``extract`` (``OUT.parts/lock``). A second writer is refused
at once with a message naming the holder's process id (the holder writes it into the lock file);
the kernel releases the lock when its holder exits, killed or not, so no stale lock outlives a
crash.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

from mrnetvlad.errors import Conflict, NotPermitted


@contextlib.contextmanager
def writer_lock(path: str | Path, what: str, busy: Callable[[str], str]) -> Iterator[None]:
    """Hold the lock on ``path`` (created if missing, mode ``0o666`` less the umask).

    Raises:
        Conflict: ``busy(pid)`` when another holder, in any process, has it (``pid`` its
            process id as it wrote it, ``?`` when unreadable).
        NotPermitted: naming ``what`` when this user may not write there (a map or folder of
            another user, read-only storage).
    """
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as err:
        raise NotPermitted(f"{what}: this user cannot change it ({err.strerror}: {path})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            if err.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
            raise Conflict(busy(holder or "?")) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        try:
            yield
        finally:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


@contextlib.contextmanager
def parts_folder_lock(parts: Path, pattern: str, what: str, busy: Callable[[str], str]) -> Iterator[None]:
    """Hold the lock of a folder of resumable parts (``PARTS/lock``; the folder is made here).

    On the way out the folder is removed when it holds no part (files matching ``pattern``: the
    run was refused or failed before its first), and kept with its parts for the re-run otherwise.
    """
    made = missing_folders(parts)
    parts.mkdir(parents=True, exist_ok=True)
    with writer_lock(parts / "lock", what, busy):
        try:
            yield
        finally:
            if parts.is_dir() and not any(parts.glob(pattern)):
                shutil.rmtree(parts, ignore_errors=True)
                remove_empty(made[1:])  # the output's own folders, made for the parts (`--out new/f.h5`)


def missing_folders(folder: Path) -> list[Path]:
    """``folder`` and those of its parents that do not exist yet, deepest first (what a
    ``mkdir(parents=True)`` makes, for :func:`remove_empty` to take back)."""
    return [d for d in (folder, *folder.parents) if not d.exists()]


def remove_empty(folders: list[Path]) -> None:
    """Remove ``folders`` (deepest first) where they are empty: a refused run leaves no empty folder."""
    for folder in folders:
        with contextlib.suppress(OSError):
            folder.rmdir()
