"""The one Dataset abstraction every reader returns.

A place-recognition test set is a list of query images, a list of database images and, for each
query, the database indices that count as correct (its *positives*). Readers of every format
(VPR-Bench folders, NetVLAD ``.mat`` specs, Patch-NetVLAD lists, UTM-named folders, aligned
traverses, CSV) build this object and validate it, so that scoring never sees a mismatch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mrnetvlad.errors import MRNetVLADError


def positive_indices(positives, query: int) -> np.ndarray:
    """One query's correct database indices as int64; refused: a boolean mask (its False/True
    became indices 0 and 1) and non-integer numbers (1.5 became 1)."""
    a = np.asarray(positives)
    if a.dtype == object:  # a list of Python ints kept as objects: their own type decides
        a = np.asarray(a.tolist())
    if a.dtype == bool:
        raise MRNetVLADError(f"positives of query {query}: a boolean mask; give the indices of the correct "
                             "database images (np.flatnonzero(mask))")
    if a.size and a.dtype.kind not in "iu":
        if a.dtype.kind != "f" or not np.all(np.isfinite(a)) or not np.array_equal(a, np.round(a)):
            raise MRNetVLADError(f"positives of query {query}: expected integer database indices, got {a.reshape(-1)[:5]}")
    return a.astype(np.int64).reshape(-1)


@dataclass
class Dataset:
    """Queries, database and ground truth of one evaluation (or training) set.

    Attributes:
        name: short name for tables and results files.
        queries: query image paths, in ground-truth order.
        database: database image paths, in ground-truth order.
        positives: for each query, an int64 array of database indices that are correct.
        query_positions: optional (Nq, 2) float array (UTM metres or frame index).
        db_positions: optional (Ndb, 2) float array.
        radius: localisation radius used to derive ``positives`` from positions, if any.
        db_group_size: database images per place (12 for Tokyo 24/7 panoramas); recall is
            computed over unique groups ``index // db_group_size``.
        meta: free-form extra information (source files, notes) recorded in results.
    """

    name: str
    queries: list[Path]
    database: list[Path]
    positives: list[np.ndarray]
    query_positions: np.ndarray | None = None
    db_positions: np.ndarray | None = None
    radius: float | None = None
    db_group_size: int = 1
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.queries = [Path(p) for p in self.queries]
        self.database = [Path(p) for p in self.database]
        self.positives = [positive_indices(p, i) for i, p in enumerate(self.positives)]
        self.validate()

    @property
    def num_queries(self) -> int:
        return len(self.queries)

    @property
    def num_database(self) -> int:
        return len(self.database)

    def subset(self, queries: Sequence[int] | None = None, database: Sequence[int] | None = None,
               name: str | None = None, meta: dict | None = None) -> Dataset:
        """The dataset restricted to the query indices ``queries`` and the database indices
        ``database`` (each in the order given; None keeps every image of that side).

        Positives are re-indexed into the kept database (sorted; a positive that is not kept is
        dropped), positions follow their images, ``radius`` and ``db_group_size`` are kept and
        ``meta`` is the dataset's updated with ``meta``. Every aligned-traverse selection (a
        frame range, every N-th frame) is one call: the same indices on both sides.
        """
        qi = self._indices(queries, self.num_queries, "query")
        di = self._indices(database, self.num_database, "database")
        if len(np.unique(di)) != len(di):
            raise MRNetVLADError(f"dataset '{self.name}': a subset names a database image twice")
        remap = np.full(self.num_database, -1, dtype=np.int64)
        remap[di] = np.arange(len(di))
        positives = [np.unique(remap[p][remap[p] >= 0]) for p in (self.positives[i] for i in qi)]

        def rows(arr: np.ndarray | None, idx: np.ndarray) -> np.ndarray | None:
            return None if arr is None else np.asarray(arr)[idx]

        return Dataset(
            name=self.name if name is None else name,
            queries=[self.queries[i] for i in qi],
            database=[self.database[i] for i in di],
            positives=positives,
            query_positions=rows(self.query_positions, qi),
            db_positions=rows(self.db_positions, di),
            radius=self.radius,
            db_group_size=self.db_group_size,
            meta={**self.meta, **(meta or {})},
        )

    def _indices(self, idx: Sequence[int] | None, n: int, side: str) -> np.ndarray:
        if idx is None:
            return np.arange(n)
        arr = np.asarray(idx)
        if arr.size == 0:
            return arr.astype(np.int64)
        if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
            raise MRNetVLADError(f"dataset '{self.name}': {side} subset must be a list of integer indices")
        if arr.min() < 0 or arr.max() >= n:
            raise MRNetVLADError(
                f"dataset '{self.name}': {side} subset names index {int(arr.min() if arr.min() < 0 else arr.max())}, "
                f"expected 0..{n - 1}"
            )
        return arr.astype(np.int64)

    def validate(self) -> None:
        """Raise :class:`MRNetVLADError` if the parts of the dataset do not fit together."""
        if not self.queries:
            raise MRNetVLADError(f"dataset '{self.name}': no query images")
        if not self.database:
            raise MRNetVLADError(f"dataset '{self.name}': no database images")
        if len(self.positives) != len(self.queries):
            raise MRNetVLADError(
                f"dataset '{self.name}': ground truth has {len(self.positives)} rows but there are "
                f"{len(self.queries)} queries"
            )
        n_db = len(self.database)
        for qi, pos in enumerate(self.positives):
            if pos.size and (pos.min() < 0 or pos.max() >= n_db):
                raise MRNetVLADError(
                    f"dataset '{self.name}': ground truth of query {qi} names database index "
                    f"{int(pos.max() if pos.max() >= n_db else pos.min())}, expected 0..{n_db - 1}"
                )
        for label, pos_arr, n in (
            ("query_positions", self.query_positions, len(self.queries)),
            ("db_positions", self.db_positions, n_db),
        ):
            if pos_arr is not None and len(pos_arr) != n:
                raise MRNetVLADError(
                    f"dataset '{self.name}': {label} has {len(pos_arr)} rows, expected {n}"
                )
        if self.db_group_size < 1:
            raise MRNetVLADError(f"dataset '{self.name}': db_group_size must be >= 1")
