"""A map's faiss index: its committed file plus the rows added since the file was written.

A compressed map's add once rewrote the whole index file: adding one image to a 50,000-image
``ivfpq-refine`` map wrote 486 MB and took about a second more than describing it, and the cost
grew with the map. Now an add puts its vectors into the in-memory index and commits the state
with ``index_count`` unchanged (the rows the file holds); the file is rewritten only when the
rows it lacks exceed :func:`index_is_due`'s share of the map, so an add costs the same at any
size. Opening the map (and a service picking up another process's commit) adds the rows after
``index_count`` from the committed descriptors: the same stored values the add put in, in the
same order, so the reopened index answers as the live one did.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.retrieval.search import build_index, normalize_chunk

#: The index file is rewritten once the rows it lacks exceed this share of the map (and at
#: least INDEX_TAIL_MIN rows): an opening map adds at most that many vectors again.
INDEX_TAIL_FRACTION = 0.05
INDEX_TAIL_MIN = 1000


def index_is_due(count: int, index_count: int) -> bool:
    """Whether an add that brings the map to ``count`` rows should rewrite the index file."""
    return count - index_count > max(INDEX_TAIL_MIN, INDEX_TAIL_FRACTION * count)


def set_search_params(fidx, cfg: dict) -> None:
    """Apply the stored search settings (nprobe, k_factor) to a loaded faiss index."""
    import faiss

    if cfg.get("nprobe") is not None:
        with contextlib.suppress(RuntimeError):
            faiss.extract_index_ivf(fidx).nprobe = int(cfg["nprobe"])
    if cfg.get("k_factor") is not None and isinstance(fidx, faiss.IndexRefine):
        fidx.k_factor = float(cfg["k_factor"])


def load_index(root: Path, cfg: dict, dim: int, state: dict, descriptors: np.ndarray) -> tuple[object, int]:
    """The faiss index of the committed state and how many leading rows its file holds.

    ``descriptors``: the committed rows (memory-mapped). An exact map keeps no file: its index is
    the descriptors. A compressed map's file holds ``state["index_count"]`` rows (all of them for
    maps older than the key); the rows after it are added here, in blocks."""
    import faiss

    count = int(state["count"])
    if cfg.get("factory") == "Flat":
        fidx = faiss.IndexFlatIP(dim)
        if count:
            fidx, _ = build_index(descriptors, "flat")
        return _checked(root, fidx, count, dim), count
    path = Path(root) / str(state.get("index"))
    try:
        fidx = faiss.read_index(str(path))
    except RuntimeError:
        raise MRNetVLADError(f"map {root}: index file {path.name} is missing or not a faiss index") from None
    covered = int(state.get("index_count", count))
    if fidx.ntotal != covered or not 0 <= covered <= count:
        raise MRNetVLADError(f"map {root}: index file {path.name} holds {fidx.ntotal} vectors, but the state says it "
                             f"holds {covered} of the map's {count} (index/metadata count mismatch)")
    add_rows(fidx, descriptors, covered, count)
    set_search_params(fidx, cfg)
    return _checked(root, fidx, count, dim), covered


def add_rows(fidx, descriptors: np.ndarray, start: int, stop: int, block: int = 4096) -> None:
    """Add the stored rows ``start:stop`` to ``fidx`` (normalised as an add normalises them)."""
    for s in range(start, stop, block):
        fidx.add(normalize_chunk(np.asarray(descriptors[s:min(stop, s + block)], dtype=np.float32), "map descriptors"))


def _checked(root: Path, fidx, count: int, dim: int):
    if fidx.ntotal != count or fidx.d != dim:
        raise MRNetVLADError(
            f"map {root}: the index holds {fidx.ntotal} vectors of dimension {fidx.d}, but the map has "
            f"{count} of dimension {dim} (index/metadata count mismatch)"
        )
    return fidx
