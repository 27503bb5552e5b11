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
from mrnetvlad.io.modes import make_folders, open_for_update, remove_empty


def _try_lock(fd: int) -> bool:
    """Take the exclusive flock of ``fd`` without waiting; False when another holder has it."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        if err.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            raise
        return False
    return True


@contextlib.contextmanager
def writer_lock(path: str | Path, what: str, busy: Callable[[str], str]) -> Iterator[None]:
    """Hold the lock on ``path`` (created if missing, with the mode of :func:`mrnetvlad.io.modes.settle`:
    the umask's, or in a map being changed the map's, so that the group can still lock it).

    Raises:
        Conflict: ``busy(pid)`` when another holder, in any process, has it (``pid`` its
            process id as it wrote it, ``?`` when unreadable).
        NotPermitted: naming ``what`` when this user may not write there (a map or folder of
            another user, read-only storage).
    """
    try:
        fd = open_for_update(path)
    except OSError as err:
        raise NotPermitted(f"{what}: this user cannot change it ({err.strerror}: {path})") from None
    try:
        if not _try_lock(fd):
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
            raise Conflict(busy(holder or "?"))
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
def folder_lock(folder: Path, what: str, busy: Callable[[str], str], keep: Callable[[Path], bool],
                scratch: bool = False) -> Iterator[None]:
    """Hold ``FOLDER/lock`` (the folder made here) while a run writes into the folder.

    On the way out, a folder holding nothing ``keep`` wants (the run was refused or failed before
    writing) is taken back: a ``scratch`` folder whole (its temporary files too), an output folder
    only its lock; then the folders made for it, where empty. A refused run leaves no folder.
    """
    made = make_folders(folder)
    with writer_lock(folder / "lock", what, busy):
        try:
            yield
        finally:
            if folder.is_dir() and not keep(folder):
                if scratch:
                    shutil.rmtree(folder, ignore_errors=True)
                else:
                    with contextlib.suppress(OSError):
                        (folder / "lock").unlink()
                remove_empty(made)


def parts_folder_lock(parts: Path, pattern: str, what: str, busy: Callable[[str], str]) -> Iterator[None]:
    """The lock of a folder of resumable parts (``PARTS/lock``): removed on the way out when it
    holds no part (files matching ``pattern``), kept with its parts for the re-run otherwise."""
    return folder_lock(parts, what, busy, keep=lambda f: any(f.glob(pattern)), scratch=True)


@contextlib.contextmanager
def update_lock(path: str | Path, busy: str) -> Iterator[None]:
    """Hold the lock of an existing file that is read, changed and written back in place (a
    checkpoint ``fit-pca`` appends to): a flock on the file itself, so no lock file is left beside
    it. Taken on the file the path names now (one replaced while this waited is locked anew).

    Raises:
        Conflict: ``busy`` when another process holds it.
    """
    path = Path(path)
    while True:
        fd = os.open(path, os.O_RDONLY)
        try:
            locked = _try_lock(fd)
        except OSError:
            os.close(fd)
            raise
        if not locked:
            os.close(fd)
            raise Conflict(busy)
        held, now = os.fstat(fd), os.stat(path)
        if (held.st_dev, held.st_ino) == (now.st_dev, now.st_ino):
            break
        os.close(fd)  # the holder before us replaced it: lock the new file
    try:
        yield
    finally:
        os.close(fd)
