"""The index types ``search`` knows: each a function ``(num_database, dim, params) -> IndexPlan``.

An index type reads the settings it understands from ``params`` (popping them; any left over are
refused as unknown) and returns an :class:`IndexPlan`: the faiss factory string to build and
its search settings. ``nprobe`` and ``k_factor`` arrive as keyword arguments (None when not
set) because every IVF / Refine index takes them. :mod:`mrnetvlad.retrieval.search` registers
these once (``register_index``) and checks every plan; the recipe for adding one is
``docs/extend/index.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mrnetvlad.errors import MRNetVLADError

#: Codes ``ivfpq-refine`` may re-rank with (faiss factory names): 8-bit, 16-bit float, exact.
REFINE_CODES = ("SQ8", "SQfp16", "Flat")


@dataclass(frozen=True)
class IndexPlan:
    """What a registered index type returns: the faiss index to build and its search settings.

    Attributes:
        factory: faiss factory string (``"Flat"`` is exact search, streamed without an index).
        nprobe: inverted lists visited per query (IVF indices), or None.
        k_factor: candidates re-ranked per result (``Refine`` indices), or None.
    """

    factory: str
    nprobe: int | None = None
    k_factor: float | None = None


def _divisor_at_most(n: int, limit: int) -> int:
    for m in range(min(limit, n), 0, -1):
        if n % m == 0:
            return m
    return 1


def _nlist_default(num_database: int) -> int:
    # faiss k-means wants >= 39 training points per centroid.
    return max(1, min(65536, int(4 * math.sqrt(num_database)), num_database // 39))


def flat(num_database: int, dim: int, params: dict, nprobe=None, k_factor=None) -> IndexPlan:
    """exact inner product (streamed, no copy of the database)"""
    return IndexPlan("Flat", nprobe, k_factor)


def ivfpq_refine(num_database: int, dim: int, params: dict, nprobe=None, k_factor=None) -> IndexPlan:
    """fast, close to the exact order: IVF + 4-bit PQ of a PCA sketch, candidates re-ranked on float16 vectors"""
    # The sketch keeps the scan cheap and the re-ranking keeps the order of the exact search.
    nlist = max(1, min(int(params.pop("nlist", _nlist_default(num_database))), num_database))
    sketch = int(params.pop("sketch_dim", min(256, dim)))
    if not 1 <= sketch <= dim:
        raise MRNetVLADError(f"index ivfpq-refine: sketch_dim={sketch} must be in 1..{dim}")
    if sketch < dim and num_database < sketch:  # the PCA is fitted on the database (it failed after describing)
        raise MRNetVLADError(f"index ivfpq-refine: its {sketch}-D PCA sketch is trained on the database, which has "
                             f"{num_database} descriptors (at least {sketch} needed); use --index flat (exact, and fast at "
                             "this size; a map grown large is rewritten compressed by `mrnetvlad map merge MAP --out NEW "
                             "--index ivfpq-refine`) or a smaller --index-param sketch_dim")
    m = int(params.pop("m", max(1, sketch // 2)))
    if m < 1 or sketch % m:
        raise MRNetVLADError(f"index ivfpq-refine: m={m} must divide the sketch dimension {sketch}")
    refine = str(params.pop("refine", "SQfp16"))
    if refine not in REFINE_CODES:
        raise MRNetVLADError(f"index ivfpq-refine: refine='{refine}', expected one of {', '.join(REFINE_CODES)}")
    pca = f"PCA{sketch}," if sketch < dim else ""
    return IndexPlan(f"{pca}IVF{nlist},PQ{m}x4fs,Refine({refine})",
                     max(1, min(nlist, 64)) if nprobe is None else nprobe, 2.0 if k_factor is None else k_factor)


def ivfpq(num_database: int, dim: int, params: dict, nprobe=None, k_factor=None) -> IndexPlan:
    """IVF-PQ sized from the database (smaller; its order drifts from the exact one)"""
    # Size nlist and the PQ code book (2**nbits centroids per sub-quantiser) to what the
    # database can train.
    nlist = max(1, min(int(params.pop("nlist", _nlist_default(num_database))), num_database))
    m = int(params.pop("m", _divisor_at_most(dim, 64)))
    if m < 1 or dim % m:
        raise MRNetVLADError(f"index ivfpq: m={m} must divide the descriptor dimension {dim}")
    nbits_default = 8
    while nbits_default > 4 and num_database < 39 * 2**nbits_default:
        nbits_default -= 1
    nbits = int(params.pop("nbits", nbits_default))
    if num_database < 2**nbits:  # each PQ code book is k-means on the database
        raise MRNetVLADError(f"index ivfpq: its {2**nbits}-centroid PQ code books are trained on the database, which "
                             f"has {num_database} descriptors; use --index flat (exact, and fast at this size)")
    return IndexPlan(f"IVF{nlist},PQ{m}x{nbits}", max(1, min(nlist, 32)) if nprobe is None else nprobe, k_factor)
