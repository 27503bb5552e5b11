"""``mrnetvlad pairs``: retrieval pairs of two h5 feature files, in hloc's pairs format.

Each query's top-k database images by descriptor similarity (exact inner product by default),
written as ``QUERY_NAME DB_NAME`` lines with the names as stored in the files (prefixes
included): the file hloc's ``match_features`` / ``localize_sfm`` read after
``pairs_from_retrieval``. The two files must carry the same model fingerprint. A query is not
paired with itself: a database entry is skipped only when its name is the query's AND both
come from the same file (hloc masks every equal name, which drops the true matches of two
unprefixed files; see ``extract --prefix``).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mrnetvlad.config import from_dict
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import check_not_input, check_writable_dir
from mrnetvlad.io.pairs import PairRow, pair_format, write_pairs
from mrnetvlad.pipelines.common import load_feature_pair
from mrnetvlad.retrieval.search import search_with_info

log = logging.getLogger(__name__)


@dataclass
class PairsConfig:
    """Settings of ``pairs``."""

    top_k: int = 20
    index: str = "flat"
    index_params: dict = field(default_factory=dict)
    format: str = "hloc"


@dataclass
class Ranking:
    """Top-k matches per query: database rows, similarities (best first) and the pairs."""

    indices: np.ndarray  # (Nq, k) int64, -1 where a compressed index found fewer
    similarities: np.ndarray  # (Nq, k) float32
    rows: list[PairRow]
    index_info: dict


def rank(q_names: list[str], q_desc: np.ndarray, db_names: list[str], db_desc: np.ndarray, top_k: int,
         own: Sequence[int] | None = None, index: str = "flat", index_params: dict | None = None) -> Ranking:
    """Each query's ``top_k`` database matches; ``own``: per query the database row of the query's
    own image (-1: none; queries and database share images), which is left out."""
    if own is not None and all(int(o) < 0 for o in own):
        own = None
    same_set = own is not None
    if int(top_k) < 1:
        raise MRNetVLADError(f"top_k: expected >= 1, got {top_k}")
    if q_desc.shape[1] != db_desc.shape[1]:
        raise MRNetVLADError(f"descriptors: queries are {q_desc.shape[1]}-D, the database {db_desc.shape[1]}-D")
    k = min(int(top_k), len(db_names) - (1 if same_set else 0))
    if k < 1:
        raise MRNetVLADError("database: no image to pair with besides the query itself")
    sims, idx, info = search_with_info(db_desc, q_desc, min(k + int(same_set), len(db_names)), index=index,
                                       index_params=index_params)
    if same_set:
        keep = np.array([[int(j) != int(own[i]) for j in row] for i, row in enumerate(idx)])
        idx = np.stack([row[m][:k] for row, m in zip(idx, keep, strict=True)]) if len(idx) else idx[:, :k]
        sims = np.stack([row[m][:k] for row, m in zip(sims, keep, strict=True)]) if len(sims) else sims[:, :k]
    rows = [(q_names[i], db_names[int(j)], float(s)) for i in range(len(q_names))
            for j, s in zip(idx[i], sims[i], strict=True) if int(j) >= 0]
    return Ranking(np.asarray(idx, dtype=np.int64), np.asarray(sims, dtype=np.float32), rows, {**info, "k": int(k)})


def main(conf: PairsConfig | dict | None, queries: Path, database: Path, out: Path) -> dict:
    """Write the pairs of ``queries`` x ``database`` (h5 feature files) to ``out``; returns a
    summary (``num_pairs``, ``fingerprint``, ``same_file``, ``colliding_names``)."""
    conf = from_dict(PairsConfig, conf)
    pair_format(conf.format)
    check_writable_dir(Path(out), "pairs file")
    check_not_input(Path(out), [queries, database], "--out")  # --out q.h5 replaced the query features
    qf, dbf = load_feature_pair(queries, database)
    same_file = os.path.samefile(qf.path, dbf.path)
    row_of = {n: j for j, n in enumerate(dbf.names)}
    own = [row_of.get(n, -1) for n in qf.names] if same_file else None  # one file: a query is not its own pair
    ranking = rank(qf.names, qf.descriptors, dbf.names, dbf.descriptors, conf.top_k, own, conf.index,
                   conf.index_params)
    collisions = 0 if same_file else len(set(qf.names) & set(dbf.names))
    if collisions:
        log.warning("pairs: %d query names also name database images (e.g. %s); hloc cannot tell them apart: "
                    "extract with --prefix (e.g. query/ and db/)", collisions, sorted(set(qf.names) & set(dbf.names))[0])
    write_pairs(out, ranking.rows, conf.format)
    log.info("pairs: %d pairs of %d queries x %d database images (model %s)", len(ranking.rows), len(qf.names),
             len(dbf.names), qf.fingerprint)
    return {"num_pairs": len(ranking.rows), "fingerprint": qf.fingerprint, "same_file": same_file,
            "colliding_names": collisions, "out": str(out)}
