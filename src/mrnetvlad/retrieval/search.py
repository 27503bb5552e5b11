"""Nearest-neighbour search of query descriptors in a database with faiss.

Exact search (``index="flat"``) is inner product on L2-normalised float32 vectors (cosine, which
ranks unit descriptors as Euclidean distance does), queries in chunks of ``chunk_size`` rows, the
database in float32 blocks of at most 64 MiB: a float16 file is never expanded whole.

For databases too large for float32 in memory, or to search many times faster, ``index`` may
name a compressed faiss index, always with the inner-product metric, trained on (a seeded sample
of) the database. Index types (:mod:`mrnetvlad.retrieval.indexes`) are registered once with
:func:`register_index` (the recipe for adding one is ``docs/extend/index.md``); the built-in ones:

* ``"ivfpq-refine"`` (the fast, accurate choice): an inverted file over a PCA sketch of the
  descriptors (256 dims by default) holding 4-bit fast-scan PQ codes finds ``k_factor * k``
  candidates in ``nprobe`` lists; these are re-ranked on float16 copies of the full vectors
  (``refine="SQ8"``: 8-bit, half the memory, slightly coarser order). About 2.1 kB per 1024-D
  vector (4 kB as float32); on real descriptors padded to 200k distractors it is ~30x faster
  than exact search without losing Recall@1 (benchmark P5, ``docs/performance.md``).
* ``"ivfpq"``: plain IVF-PQ sized from the database (8-bit PQ: smaller; its ranking drifts).
* any faiss factory string (``"IVF1024,PQ64"``, ``"HNSW32"``, ...), used as given.

The parameters used are returned by :func:`search_with_info` / :func:`resolve_index_config` (for
the results); :func:`check_index` refuses an unusable index before any descriptor is made. ``k``
is clamped to the database size; compressed indices may find fewer than ``k`` candidates: those
slots hold index ``-1``, similarity ``-inf`` (not scored).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import faiss
import numpy as np
import torch
from tqdm import tqdm

from mrnetvlad.errors import MRNetVLADError, UnusedSetting
from mrnetvlad.retrieval.indexes import IndexPlan, flat, ivfpq, ivfpq_refine

#: Largest number of database vectors used to train a compressed index (seeded sample).
DEFAULT_MAX_TRAIN = 100_000

def _as_2d(x: np.ndarray, label: str) -> np.ndarray:
    if not isinstance(x, np.ndarray) and not hasattr(x, "shape"):
        x = np.asarray(x)
    if x.ndim != 2:
        raise MRNetVLADError(f"{label} descriptors must be a 2-D array (N, dim), got shape {tuple(x.shape)}")
    if x.shape[0] == 0:
        raise MRNetVLADError(f"{label} descriptors: empty array")
    if np.dtype(x.dtype).kind != "f":
        raise MRNetVLADError(f"{label} descriptors must be floating point, got {x.dtype}")
    return x


def _row_norms(x: np.ndarray, label: str) -> np.ndarray:
    """(N, 1) float32 L2 norms of the float32 rows ``x``; a NaN or inf entry is an error."""
    # the norms find NaN / inf too (a NaN or inf entry makes its row's norm non-finite), so the
    # whole array is scanned once. float32 norms overflow only past ~1e19: float64 then decides.
    with np.errstate(over="ignore"):
        norms = np.linalg.norm(x, axis=1, keepdims=True)
    if not np.isfinite(norms).all():
        if not np.isfinite(x).all():
            raise MRNetVLADError(f"{label}: non-finite values (NaN or inf)")
        norms = np.linalg.norm(x.astype(np.float64), axis=1, keepdims=True).astype(np.float32)
    return norms


def normalize_chunk(x: np.ndarray, label: str = "descriptors") -> np.ndarray:
    """A float32, row-L2-normalised copy of ``x`` (zero rows stay zero)."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    x = x if x.flags.writeable else x.copy()  # a read-only memmap (a float32 map): torch warned on each use
    # numpy's masked divide is replaced by torch's (8x faster in all on 688128-D rows)
    n = torch.from_numpy(_row_norms(x, label))
    return (torch.from_numpy(x) / torch.where(n > 0, n, torch.ones_like(n))).numpy()


def parse_index_setting(text: str) -> tuple[str, int | float | str]:
    """``"KEY=VALUE"`` as ``(key, value)``, VALUE read as an int, else a float, else text."""
    key, sep, value = text.partition("=")
    key, value = key.strip(), value.strip()
    if not sep or not key or not value:
        raise MRNetVLADError(f"expected KEY=VALUE (e.g. nprobe=128), got '{text}'")
    for convert in (int, float):
        try:
            return key, convert(value)
        except ValueError:
            pass
    return key, value


def parse_index_spec(spec: str) -> tuple[str, dict]:
    """``"NAME[@KEY=VALUE;KEY=VALUE...]"`` as ``(name, index_params)``, e.g.
    ``"ivfpq-refine@nprobe=48;refine=SQ8"`` (``;``: faiss factory strings contain commas)."""
    name, _, settings = spec.partition("@")
    if not name.strip():
        raise MRNetVLADError(f"index spec '{spec}': no index name before '@'")
    return name.strip(), dict(parse_index_setting(s) for s in settings.split(";") if s.strip())


#: An index type (see :mod:`mrnetvlad.retrieval.indexes`): ``(num_database, dim, params,
#: nprobe=, k_factor=) -> IndexPlan``.
IndexType = Callable[..., IndexPlan]

#: Every registered index type by (lower-case) name, aliases included.
INDEX_TYPES: dict[str, IndexType] = {}


def register_index(fn: IndexType, *names: str) -> IndexType:
    """Register index type ``fn`` under ``names`` (the first is listed in ``--help``, the others
    are aliases); the first line of its docstring is its help. Returns ``fn``."""
    if not names:
        raise MRNetVLADError(f"register_index({getattr(fn, '__name__', fn)!r}): give at least one name")
    for n in names:
        INDEX_TYPES[n.lower()] = fn
    fn.index_names = names
    return fn


register_index(flat, "flat", "exact", "flatip")
register_index(ivfpq_refine, "ivfpq-refine")
register_index(ivfpq, "ivfpq")


def index_types() -> dict[str, str]:
    """Registered index names and their one-line help (aliases left out)."""
    return {fn.index_names[0]: ((fn.__doc__ or "").strip().splitlines() or [""])[0]
            for fn in dict.fromkeys(INDEX_TYPES.values())}


def _check_plan(plan: object, name: str, asked: dict | None = None) -> IndexPlan:
    if not isinstance(plan, IndexPlan):
        raise MRNetVLADError(f"index '{name}': its index type returned {type(plan).__name__}, expected an IndexPlan")
    dropped = [f"--index-param {k}={v}" for k, v in (asked or {}).items() if v is not None and getattr(plan, k) is None]
    if dropped:  # an index type of one's own whose plan sets it not: recorded as asked, run without
        raise UnusedSetting(f"index '{name}'", f"its plan ({plan.factory}) sets none", " ".join(dropped))
    if not isinstance(plan.factory, str) or not plan.factory.strip():
        raise MRNetVLADError(f"index '{name}': factory {plan.factory!r} is not a faiss factory string")
    n, k = plan.nprobe, plan.k_factor
    if n is not None and (not isinstance(n, (int, float)) or isinstance(n, bool) or int(n) != n or n < 1):
        raise MRNetVLADError(f"index '{name}': nprobe={n!r}, expected an integer >= 1")
    if k is not None and (not isinstance(k, (int, float)) or isinstance(k, bool) or not k > 0):
        raise MRNetVLADError(f"index '{name}': k_factor={k!r}, expected a number > 0")
    return plan


def resolve_index_config(
    index: str, num_database: int, dim: int, index_params: dict | None = None
) -> dict:
    """The effective index configuration for a database of ``num_database`` x ``dim``.

    ``index`` is a registered index type (:func:`index_types`) or else a faiss factory string.
    Returns a dict with ``index`` (the name asked for), ``factory`` (the faiss factory string),
    ``metric`` (``"inner_product"``), ``nprobe`` (IVF indices), ``train_size`` and ``seed``.
    """
    params = dict(index_params or {})
    name = (index or "flat").strip()
    seed = int(params.pop("seed", 0))
    max_train = int(params.pop("max_train", DEFAULT_MAX_TRAIN))
    nprobe = params.pop("nprobe", None)
    k_factor = params.pop("k_factor", None)
    index_type = INDEX_TYPES.get(name.lower())
    if index_type is None:  # a faiss factory string, used as given
        plan = _check_plan(IndexPlan(name, nprobe, k_factor), name)
    else:
        try:
            plan = index_type(num_database, dim, params, nprobe=nprobe, k_factor=k_factor)
        except (ValueError, TypeError) as err:  # an index type of one's own reading `bits=abc`: a traceback
            raise MRNetVLADError(f"index '{name}': {err}") from None
        plan = _check_plan(plan, name, {"nprobe": nprobe, "k_factor": k_factor})
    factory, nprobe, k_factor = plan.factory, plan.nprobe, plan.k_factor
    if params:
        raise MRNetVLADError(f"index '{name}': unknown parameter(s) {', '.join(sorted(params))}")
    unused = sorted(set(index_params or {}) & {"nprobe", "k_factor", "seed", "max_train"}) if factory == "Flat" else []
    if unused:  # exact search is streamed: no lists to probe, nothing re-ranked, nothing trained
        raise UnusedSetting(f"index '{name}'", f"exact search takes no {', '.join(unused)}",
                            " ".join(f"--index-param {k}={index_params[k]}" for k in unused))
    if nprobe is None and factory.upper().startswith("IVF"):
        nprobe = 16
    return {
        "index": name,
        "factory": factory,
        "metric": "inner_product",
        "nprobe": None if nprobe is None else int(nprobe),
        "k_factor": None if k_factor is None else float(k_factor),
        "train_size": 0 if factory == "Flat" else int(min(num_database, max_train)),
        "seed": seed,
        "num_database": int(num_database),
        "dim": int(dim),
    }


def new_index(cfg: dict) -> faiss.Index:
    """The empty faiss index of a resolved configuration (:func:`resolve_index_config`), its
    ``nprobe`` and ``k_factor`` set; one line when faiss cannot build it or they do not apply."""
    try:
        fidx = (faiss.IndexFlatIP(cfg["dim"]) if cfg["factory"] == "Flat"
                else faiss.index_factory(cfg["dim"], cfg["factory"], faiss.METRIC_INNER_PRODUCT))
    except RuntimeError as err:
        raise MRNetVLADError(f"index '{cfg['index']}': faiss cannot build '{cfg['factory']}' "
                             f"({str(err).splitlines()[0]})") from err
    if cfg["nprobe"] is not None:
        try:
            faiss.extract_index_ivf(fidx).nprobe = cfg["nprobe"]
        except RuntimeError:  # nprobe is only ever set for IVF factories unless it was asked for
            raise MRNetVLADError(f"index '{cfg['factory']}': nprobe applies only to an IVF index") from None
    if cfg["k_factor"] is not None:
        if not isinstance(fidx, faiss.IndexRefine):
            raise MRNetVLADError(f"index '{cfg['factory']}': k_factor applies only to a re-ranking (Refine) index")
        fidx.k_factor = cfg["k_factor"]
    return fidx


def check_index(index: str, num_database: int, dim: int, index_params: dict | None = None) -> dict:
    """Refuse an index that could not be used for ``num_database`` x ``dim`` descriptors before
    any of them is made: its name, parameters and, for an approximate index, the faiss index
    itself (built empty). Returns the :func:`resolve_index_config` configuration."""
    cfg = resolve_index_config(index, num_database, dim, index_params)
    if cfg["factory"] != "Flat":  # exact search is streamed: no faiss index to build
        new_index(cfg)
    return cfg


def build_index(
    database: np.ndarray,
    index: str = "flat",
    chunk_size: int = 1024,
    index_params: dict | None = None,
) -> tuple[faiss.Index, dict]:
    """Build (train if needed) and fill a faiss inner-product index over ``database``.

    Returns ``(faiss_index, config)``, ``config`` as from :func:`resolve_index_config`.
    """
    database = _as_2d(database, "database")
    if chunk_size < 1:
        raise MRNetVLADError(f"chunk_size must be >= 1, got {chunk_size}")
    n, dim = database.shape
    cfg = resolve_index_config(index, n, dim, index_params)
    fidx = new_index(cfg)
    if not fidx.is_trained:
        rng = np.random.default_rng(cfg["seed"])
        sel = np.sort(rng.choice(n, size=cfg["train_size"], replace=False))
        train = normalize_chunk(database[sel], "database")
        try:
            fidx.train(train)
        except RuntimeError as err:
            raise MRNetVLADError(f"index '{cfg['factory']}': training failed ({str(err).splitlines()[0]})") from err
        del train
    starts = range(0, n, chunk_size)
    for s in tqdm(starts, desc="index database", unit="chunk", disable=len(starts) < 8 or None):
        fidx.add(normalize_chunk(database[s : s + chunk_size], "database"))
    return fidx, cfg


def search_index(
    fidx: faiss.Index, queries: np.ndarray, k: int, chunk_size: int = 1024
) -> tuple[np.ndarray, np.ndarray]:
    """Top-``k`` of each query in a built index; queries normalised and searched in chunks."""
    queries = _as_2d(queries, "query")
    if queries.shape[1] != fidx.d:
        raise MRNetVLADError(
            f"query descriptors have dimension {queries.shape[1]} but the database has {fidx.d}"
        )
    if k < 1:
        raise MRNetVLADError(f"k must be >= 1, got {k}")
    k = min(int(k), int(fidx.ntotal))
    nq = queries.shape[0]
    sims = np.empty((nq, k), dtype=np.float32)
    idx = np.empty((nq, k), dtype=np.int64)
    starts = range(0, nq, chunk_size)
    for s in tqdm(starts, desc="search", unit="chunk", disable=len(starts) < 8 or None):
        d, i = fidx.search(normalize_chunk(queries[s : s + chunk_size], "query"), k)
        sims[s : s + len(d)] = d
        idx[s : s + len(i)] = i
    sims[idx < 0] = -np.inf
    return sims, idx


#: Database rows of one exact-search block: as many as fit in this many bytes of float32, within
#: these bounds (measured, 2 cores: 8192-row blocks searched 1.6-1.9x faster than 1024-row ones at
#: 1024-D and 4096-D, the products nearer the GEMM rate and fewer top-k merges).
BLOCK_BYTES = 64 << 20
BLOCK_ROWS = (64, 16384)
#: Rows whose norm exceeds this are normalised before the product (no float32 overflow in it).
_SCALE_AFTER_MAX_NORM = 1e15


def _block_rows(dim: int) -> int:
    return max(BLOCK_ROWS[0], min(BLOCK_ROWS[1], BLOCK_BYTES // (4 * dim)))


def block_inverse_norms(database: np.ndarray) -> list[torch.Tensor | None]:
    """``1 / row norm`` of each block of :func:`database_blocks` as a (1, rows) tensor (one pass;
    zero rows get 1), or None for a block holding a norm past 1e15 (normalised when read)."""
    n, dim = database.shape
    rows = _block_rows(dim)
    out: list[torch.Tensor | None] = []
    for s in range(0, n, rows):
        norms = _row_norms(np.ascontiguousarray(database[s : s + rows], dtype=np.float32), "database")
        inverse = np.divide(1.0, norms, out=np.ones_like(norms), where=norms > 0)
        out.append(None if float(norms.max(initial=0.0)) > _SCALE_AFTER_MAX_NORM else torch.from_numpy(inverse.reshape(1, -1)))
    return out


def database_blocks(database: np.ndarray, inverses: list[torch.Tensor | None]) -> Iterator[tuple[int, torch.Tensor, torch.Tensor | None]]:
    """``(start, float32 rows, inverse norms)`` over ``database`` in blocks of at most
    :data:`BLOCK_BYTES` of float32 (a float32 array is not copied). Rows with ``inverses`` (of
    :func:`block_inverse_norms`) are raw, the product is scaled after; None: normalised rows."""
    rows = _block_rows(database.shape[1])
    for b, s in enumerate(range(0, database.shape[0], rows)):
        block = np.ascontiguousarray(database[s : s + rows], dtype=np.float32)
        if inverses[b] is None:
            yield s, torch.from_numpy(normalize_chunk(block, "database")), None
        else:
            yield s, torch.from_numpy(block), inverses[b]


def exact_search(database: np.ndarray, queries: np.ndarray, k: int, chunk_size: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """Exact top-``k`` cosine similarity, streaming both sides.

    No copy of the whole database (or of the queries) is made: the queries are normalised
    ``chunk_size`` at a time, and the database is read in blocks (:func:`database_blocks`; the
    rows' norms are found once, in a first pass), each multiplied with the query chunk (one MKL
    product, scaled by the rows' inverse norms) and merged
    into the chunk's running top-k; ties keep the lower database index first.
    Measured on the 2-core CPU: 30000 x 3000 at 4096-D in 3.5 s and 60000 x 4000 at 1024-D in
    4.1 s (5.8 s / 7.7 s with normalised 1024-row blocks, 7.3 s for a faiss flat index built and
    searched); 111 x 111 at 688128-D in 0.55 s.
    """
    database = _as_2d(database, "database")
    queries = _as_2d(queries, "query")
    n, dim = database.shape
    if queries.shape[1] != dim:
        raise MRNetVLADError(f"query descriptors have dimension {queries.shape[1]} but the database has {dim}")
    if k < 1:
        raise MRNetVLADError(f"k must be >= 1, got {k}")
    if chunk_size < 1:
        raise MRNetVLADError(f"chunk_size must be >= 1, got {chunk_size}")
    k = min(int(k), n)
    nq = len(queries)
    sims = np.empty((nq, k), dtype=np.float32)
    idx = np.empty((nq, k), dtype=np.int64)
    q_starts = range(0, nq, chunk_size)
    inverses = block_inverse_norms(database)
    for qs in tqdm(q_starts, desc="search", unit="chunk", disable=len(q_starts) * len(inverses) < 64 or None):
        xq = torch.from_numpy(normalize_chunk(queries[qs : qs + chunk_size], "query"))
        best_d = torch.empty(len(xq), 0)
        best_i = torch.empty(len(xq), 0, dtype=torch.int64)
        for s, xb, inverse in database_blocks(database, inverses):
            products = xq @ xb.T
            if inverse is not None:
                products.mul_(inverse)
            d, i = torch.topk(products, min(k, len(xb)), dim=1)
            d, i = torch.cat([best_d, d], 1), torch.cat([best_i, i + s], 1)
            order = torch.from_numpy(np.lexsort((i.numpy(), -d.numpy()), axis=1)[:, :k])
            best_d, best_i = d.gather(1, order), i.gather(1, order)
        sims[qs : qs + len(xq)], idx[qs : qs + len(xq)] = best_d.numpy(), best_i.numpy()
    return sims, idx


def search_with_info(
    database: np.ndarray,
    queries: np.ndarray,
    k: int,
    index: str = "flat",
    chunk_size: int = 1024,
    index_params: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Like :func:`search`, also returning the index configuration used (for results)."""
    db2 = _as_2d(database, "database")
    cfg = resolve_index_config(index, db2.shape[0], db2.shape[1], index_params)
    if cfg["factory"] == "Flat":  # exact: streamed, no index holding a copy of the database
        sims, idx = exact_search(db2, queries, k, chunk_size)
    else:
        fidx, cfg = build_index(database, index=index, chunk_size=chunk_size, index_params=index_params)
        sims, idx = search_index(fidx, queries, k, chunk_size=chunk_size)
    cfg["k"] = int(idx.shape[1])
    return sims, idx, cfg


def search(
    database: np.ndarray,
    queries: np.ndarray,
    k: int,
    index: str = "flat",
    chunk_size: int = 1024,
    index_params: dict | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Top-``k`` database matches of every query by cosine similarity.

    Args:
        database: (Ndb, dim) float32 or float16 descriptors (need not be normalised).
        queries: (Nq, dim) descriptors, same dimension.
        k: matches per query; clamped to Ndb.
        index: ``"flat"`` (exact), ``"ivfpq"`` or a faiss factory string (see module doc).
        chunk_size: rows converted/normalised/searched at a time.
        index_params: e.g. ``{"nprobe": 32, "nlist": 1024, "m": 64, "seed": 0}``.

    Returns ``(similarities, indices)``: float32 and int64 (Nq, min(k, Ndb)), best first.
    """
    sims, idx, _ = search_with_info(database, queries, k, index, chunk_size, index_params)
    return sims, idx
