"""File input and output below every other layer.

Atomic output (here): write to a temporary file beside the target, then rename, so that a reader
(or a re-run after a crash) sees either the old file or the complete new one, never a
half-written one; temporary files are removed when the write fails. The renamed file gets the
mode a plain ``open()`` would give it (``0o666`` less the umask: 0644 under umask 022), not the
0600 of the temporary file; files written into a map take the map's mode (:mod:`mrnetvlad.io.modes`). Safe ``torch.load``
(:func:`load_torch_file`). Global-descriptor h5 feature files: :mod:`mrnetvlad.io.features`.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import socket
import stat
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io.modes import kept_mode, make_folders, remove_empty, settle


def check_writable_dir(path: Path, what: str = "output", folder: bool = False) -> None:
    """Fail early, with a clear message, if the file ``path`` (``folder``: the folder) cannot be
    created: a folder in the way of a file, or no write access.

    Creates nothing: the folder's nearest existing ancestor is probed, and the missing folders
    are made when the first file is written (:func:`atomic_path`), so a run refused after this
    check leaves no empty output folder behind."""
    path = Path(path)
    if not folder and path.is_dir():  # else the work is done, then the final rename fails
        raise MRNetVLADError(f"{what} {path}: is a folder; give a file name (e.g. {path / 'NAME'})")
    if not folder:
        path = write_target(path, what)
    existing = path if folder else path.parent
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    try:
        if not existing.is_dir():
            raise NotADirectoryError
        fd, probe = tempfile.mkstemp(dir=existing, prefix=".mrnetvlad-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        reason = "a file is in the way of the folder" if isinstance(err, (FileExistsError, NotADirectoryError)) else err.strerror
        raise MRNetVLADError(f"{what} {path}: cannot write in {existing} ({reason})") from None


_SPECIAL = {stat.S_IFIFO: "a FIFO", stat.S_IFCHR: "a character device", stat.S_IFBLK: "a block device",
            stat.S_IFSOCK: "a socket"}


def write_target(path: Path, what: str = "output") -> Path:
    """The file a write to ``path`` replaces: the file a symlink points to (the link stays, as
    ``open()`` would keep it), refusing a FIFO, a device or a socket (renaming over one replaced
    it: ``--out /dev/stdout`` as root replaced the machine's ``/dev/stdout`` link)."""
    path = Path(path)
    try:
        kind = _SPECIAL.get(stat.S_IFMT(os.stat(path).st_mode))
    except OSError:  # not there (yet), or a dangling link: its target is made
        kind = None
    if kind:
        raise MRNetVLADError(f"{what} {path}: is {kind}, not a regular file; give a file name (atomic writes "
                             "replace the file they write)")
    if path.is_dir():  # the rename failed after the work, with a traceback
        raise MRNetVLADError(f"{what} {path}: is a folder, expected a file name")
    return Path(os.path.realpath(path)) if path.is_symlink() else path


def check_not_input(path: Path, inputs, what: str = "output", folders: Iterator[Path] | tuple = ()) -> None:
    """Refuse an output that is one of the files the command reads (``recall R.json --json
    R.json`` replaced the run's own results with its scores; the run was gone) or lies inside
    one of ``folders`` (a map's: ``map query --pairs MAP/model.pth`` destroyed the map)."""
    target = write_target(Path(path), what)
    real = Path(os.path.realpath(target))
    for src in inputs:  # the same path (through links to it): a hard link is another name, which the rename keeps apart
        if src is not None and Path(os.path.realpath(src)) == real:
            raise MRNetVLADError(f"{what} {path}: is {src}, which this command reads; give another file")
    for folder in folders:
        if Path(os.path.realpath(folder)) in real.parents:
            raise MRNetVLADError(f"{what} {path}: lies inside {folder}, whose files this command reads; write it elsewhere")


def check_distinct_outputs(outputs: dict[str, Path | None]) -> None:
    """Refuse two outputs of one command that are one file (``--json out.txt --pairs out.txt``:
    the second replaced the first, and both were reported written)."""
    seen: dict[str, str] = {}
    for flag, path in outputs.items():
        if path is None:
            continue
        real = os.path.realpath(write_target(Path(path), flag))
        if real in seen:
            raise MRNetVLADError(f"{flag} {path}: is also {seen[real]}; give each output its own file")
        seen[real] = flag


def _writer_tag() -> str:
    """Which host and PID namespace a temporary file's PID belongs to (a folder may be shared by
    hosts, or by containers of one host whose PIDs are numbered apart)."""
    try:
        ns = os.readlink("/proc/self/ns/pid")
    except OSError:
        ns = ""
    return hashlib.sha256(f"{socket.gethostname()}\0{ns}".encode()).hexdigest()[:6]


_TAG = _writer_tag()
STALE_UNTAGGED_SECONDS = 3600  # an earlier release's temporary file (no PID in its name) is stale after this


def _short_name(path: Path) -> str:
    # a name near NAME_MAX (255 bytes) gets a shorter one: `.NAME.XXXXXXXX.tmp` was too long
    return path.name if len(path.name.encode()) <= 200 else path.name.encode()[:200].decode(errors="ignore")


def temp_prefix(path: Path) -> str:
    """How :func:`atomic_path`'s temporary files for ``path`` begin: ``.NAME.TAG-PID.`` (8 random
    characters and the suffix follow), so that a later write tells a killed writer's from a
    running one's (:func:`remove_stale_temps`)."""
    return f".{_short_name(path)}.{_TAG}-{os.getpid()}."


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process
        return True
    return True


def remove_stale_temps(path: Path) -> None:
    """Remove the temporary files earlier writes of ``path`` left when killed (SIGKILL skips their
    cleanup: a killed export left its 59 MB graph beside the next): those of this host and PID
    namespace whose process is gone, and an earlier release's (no PID in the name) not written to
    for :data:`STALE_UNTAGGED_SECONDS`. Another host's or container's are left to it."""
    base = f".{_short_name(path)}."
    tagged = re.compile(re.escape(base) + r"(?P<tag>[0-9a-f]{6})-(?P<pid>\d+)\.[a-z0-9_]{8}")
    # an earlier release's: 8 random characters and a suffix (.tmp, .h5.tmp) only, not another output's name
    untagged = re.compile(re.escape(base) + r"[a-z0-9_]{8}(\.[a-z0-9]+){0,2}$")
    now = time.time()
    with contextlib.suppress(OSError):
        for entry in os.scandir(path.parent):
            if not entry.name.startswith(base) or not entry.is_file(follow_symlinks=False):
                continue
            found = tagged.match(entry.name)
            if found:
                stale = found["tag"] == _TAG and int(found["pid"]) != os.getpid() and not _alive(int(found["pid"]))
            else:
                stale = bool(untagged.match(entry.name)) and now - entry.stat().st_mtime > STALE_UNTAGGED_SECONDS
            if stale:
                with contextlib.suppress(OSError):
                    os.unlink(entry.path)


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str | None = None, exclusive: bool = False) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success it replaces ``path``.

    Whatever was written at the temporary path (by ``open``, h5py, ``np.savez``, ``torch.save``,
    matplotlib) gets mode ``0o666 & ~umask`` before the rename (inside
    :func:`mrnetvlad.io.modes.like_folder`: the folder's mode), as do the folders made for it;
    a failed write removes them again. ``exclusive``: never replace a file, for files that are
    written once (a vocabulary cache): the temporary file is hard-linked to ``path``, and
    ``FileExistsError`` is raised when another process made ``path`` in the meantime (where the
    file system has no hard links: replaced unless it exists). A file written again keeps its own
    mode (:func:`mrnetvlad.io.modes.kept_mode`, as ``open()`` keeps it)."""
    path = write_target(Path(path))
    mode = kept_mode(path)
    remove_stale_temps(path)
    try:
        made = make_folders(path.parent)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=temp_prefix(path), suffix=suffix or ".tmp")
        os.close(fd)
    except OSError as err:
        raise MRNetVLADError(f"output {path}: cannot write in {path.parent} ({err.strerror})") from None
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as fh:  # make the bytes durable before the rename
            os.fsync(fh.fileno())
        if mode is None:
            settle(tmp_path)  # mkstemp made it 0600
        else:
            os.chmod(tmp_path, mode)
        if exclusive:
            _publish_once(tmp_path, path)
        else:
            os.replace(tmp_path, path)
    except BaseException as err:
        full = _out_of_space(err, path.parent)  # asked before the unlink frees the space again
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        remove_empty(made)  # a failed write leaves no empty folder either
        if full:  # a traceback (torch.save's "unexpected pos 455232 vs 455120", np.savez's Errno 28)
            raise MRNetVLADError(f"output {path}: {full} in {path.parent}; it was not written (what was finished "
                                 "before it is kept: an extract resumes from its parts), free some space and run it "
                                 "again") from None
        raise


#: The errors of a write that ran out of room: the disk's space or the user's quota.
OUT_OF_SPACE = (errno.ENOSPC, errno.EDQUOT)


def _out_of_space(err: BaseException, folder: Path) -> str | None:
    """What a failed write ran into when it was the disk's space or the user's quota, else None."""
    if not isinstance(err, (OSError, RuntimeError)):
        return None
    if isinstance(err, OSError) and err.errno in OUT_OF_SPACE:
        return os.strerror(err.errno).lower()
    if "No space left on device" in str(err) or "Disk quota exceeded" in str(err):  # h5py's text, no errno
        return "no space left on device"
    with contextlib.suppress(OSError):  # a library's own writer (torch's zip) reports only its short write
        st = os.statvfs(folder)
        if st.f_bavail * st.f_frsize < 1 << 20:
            return "no space left on device"
    return None


def _publish_once(tmp: Path, path: Path) -> None:
    try:
        os.link(tmp, path)  # fails if path exists: no check-then-rename race
    except FileExistsError:
        raise
    except OSError:
        if path.exists():
            raise FileExistsError(errno.EEXIST, "file exists", str(path)) from None
        os.replace(tmp, path)
        return
    tmp.unlink()


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def json_text(data: Any) -> str:
    """``data`` as the JSON text :func:`write_json` writes (indent 2, keys in insertion order)."""
    return json.dumps(data, indent=2, default=_json_default) + "\n"


def write_json(path: str | Path, data: Any) -> Path:
    """Write JSON atomically (indent 2, keys in insertion order)."""
    return atomic_write_text(path, json_text(data))


TRUST_HINT = "a pickle of another project you trust converts with `mrnetvlad convert --trust-checkpoint`"


def load_torch_file(path: str | Path, what: str = "checkpoint", hint: str = TRUST_HINT) -> Any:
    """``torch.load(path, weights_only=True)`` on CPU: never runs code from the file.

    Raises:
        MRNetVLADError: naming the file, why it failed (truncated, corrupt, or needing pickle)
            and ``hint``.
    """
    import torch

    try:
        return torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as err:
        raise MRNetVLADError(
            f"{what} {path}: cannot be loaded safely ({type(err).__name__}: truncated, corrupt, or needs pickle; {hint})"
        ) from None


def _json_default(obj: Any):
    import numpy as np

    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
