"""File input and output below every other layer.

Atomic output (here): write to a temporary file beside the target, then rename, so that a reader
(or a re-run after a crash) sees either the old file or the complete new one, never a
half-written one; temporary files are removed when the write fails. Safe ``torch.load``
(:func:`load_torch_file`). Global-descriptor h5 feature files: :mod:`mrnetvlad.io.features`.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mrnetvlad.errors import MRNetVLADError


def current_umask() -> int:
    """The process umask, read without changing it where the system allows (Linux)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    old = os.umask(0o022)  # elsewhere: read by setting it (briefly) and putting it back
    os.umask(old)
    return old


def check_writable_dir(path: Path, what: str = "output") -> None:
    """Fail early, with a clear message, if files cannot be created in ``path``'s folder."""
    folder = Path(path).parent if not Path(path).is_dir() else Path(path)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".mrnetvlad-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        reason = "a file is in the way of the folder" if isinstance(err, (FileExistsError, NotADirectoryError)) else err.strerror
        raise MRNetVLADError(f"{what} {path}: cannot write in {folder} ({reason})") from None


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success it replaces ``path``."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix or ".tmp")
        # mkstemp creates 0600 files; outputs get the mode the umask gives a new file (0644 under 022).
        os.chmod(fd, 0o666 & ~current_umask())
        os.close(fd)
    except OSError as err:
        raise MRNetVLADError(f"output {path}: cannot write in {path.parent} ({err.strerror})") from None
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as fh:  # make the bytes durable before the rename
            os.fsync(fh.fileno())
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        raise


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_json(path: str | Path, data: Any) -> Path:
    """Write JSON atomically (indent 2, keys in insertion order)."""
    return atomic_write_text(path, json.dumps(data, indent=2, default=_json_default) + "\n")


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
