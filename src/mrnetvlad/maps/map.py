"""A place map: describe images once with the map's own model, then query it and add to it.

:class:`Map` is one opened map directory (:mod:`mrnetvlad.maps.store` has the layout). It holds
the model (loaded once), the faiss index and the names and metadata in memory; a query takes a
consistent snapshot of them, so queries run concurrently with one writer. Writers (add, remove,
threshold) are one at a time: a thread lock inside the process and the map's file lock across
processes (a second writer gets "map is locked" at once).
"""

from __future__ import annotations

import contextlib
import sqlite3
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import mrnetvlad.maps.store as store
from mrnetvlad.describe import describe_paths
from mrnetvlad.errors import Conflict, MRNetVLADError, NotFound
from mrnetvlad.io.modes import like_folder
from mrnetvlad.maps.index import add_rows, index_is_due, load_index
from mrnetvlad.maps.locks import ReadWriteLock, as_writer, file_lock
from mrnetvlad.maps.metadata import check_name, check_records, check_threshold, public_fields
from mrnetvlad.maps.model import load_map_model
from mrnetvlad.models.precision import say_mixed_precision
from mrnetvlad.retrieval.search import normalize_chunk, search_index

#: ``hook(map, keep, generation) -> state keys``, run by :meth:`Map.rewrite` before its commit:
#: stores kept beside the descriptors (a map's patches) write their new files there and name
#: them in the state the commit writes.
REWRITE_HOOKS: list[Callable[[Map, list[int], int], dict]] = []


@dataclass
class Snapshot:
    """One committed state of the map, as the readers see it."""

    generation: int
    count: int
    rows: list[dict]
    index: object  # faiss.Index holding exactly ``count`` vectors
    descriptors: str  # file name
    index_file: str | None
    threshold: float | None
    index_count: int  # the leading rows the index file holds (the rest were added since: maps.index)


class Map:
    """An opened map directory. Use :func:`open_map` (or :func:`mrnetvlad.maps.build.create_map`)."""

    def __init__(self, root: Path, manifest: dict, model, device: str = "cpu") -> None:
        self.root = Path(root)
        self.manifest = manifest
        self.model = model
        self.device = device
        self._rw = ReadWriteLock()
        self._writer_mutex = threading.Lock()
        self._writer_thread: int | None = None  # the thread inside writer()
        self._identity = store.identity(self.root)
        self._snap = self._load_snapshot()

    # -- what the map is ---------------------------------------------------------------------
    @property
    def fingerprint(self) -> str:
        return self.manifest["model_fingerprint"]

    @property
    def variant(self) -> str:
        return self.manifest["variant"]

    @property
    def dim(self) -> int:
        return int(self.manifest["dim"])

    @property
    def is_exact(self) -> bool:
        return self.manifest["index"].get("factory") == "Flat"

    @property
    def count(self) -> int:
        return self._snap.count

    @property
    def threshold(self) -> float | None:
        return self._snap.threshold

    @property
    def generation(self) -> int:
        return self._snap.generation

    @property
    def image_root(self) -> Path | None:
        root = self.manifest.get("image_root")
        return Path(root) if root else None

    def names(self) -> list[str]:
        """Every image name, in row order."""
        return [r["name"] for r in self._snap.rows]

    def rows(self) -> list[dict]:
        """Every image row (``row``, ``name`` and the metadata columns)."""
        return list(self._snap.rows)

    def snapshot_descriptor_file(self) -> str:
        """The descriptor file the committed state names."""
        return self._snap.descriptors

    def snapshot_index_file(self) -> str | None:
        """The index file the committed state names (None for an exact map)."""
        return self._snap.index_file

    def snapshot_index_rows(self) -> int:
        """The leading rows the index file holds (the rest were added since: :mod:`mrnetvlad.maps.index`)."""
        return self._snap.index_count

    def search_index(self) -> object:
        """The loaded faiss index of the committed state (read it, do not change it)."""
        return self._snap.index

    def descriptors(self) -> np.ndarray:
        """The stored descriptors (count, dim), memory-mapped."""
        snap = self._snap
        return store.open_descriptors(self.root, snap.descriptors, self.manifest["dtype"], self.dim, snap.count)

    # -- loading -----------------------------------------------------------------------------
    def _load_snapshot(self, state_rows: tuple[dict, list[dict]] | None = None) -> Snapshot:
        state, rows = state_rows or store.read_snapshot(self.root)
        count = int(state["count"])
        desc = store.open_descriptors(self.root, state["descriptors"], self.manifest["dtype"], self.dim, count)
        fidx, covered = load_index(self.root, self.manifest["index"], self.dim, state, desc)
        return Snapshot(int(state["generation"]), count, rows, fidx, state["descriptors"], state.get("index"),
                        state.get("threshold"), covered)

    def refresh(self) -> bool:
        """Reload when another process committed a change; returns whether it did. A map replaced
        at this path (rebuilt, copied over) is another model's: refused, never searched or added to."""
        if store.identity(self.root) != self._identity:
            raise store.Unavailable(f"map {self.root}: was replaced since it was opened (built or copied anew at this "
                                    "path, maybe by another model); open it again (restart `mrnetvlad serve`)")
        con = store.connect(self.root)
        try:
            row = con.execute("SELECT value FROM state WHERE key = 'generation'").fetchone()
        except sqlite3.DatabaseError as err:
            raise store.db_error(self.root, err) from None
        finally:
            con.close()
        if row is None or int(row[0]) == self._snap.generation:
            return False
        state, rows = store.read_snapshot(self.root)
        gen, count = int(state["generation"]), int(state["count"])
        with self._rw.write():  # decided under the lock: an add of this process may have committed meanwhile
            old = self._snap
            if gen <= old.generation:
                return False  # this process's own commit is already loaded
            if state["descriptors"] == old.descriptors and state.get("index") == old.index_file and count >= old.count:
                # only appended to (or a new threshold): the new rows join the loaded index, which is
                # not read again (a compressed map's file is the size of the map)
                desc = store.open_descriptors(self.root, old.descriptors, self.manifest["dtype"], self.dim, count)
                add_rows(old.index, desc, old.count, count)
                self._snap = Snapshot(gen, count, rows, old.index, old.descriptors, old.index_file,
                                      state.get("threshold"), int(state.get("index_count", count)))
                return True
        snap = self._load_snapshot((state, rows))
        with self._rw.write():
            if gen > self._snap.generation:
                self._snap = snap
        return True

    # -- describing and searching ------------------------------------------------------------
    def describe(self, paths: Sequence[str | Path], batch_size: int = 8) -> np.ndarray:
        """Descriptors of image files with the map's own model: (N, dim) float32."""
        return describe_paths(self.model, paths, (self.variant,), batch_size, progress=False)[self.variant]

    def search(self, descriptors: np.ndarray, k: int) -> list[list[tuple[int, float]]]:
        """Each query's top-``k`` map rows with their cosine similarity, best first."""
        descriptors = np.asarray(descriptors)
        if descriptors.ndim != 2 or descriptors.shape[1] != self.dim:
            raise MRNetVLADError(f"query descriptors: expected shape (N, {self.dim}), got {tuple(descriptors.shape)}")
        with self._rw.read():
            snap = self._snap
            if snap.count == 0:
                raise Conflict(f"map {self.root}: holds no images to match (add some first)")
            sims, idx = search_index(snap.index, descriptors, k)
        return [[(int(i), float(s)) for i, s in zip(ri, rs) if i >= 0] for ri, rs in zip(idx, sims)]

    def match(self, descriptors: np.ndarray, names: Sequence[str], k: int) -> list[dict]:
        """Query results ``{"name", "matches": [{"name", "similarity", <metadata>}], "accepted"}``.

        ``accepted`` is whether the best similarity, as reported (6 decimals), reaches the map's
        threshold (None when the map has no threshold): a client reading the JSON gets the same answer.
        """
        if isinstance(names, (str, bytes)) or len(names) != len(descriptors):  # zip dropped the extra queries
            raise MRNetVLADError(f"match: {len(descriptors)} query descriptors, expected a list of as many names")
        with self._rw.read():
            snap = self._snap
            found = self.search(descriptors, k)
        out = []
        for name, hits in zip(names, found):
            matches = [{"name": snap.rows[i]["name"], "similarity": round(s, 6), **public_fields(snap.rows[i])}
                       for i, s in hits]
            best = matches[0]["similarity"] if matches else None
            accepted = None if snap.threshold is None else bool(best is not None and best >= snap.threshold)
            out.append({"name": name, "matches": matches, "accepted": accepted})
        return out

    def document(self, results: list[dict], top_k: int) -> dict:
        """The JSON document of ``map query`` and of the service's ``/query`` around ``results``."""
        return {"map": str(self.root), "model_fingerprint": self.fingerprint, "variant": self.variant,
                "threshold": self.threshold, "top_k": int(top_k), "queries": results}

    # -- writing -----------------------------------------------------------------------------
    @contextlib.contextmanager
    def writer(self) -> Iterator[None]:
        """Be the map's one writer: the process's thread lock, then the file lock (:func:`~mrnetvlad.maps.locks.as_writer`)."""
        with self._writer_mutex, contextlib.ExitStack() as held:
            store.identity(self.root)  # a map moved away: 503 "has no meta.sqlite", not like_folder's traceback
            held.enter_context(like_folder(self.root))
            held.enter_context(file_lock(self.root))  # a lock file made now: the map's mode
            self.refresh()
            self._writer_thread = threading.get_ident()
            held.callback(setattr, self, "_writer_thread", None)
            yield

    def check_new_names(self, names: Sequence[str]) -> list[str]:
        """``names`` checked: safe, distinct, and not in the map yet."""
        if isinstance(names, (str, bytes)):  # 'abc' was three images a, b and c
            raise MRNetVLADError(f"names: expected a list of image names, got the string {names!r}")
        names = [check_name(n) for n in names]
        seen: set[str] = set()
        for n in names:
            if n in seen:
                raise Conflict(f"name {n!r}: given twice (names must be unique in a map)")
            seen.add(n)
        have = {r["name"] for r in self._snap.rows}
        dup = [n for n in names if n in have]
        if dup:
            raise Conflict(f"name {dup[0]!r}: already in map {self.root} ({len(dup)} name(s) already there; "
                           "map add --prefix NAME/ keeps new names apart)")
        return names

    @as_writer
    def add(self, names: Sequence[str], descriptors: np.ndarray, metadata: Sequence[dict] | None = None,
            state: dict | None = None) -> int:
        """Append described images as the map's writer; returns how many were added. ``state``: more
        state keys committed with them (a map with patches: :func:`mrnetvlad.maps.patches.add_with_patches`)."""
        if self.manifest.get("patches") and "patch_segments" not in (state or {}):
            raise MRNetVLADError(f"map {self.root}: stores patches, so images are added with theirs: `mrnetvlad map add`"
                                 " (mrnetvlad.pipelines.maps.add)")
        names = self.check_new_names(names)
        metadata = check_records(metadata, len(names))
        descriptors = np.asarray(descriptors)
        if descriptors.shape != (len(names), self.dim):
            raise MRNetVLADError(f"add: {len(names)} names and descriptors of shape {tuple(descriptors.shape)} "
                                 f"(expected ({len(names)}, {self.dim}))")
        if not names:
            return 0
        snap, dtype = self._snap, self.manifest["dtype"]
        stored = np.ascontiguousarray(descriptors, dtype=store.DTYPES[dtype][0])
        vectors = normalize_chunk(stored, "new descriptors")
        store.append_descriptors(self.root, snap.descriptors, dtype, self.dim, snap.count, stored)
        gen, count = snap.generation + 1, snap.count + len(names)
        # a compressed map's index file is rewritten only now and then (maps.index): the rows
        # after its index_count come from the descriptors committed here
        index_name = store.index_file(gen) if not self.is_exact and index_is_due(count, snap.index_count) else None
        index_count = count if self.is_exact or index_name else snap.index_count
        try:
            with self._rw.write():
                snap.index.add(vectors)
                if index_name:
                    store.write_index_file(self.root, index_name, snap.index)
                con = store.connect(self.root)
                try:
                    con.execute("BEGIN IMMEDIATE")
                    store.insert_rows(con, snap.count, names, metadata)
                    store.write_state(con, count=count, generation=gen, index=index_name or snap.index_file,
                                      index_count=index_count, **(state or {}))
                    con.execute("COMMIT")
                finally:
                    con.close()
                self._snap = self._load_snapshot_after_add(snap, names, metadata, gen, index_name, index_count)
        except sqlite3.DatabaseError as err:
            self._snap = self._load_snapshot()  # the in-memory index already took the vectors
            raise store.db_error(self.root, err) from None
        except BaseException:
            with contextlib.suppress(Exception):
                self._snap = self._load_snapshot()
            raise
        store.remove_stale(self.root, {snap.descriptors, index_name or ""} | ({snap.index_file} if snap.index_file else set()))
        return len(names)

    def _load_snapshot_after_add(self, snap: Snapshot, names, metadata, gen: int, index_name, index_count: int) -> Snapshot:
        rows = snap.rows + [{"row": snap.count + i, "name": n, **m} for i, (n, m) in enumerate(zip(names, metadata))]
        return Snapshot(gen, snap.count + len(names), rows, snap.index, snap.descriptors,
                        index_name or snap.index_file, snap.threshold, index_count)

    @as_writer
    def rewrite(self, keep: Sequence[int], threshold: float | None) -> None:
        """Keep only rows ``keep`` (in that order) under a new generation (as the map's writer)."""
        import faiss

        snap, dtype = self._snap, self.manifest["dtype"]
        gen = snap.generation + 1
        keep = list(keep)
        kept = np.asarray(self.descriptors()[keep]) if keep else np.zeros((0, self.dim), store.DTYPES[dtype][0])
        desc_name = store.descriptor_file(dtype, gen)
        store.append_descriptors(self.root, desc_name, dtype, self.dim, 0, kept)
        index_name = None
        if not self.is_exact:
            fidx = faiss.clone_index(snap.index)
            fidx.reset()  # keeps the trained quantiser and codebooks
            if keep:
                fidx.add(normalize_chunk(kept))
            index_name = store.index_file(gen)
            store.write_index_file(self.root, index_name, fidx)
        rows = [snap.rows[i] for i in keep]
        extra = {k: v for hook in REWRITE_HOOKS for k, v in hook(self, keep, gen).items()}

        def replace_rows(con: sqlite3.Connection) -> None:
            con.execute("DELETE FROM images")
            store.insert_rows(con, 0, [r["name"] for r in rows], rows)

        self.commit(replace_rows, count=len(rows), descriptors=desc_name, index=index_name, index_count=len(rows),
                     threshold=threshold, **extra)
        store.remove_stale(self.root, {desc_name, index_name or ""})

    @as_writer
    def remove(self, names: Sequence[str]) -> int:
        """Remove images by name (all or none: an unknown name changes nothing)."""
        by_name = {r["name"]: r["row"] for r in self._snap.rows}
        missing = [n for n in names if n not in by_name]
        if missing:
            raise MRNetVLADError(f"name {missing[0]!r}: not in map {self.root} ({len(missing)} unknown)")
        drop = {by_name[n] for n in names}
        self.rewrite([i for i in range(self._snap.count) if i not in drop], self._snap.threshold)
        store.remove_uploads(self.root, names)
        return len(drop)

    def set_threshold(self, similarity: float | None) -> None:
        """Store (or clear, with None) the accept threshold on the best match's similarity."""
        check_threshold(similarity)  # before the lock, as before: a bad value is said first
        self.commit(threshold=None if similarity is None else float(similarity))

    @as_writer
    def set_metadata(self, records: dict[str, dict]) -> int:
        """Set the metadata fields of each record (by image name; None clears a field, fields it
        lacks stay), all in one commit; an unknown name changes nothing. Returns how many changed."""
        have = {r["name"] for r in self._snap.rows}
        missing = [n for n in records if n not in have]
        if missing:
            raise NotFound(f"name {missing[0]!r}: not in map {self.root} ({len(missing)} unknown)")
        self.commit(lambda con: store.update_rows(con, records))
        return len(records)

    @as_writer
    def commit(self, change: Callable[[sqlite3.Connection], None] | None = None, **state: object) -> None:
        """``change(con)`` and ``state`` as the next generation in one transaction, then loaded (call
        as the map's writer; stores beside the map's own, its sequence thresholds, commit this way)."""
        con = store.connect(self.root)
        try:
            con.execute("BEGIN IMMEDIATE")
            if change is not None:
                change(con)
            store.write_state(con, generation=self._snap.generation + 1, **state)
            con.execute("COMMIT")
        except sqlite3.DatabaseError as err:
            raise store.db_error(self.root, err) from None
        finally:
            con.close()
        self.refresh()


def open_map(root: str | Path, device: str = "cpu", precision: str | None = None) -> Map:
    """Open a map directory: manifest, model (fingerprint checked), metadata, descriptors, index.

    ``precision``: the encoder's for new descriptors (None: the one the map was built with). Another
    precision than the map's is allowed (descriptors differ in their last bits) and said once.
    """
    root = Path(root)
    manifest = store.read_manifest(root)
    model = load_map_model(root, manifest, device)
    built = manifest.get("precision", "fp32")
    model.set_precision(precision or built, Path(root) / store.MODEL)
    say_mixed_precision(f"map {root}:", built, "queried", model.precision)
    return Map(root, manifest, model, device)
