"""The locks of a map: one writer across processes (a file lock), readers beside one writer in
a process (a read-write lock around the in-memory index)."""

from __future__ import annotations

import contextlib
import functools
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

from mrnetvlad.io.locks import writer_lock

LOCK = "lock"


def as_writer(method: Callable) -> Callable:
    """A :class:`~mrnetvlad.maps.map.Map` method run as the map's writer: as it is inside
    ``Map.writer()``, else taking the writer (and reloading) for the call (an add on a map opened
    before another process's add took neither and truncated that add's rows)."""
    @functools.wraps(method)
    def run(self, *args, **kwargs):
        if self._writer_thread == threading.get_ident():
            return method(self, *args, **kwargs)
        with self.writer():
            return method(self, *args, **kwargs)

    return run


class ReadWriteLock:
    """Many readers or one writer (queries share the index; a commit swaps it alone)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._readers = 0
        self._writing = False

    @contextlib.contextmanager
    def read(self) -> Iterator[None]:
        with self._cond:
            while self._writing:
                self._cond.wait()
            self._readers += 1
        try:
            yield
        finally:
            with self._cond:
                self._readers -= 1
                self._cond.notify_all()

    @contextlib.contextmanager
    def write(self) -> Iterator[None]:
        with self._cond:
            while self._writing or self._readers:
                self._cond.wait()
            self._writing = True
        try:
            yield
        finally:
            with self._cond:
                self._writing = False
                self._cond.notify_all()


def file_lock(root: Path) -> contextlib.AbstractContextManager[None]:
    """Hold the map's writer lock; another holder makes this fail at once ("map is locked")."""
    def busy(pid: str) -> str:
        return f"map {root} is locked: another writer (process {pid}) is changing it; try again when it is done"

    return writer_lock(Path(root) / LOCK, f"map {root}", busy)
