"""``mrnetvlad rank QUERIES_DIR DATABASE_DIR --out DIR``: retrieval without ground truth.

Describes the database and the queries with one model (k-means vocabulary on the database
unless a checkpoint or an existing ``vocabulary`` file gives it), searches, and writes, with
nothing to score:

* ``DIR/predictions.json`` (``"format": "mrnetvlad-ranking"``): per query its top-k database
  images with their similarities, the model fingerprint and the settings;
* ``DIR/pairs.txt``: the same pairs in hloc's format;
* ``DIR/matches.png``: ``grid_queries`` evenly spaced queries (0: no figure) with their top-3
  matches, captioned with name and similarity (grey borders: nothing says which are correct).

Names are the images' paths relative to the folder holding both folders (``query/0001.jpg``,
``ref/0001.jpg`` for sibling folders), so query and database names never collide. A query that
is also a database image (both folders the same, or the queries' folder inside the database's)
is not matched with itself.
"""

from __future__ import annotations

import contextlib
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

from mrnetvlad.config import check_at_least, check_variant, from_dict, parse_resize, to_dict
from mrnetvlad.data.images import list_images
from mrnetvlad.describe import describe_paths
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import atomic_path, check_writable_dir, json_text, write_target
from mrnetvlad.io.names import common_folder, relative_names
from mrnetvlad.io.pairs import check_pair_names, format_pairs
from mrnetvlad.models.fingerprint import model_fingerprint
from mrnetvlad.pipelines.common import (
    ModelSettings,
    check_pyramid_fits,
    ensure_vocabulary,
    seed_everything,
)
from mrnetvlad.pipelines.pairs import Ranking, rank
from mrnetvlad.retrieval.search import check_index
from mrnetvlad.training.clustering import ClusterConfig, load_vocabulary_file

log = logging.getLogger(__name__)

RANKING_FORMAT = "mrnetvlad-ranking"
RANKING_VERSION = 1


@dataclass
class RankConfig(ModelSettings):
    """Settings of ``rank``; the model's are :class:`ModelSettings`'s."""

    variant: str = "BR"
    vocabulary: str | None = None
    top_k: int = 10
    index: str = "flat"
    index_params: dict = field(default_factory=dict)
    grid_queries: int = 8
    cluster: ClusterConfig = field(default_factory=ClusterConfig)  # the k-means vocabulary fitted without a checkpoint

    def validate(self) -> None:
        """:meth:`ModelSettings.validate`, ``top_k`` >= 1 and ``grid_queries`` >= 0 (0: no figure)."""
        super().validate()
        check_at_least(self, top_k=1, grid_queries=0)


def ranking_document(ranking: Ranking, q_names: list[str], db_names: list[str], variant: str, fingerprint: str,
                     config: dict, precision: str = "fp32") -> dict:
    """The ``predictions.json`` content of a ranking (documented in ``docs/results.md``)."""
    queries = []
    for i, name in enumerate(q_names):
        matches = [{"name": db_names[int(j)], "similarity": float(s)}
                   for j, s in zip(ranking.indices[i], ranking.similarities[i], strict=True) if int(j) >= 0]
        queries.append({"name": name, "matches": matches})
    return {"format": RANKING_FORMAT, "version": RANKING_VERSION, "variant": variant, "fingerprint": fingerprint,
            "num_queries": len(q_names), "num_database": len(db_names), "index": ranking.index_info, "precision": precision,
            "config": config, "queries": queries}


def _outside(paths: list[Path], out: Path, what: str, folder: Path) -> list[Path]:
    """``paths`` less the figure rank itself writes (`rank photos photos --out photos/rank` took
    the previous run's matches.png for a database image); other images under ``out`` stay."""
    own = os.path.realpath(out / "matches.png")
    kept = [p for p in paths if os.path.realpath(p) != own]
    if len(kept) < len(paths):
        log.info("rank: %s of an earlier run left out of the %s", out / "matches.png", what)
    if not kept:
        raise MRNetVLADError(f"{what} {folder}: no image files but rank's own {out / 'matches.png'}")
    return kept


def main(conf: RankConfig | dict | None, queries_dir: Path, database_dir: Path, out: Path = Path("outputs/rank"),
         progress: bool = True) -> dict:
    """Rank ``queries_dir`` against ``database_dir``; writes ``out/predictions.json``,
    ``out/pairs.txt`` and ``out/matches.png``; returns the predictions document."""
    conf = from_dict(RankConfig, conf)
    check_variant(conf.variant)
    parse_resize(conf.resize)
    out = Path(out)
    q_paths = _outside(list_images(queries_dir, "query folder", recursive=True), out, "query folder", queries_dir)
    db_paths = _outside(list_images(database_dir, "database folder", recursive=True), out, "database folder", database_dir)
    check_writable_dir(out / "predictions.json", "rank output")
    for name in ("predictions.json", "pairs.txt", "matches.png"):  # a folder in the way, before any work
        write_target(out / name, "rank output")
    root = common_folder([*q_paths, *db_paths])
    q_names, db_names = relative_names(q_paths, root), relative_names(db_paths, root)
    check_pair_names([*q_names, *db_names], "hloc")  # its pairs.txt: refused after k-means and every image before
    seed_everything(conf.seed)
    model = conf.build_model()
    seed_everything(conf.seed)
    kept = None
    vocab = Path(conf.vocabulary) if conf.vocabulary else None
    from_file = conf.checkpoint is None and vocab is not None and vocab.is_file()
    if from_file:
        load_vocabulary_file(model, vocab)
    v = conf.variant
    check_index(conf.index, len(db_paths), model.descriptor_dim(v), conf.index_params)  # before any work
    check_pyramid_fits(model, [v])
    if conf.checkpoint is None and not from_file:
        kept = ensure_vocabulary(model, db_paths, vocab, conf.cluster, keep_levels=True, progress=progress)
    db = describe_paths(model, db_paths, (v,), conf.batch_size, kept, progress=progress, desc="database")[v]
    q = describe_paths(model, q_paths, (v,), conf.batch_size, progress=progress, desc="queries")[v]
    # a query that is also a database image (the same folder, the queries' folder inside the
    # database's, either through a symlink) is not matched with itself: found by its real path
    row_of = {os.path.realpath(p): j for j, p in enumerate(db_paths)}
    own = [row_of.get(os.path.realpath(p), -1) for p in q_paths]
    ranking = rank(q_names, q, db_names, db, conf.top_k, own, conf.index, conf.index_params)
    fingerprint = model_fingerprint(model, v)
    doc = ranking_document(ranking, q_names, db_names, v, fingerprint,
                           {**to_dict(conf), "queries_dir": str(queries_dir), "database_dir": str(database_dir),
                            "model": to_dict(model.config)}, model.precision)
    if conf.grid_queries <= 0 and (out / "matches.png").is_file():  # an earlier run's figure beside this run's
        (out / "matches.png").unlink()
        log.info("rank: removed %s of an earlier run (--grid-queries 0 draws none)", out / "matches.png")
    # all three made first, then renamed into place, predictions.json last: a run killed or failing
    # while writing (a figure that cannot be drawn) left a new pairs.txt beside the old predictions
    with contextlib.ExitStack() as outputs:
        doc_tmp = outputs.enter_context(atomic_path(out / "predictions.json", ".json"))
        pairs_tmp = outputs.enter_context(atomic_path(out / "pairs.txt", ".txt"))
        pairs_tmp.write_text(format_pairs(ranking.rows, "hloc"), encoding="utf-8")  # into the held temporary files
        if conf.grid_queries > 0:
            png_tmp = outputs.enter_context(atomic_path(out / "matches.png", ".png"))
            _draw_grid(q_paths, db_paths, q_names, db_names, ranking, png_tmp, conf.grid_queries, v)
        doc_tmp.write_text(json_text(doc), encoding="utf-8")
    log.info("rank: %d queries x %d database images, top-%d, model %s; wrote %s", len(q_names), len(db_names),
             ranking.index_info["k"], fingerprint, out)
    return doc


def _draw_grid(q_paths: list[Path], db_paths: list[Path], q_names: list[str], db_names: list[str], ranking: Ranking,
               path: Path, num_queries: int, variant: str) -> None:
    from mrnetvlad.evaluation.plots import plot_qualitative_grid

    n = len(q_paths)
    picks = sorted({round(i * (n - 1) / max(1, num_queries - 1)) for i in range(min(num_queries, n))})
    top = [[(int(j), float(s)) for j, s in zip(ranking.indices[i][:3], ranking.similarities[i][:3], strict=True)
            if int(j) >= 0] for i in picks]
    plot_qualitative_grid(
        [q_paths[i] for i in picks], [[db_paths[j] for j, _ in row] for row in top],
        [[None] * len(row) for row in top], path,
        query_titles=[f"query {q_names[i]}" for i in picks],
        match_titles=[[f"{db_names[j]} ({s:.3f})" for j, s in row] for row in top],
        title=f"{variant}: top-3 matches by similarity (no ground truth)",
    )
