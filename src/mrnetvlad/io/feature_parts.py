"""Writing h5 feature files (:mod:`mrnetvlad.io.features`): kill-safe, in parts, one at a time.

Each batch is first saved as its own part file (``OUT.parts/``, atomic rename), and the h5 file
is assembled from the parts into a temporary file that replaces ``OUT`` at the end. Killing the
process at any moment loses at most the batch in flight; a re-run recomputes exactly the missing
batches (batch boundaries are fixed by the sorted image list, so results are byte-identical to an
uninterrupted run). One ``extract`` writes a file at a time (:func:`extraction_lock`): a second
one is refused at once rather than racing the first.

Every descriptor records the size and modification time of the image file it was made from
(group attributes :data:`STAMP_ATTRS`): a re-run describes again the images that changed since,
instead of keeping their old descriptors as done, and drops those no longer in the folder.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path

import h5py
import numpy as np

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import atomic_path, write_target
from mrnetvlad.io.features import (
    CONFIG_ATTR,
    DATASET,
    FINGERPRINT_ATTR,
    as_recorded,
    each_descriptor,
)
from mrnetvlad.io.locks import parts_folder_lock

#: Per-image attributes: the image file's size (bytes) and modification time (ns) when described.
STAMP_ATTRS = ("source_size", "source_mtime_ns")

Stamp = tuple[int, int]


def stamp(path: Path) -> Stamp:
    """What says an image file changed: its size and modification time."""
    st = os.stat(path)
    return int(st.st_size), int(st.st_mtime_ns)


def read_stamps(path: Path) -> dict[str, Stamp | None]:
    """Each descriptor's name in ``path`` and the stamp of the image it was made from (None:
    written before stamps were recorded)."""
    def read(dataset) -> Stamp | None:
        attrs = dataset.parent.attrs
        return tuple(int(attrs[a]) for a in STAMP_ATTRS) if all(a in attrs for a in STAMP_ATTRS) else None

    return each_descriptor(path, read)


def resized_since(path: Path, images: Iterable[tuple[str, Path]],
                  size_of: Callable[[Path], int | None]) -> list[tuple[str, Path, int, int]]:
    """``(name, image, size then, size now)`` of each image whose size differs from the one its
    descriptor in feature file ``path`` was made from (``size_of`` None: not compared; a
    descriptor of before stamps were recorded neither). Sizes only: a copy of the same files
    (new modification times) is no change."""
    stamps = read_stamps(path)
    out = []
    for name, image in images:
        made = stamps.get(name)
        now = None if made is None else size_of(image)
        if now is not None and now != made[0]:
            out.append((name, image, made[0], now))
    return out


def parts_dir(out: str | Path) -> Path:
    """``OUT.parts/``: where an extraction to ``out`` keeps its finished batches until assembly,
    beside the file ``out`` names (through a symlink: two extracts to one file, one by a link,
    took two locks, and the second's assembly replaced the first's descriptors)."""
    target = write_target(Path(out), "feature file")
    return target.with_name(target.name + ".parts")


@contextlib.contextmanager
def extraction_lock(out: str | Path) -> Iterator[None]:
    """Be the one ``extract`` writing ``out``: the lock file lives in ``OUT.parts/``.

    Two extractions to one file raced: the first's assembly removed the parts the second was
    reading and writing. Now the second is refused at once, naming the first's process; parts
    are kept for the re-run (:func:`~mrnetvlad.io.locks.parts_folder_lock`).
    """
    def busy(pid: str) -> str:
        return f"feature file {out}: another extract (process {pid}) is writing it; wait for it to end, or write to another --out"

    with parts_folder_lock(parts_dir(out), "batch_*.npz", f"feature file {out}", busy):
        yield


class PartWriter:
    """Per-batch part files beside the output, assembled into the h5 file at the end."""

    def __init__(self, out: Path, config: dict, fingerprint: str | None = None) -> None:
        self.out = Path(out)
        self.fingerprint = fingerprint
        self.dir = parts_dir(self.out)
        self.config = config
        self.dir.mkdir(parents=True, exist_ok=True)
        cfg_file = self.dir / "config.json"
        if cfg_file.is_file():
            old = json.loads(cfg_file.read_text())
            now = as_recorded(old, config)  # parts of an extraction interrupted before an upgrade resume
            if old != now:
                diff = sorted(k for k in set(old) | set(now) if old.get(k) != now.get(k))
                raise MRNetVLADError(
                    f"{self.dir}: holds an interrupted extraction with another configuration (differs in "
                    f"{', '.join(diff)}); delete it or use the same settings"
                )
        else:
            with atomic_path(cfg_file) as tmp:
                tmp.write_text(json.dumps(config, sort_keys=True))

    def part_path(self, batch_index: int) -> Path:
        return self.dir / f"batch_{batch_index:07d}.npz"

    def done(self, batch_index: int, names: Sequence[str] | None = None,
             stamps: Sequence[Stamp] | None = None) -> bool:
        """Whether batch ``batch_index`` has its part file, holding exactly ``names`` if given
        (when the image list changed between runs, batch boundaries shift and old parts are
        redone) made from images of these ``stamps`` if given (an image changed since)."""
        part = self.part_path(batch_index)
        if not part.is_file():
            return False
        if names is None:
            return True
        try:
            with np.load(part, allow_pickle=False) as data:
                if data["names"].tolist() != list(names):
                    return False
                return stamps is None or "stamps" not in data or data["stamps"].tolist() == [list(s) for s in stamps]
        except (OSError, ValueError, KeyError):
            return False

    def write(self, batch_index: int, names: Sequence[str], descriptors: np.ndarray,
              stamps: Sequence[Stamp] | None = None) -> None:
        arrays = {"names": np.array(list(names), dtype=str), "descriptors": descriptors}
        if stamps is not None:
            arrays["stamps"] = np.array(stamps, dtype=np.int64).reshape(len(names), len(STAMP_ATTRS))
        with atomic_path(self.part_path(batch_index), ".npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)

    def finalise(self, num_batches: int, drop: set[str] | frozenset[str] = frozenset()) -> int:
        """Write every part into ``out`` (appending to an existing file, whose descriptors named
        in ``drop`` are removed first), atomically; returns how many descriptors were written."""
        written = 0
        if not drop and self._up_to_date(num_batches):  # a re-run with nothing new: the file is left as it is
            shutil.rmtree(self.dir, ignore_errors=True)  # (a copy grew it by 4 KiB and replaced it each time)
            return 0
        with atomic_path(self.out, ".h5.tmp") as tmp:
            if self.out.is_file() and drop:
                copy_without(self.out, tmp, drop)
            elif self.out.is_file():
                shutil.copyfile(self.out, tmp)
            with h5py.File(tmp, "a") as fh:
                fh.attrs[CONFIG_ATTR] = self._config_text()
                if self.fingerprint is not None:
                    fh.attrs[FINGERPRINT_ATTR] = self.fingerprint
                for b in range(num_batches):
                    part = self.part_path(b)
                    if not part.is_file():
                        continue
                    with np.load(part, allow_pickle=False) as data:
                        stamps = data["stamps"] if "stamps" in data else None
                        for i, (name, desc) in enumerate(zip(data["names"].tolist(), data["descriptors"])):
                            if f"{name}/{DATASET}" in fh:
                                continue
                            group = fh.create_group(name) if name not in fh else fh[name]
                            group.create_dataset(DATASET, data=desc)
                            if stamps is not None:
                                for attr, value in zip(STAMP_ATTRS, stamps[i].tolist()):
                                    group.attrs[attr] = value
                            written += 1
        shutil.rmtree(self.dir, ignore_errors=True)
        return written

    def _config_text(self) -> str:
        return json.dumps(self.config, sort_keys=True)  # as the file's attribute holds it

    def _up_to_date(self, num_batches: int) -> bool:
        """Whether ``out`` exists with this run's configuration and fingerprint and no part is to add."""
        if not self.out.is_file() or any(self.part_path(b).is_file() for b in range(num_batches)):
            return False
        try:
            with h5py.File(self.out, "r") as fh:
                return (fh.attrs.get(CONFIG_ATTR) == self._config_text()
                        and (self.fingerprint is None or fh.attrs.get(FINGERPRINT_ATTR) == self.fingerprint))
        except OSError:
            return False


def copy_without(src: Path, dst: Path, drop: set[str] | frozenset[str]) -> None:
    """Copy the feature file ``src`` to a new ``dst`` without the descriptors named in ``drop``.

    HDF5 never gives back the space of a deleted group, so deleting in a copy left the file as
    large as before on every re-run that dropped images; copying what is kept compacts it."""
    with h5py.File(src, "r") as fin, h5py.File(dst, "w") as fout:
        fout.attrs.update(fin.attrs)

        def keep(path: str, obj) -> None:
            if isinstance(obj, h5py.Group) and DATASET in obj and path not in drop:
                parent, _, leaf = path.rpartition("/")
                fin.copy(obj, fout.require_group(parent) if parent else fout, name=leaf)

        fin.visititems(keep)
