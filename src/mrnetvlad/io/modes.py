"""The permission bits (and, as root, the owner) of the files this package writes.

Outside a shared folder every output gets what a plain ``open()`` / ``mkdir()`` gives it: ``0o666``
(``0o777`` for folders) less the process umask. Inside :func:`like_folder` (a map being changed)
new files and folders get the *folder's* permission bits instead, so a map that several users
change stays readable (and writable) to everyone it was, whoever writes next: git's
``core.sharedRepository`` idea, with the folder's mode as the setting. Without it a user with
umask 077 adding to a group's map wrote files the group could not read, and a file another
member of the group then had to extend in place could not be opened.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import stat
import threading
from collections.abc import Iterator
from pathlib import Path

_UMASK_LOCK = threading.Lock()
#: (mode of the folder, its uid, its gid) while writing inside :func:`like_folder`
_FOLDER: contextvars.ContextVar[tuple[int, int, int] | None] = contextvars.ContextVar("mrnetvlad_folder", default=None)


def current_umask() -> int:
    """The process umask, read without changing it where the system says it (Linux
    ``/proc/self/status``); elsewhere set and restored at once under a lock."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:  # os.umask can only be read by setting it; threads of ours wait meanwhile
        mask = os.umask(0o077)
        os.umask(mask)
    return mask


@contextlib.contextmanager
def like_folder(folder: str | Path) -> Iterator[None]:
    """Within: files and folders written through :mod:`mrnetvlad.io` take ``folder``'s permission
    bits (files without its execute bits; folders with its set-group-id bit) rather than the
    umask's; as root also its owner and group (as SQLite does for its journal), so a root
    ``map add`` into a user's map leaves files that user can still extend."""
    st = os.stat(folder)
    token = _FOLDER.set((stat.S_IMODE(st.st_mode), st.st_uid, st.st_gid))
    try:
        yield
    finally:
        _FOLDER.reset(token)


def file_mode() -> int:
    """The mode a new file gets here (see the module docstring)."""
    folder = _FOLDER.get()
    return folder[0] & 0o666 if folder else 0o666 & ~current_umask()


def kept_mode(path: str | Path) -> int | None:
    """The permission bits a file written again at ``path`` keeps: its own, as ``open(path, "w")``
    keeps them (a 0600 file re-run under umask 022 became 0644); None for a new file, and inside
    :func:`like_folder`, where the folder's mode wins."""
    if _FOLDER.get() is not None:
        return None
    try:
        st = os.stat(path)
    except OSError:
        return None
    return stat.S_IMODE(st.st_mode) if stat.S_ISREG(st.st_mode) else None


def folder_mode(parent: str | Path | None = None) -> int:
    """The mode a new folder gets here; it keeps the set-group-id bit of ``parent`` (where new
    files take the folder's group: a group's shared folder), which an explicit ``chmod`` drops."""
    folder = _FOLDER.get()
    mode = folder[0] & (0o777 | stat.S_ISGID) if folder else 0o777 & ~current_umask()
    if parent is not None and os.stat(parent).st_mode & stat.S_ISGID:
        mode |= stat.S_ISGID
    return mode


def settle(path: str | Path, is_dir: bool = False) -> None:
    """Give a file (or folder) this package just made its mode, and as root inside
    :func:`like_folder` the folder's owner and group."""
    path = Path(path)
    os.chmod(path, folder_mode(path.parent) if is_dir else file_mode())
    folder = _FOLDER.get()
    if folder and os.geteuid() == 0:
        with contextlib.suppress(OSError):
            os.chown(path, folder[1], folder[2])


def open_for_update(path: str | Path) -> int:
    """A read-write descriptor of ``path``, the file made (with :func:`settle`'s mode) when it
    is missing; ``OSError`` as ``os.open`` raises it."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return os.open(path, os.O_RDWR)
    settle(path)
    return fd


def make_folders(folder: str | Path) -> list[Path]:
    """``mkdir -p`` whose new folders get :func:`folder_mode` (and, as root in a shared folder,
    its owner); returns the folders it made, deepest first (for :func:`remove_empty`)."""
    missing = missing_folders(Path(folder))
    for d in reversed(missing):
        with contextlib.suppress(FileExistsError):
            d.mkdir()
            settle(d, is_dir=True)
    return missing


def missing_folders(folder: Path) -> list[Path]:
    """``folder`` and those of its parents that do not exist yet, deepest first (what a
    ``mkdir(parents=True)`` makes, for :func:`remove_empty` to take back)."""
    return [d for d in (folder, *folder.parents) if not d.exists()]


def remove_empty(folders: list[Path]) -> None:
    """Remove ``folders`` (deepest first) where they are empty: a refused run leaves no empty folder."""
    for folder in folders:
        with contextlib.suppress(OSError):
            folder.rmdir()
