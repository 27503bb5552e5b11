"""``mrnetvlad export-predictions RUN.json --format hloc|patchnetvlad|kapture --out FILE``.

Turns saved predictions into the pairs files other tools read (:mod:`mrnetvlad.io.pairs`):
a results file of ``evaluate`` (its predictions ``.npz`` holds the ranked database indices,
similarities and the images' names; ``RUN.json#VARIANT`` picks a variant) or the
``predictions.json`` of ``rank``. Names are written as stored (dataset-relative), after
``root`` when given (e.g. the dataset folder, for tools that want full paths).
"""

from __future__ import annotations

import json
from pathlib import Path

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.reader import load_results, split_variant
from mrnetvlad.io import check_not_input, check_writable_dir
from mrnetvlad.io.pairs import PairRow, pair_format, write_pairs
from mrnetvlad.pipelines.rank import RANKING_FORMAT


def _ranking_rows(path: Path, doc: dict) -> list[list[PairRow]]:
    try:
        return [[(str(q["name"]), str(m["name"]), float(m["similarity"])) for m in q["matches"]] for q in doc["queries"]]
    except (KeyError, TypeError, ValueError) as err:
        raise MRNetVLADError(f"{path}: not a valid {RANKING_FORMAT} file ({type(err).__name__}: {err})") from None


def _results_rows(spec: str | Path, with_score: bool = False, out: Path | None = None) -> list[list[PairRow]]:
    run = load_results(spec)
    if out is not None:
        check_not_input(out, run.files, "--out")
    if run.predictions is None or run.query_names is None or run.database_names is None:
        raise MRNetVLADError(f"{run.path}: its predictions carry no image names (a paper file, or written without "
                             "them); re-run `mrnetvlad evaluate` to export it")
    sims = run.similarities
    if with_score and sims is None:  # every score was written as 0.000000
        raise MRNetVLADError(f"{run.path}: its predictions hold no similarities, which this format's score column "
                             "needs; export it as hloc or patchnetvlad (no score), or re-run `mrnetvlad evaluate`")
    rows = []
    for i, (name, preds) in enumerate(zip(run.query_names, run.predictions, strict=True)):
        row = []
        for r, j in enumerate(preds):
            if int(j) < 0:
                continue
            if int(j) >= len(run.database_names):
                raise MRNetVLADError(f"{run.path}: prediction {int(j)} of query {i} is beyond its "
                                     f"{len(run.database_names)} database names")
            row.append((name, run.database_names[int(j)], float(sims[i][r]) if sims is not None else 0.0))
        rows.append(row)
    return rows


def load_ranked_pairs(spec: str | Path, with_score: bool = False, out: Path | None = None) -> list[list[PairRow]]:
    """Per query, its ranked ``(query, database, similarity)`` rows from ``spec``: a
    ``rank`` predictions.json, or a results file of ours (``FILE#VARIANT`` picks a variant);
    ``with_score``: the similarities are needed (refused when the file has none); ``out``: the
    file to be written, refused when it is one of those read."""
    path, _ = split_variant(spec)
    if out is not None:
        check_not_input(out, [path], "--out")
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        doc = None  # the results reader says what is wrong with it
    if isinstance(doc, dict) and doc.get("format") == RANKING_FORMAT:
        return _ranking_rows(path, doc)
    return _results_rows(spec, with_score, out)


def main(spec: str | Path, out: Path, fmt: str = "hloc", top_k: int | None = None, root: str | None = None) -> dict:
    """Write the predictions of ``spec`` to ``out`` in ``fmt``; ``top_k`` keeps that many per
    query (default all stored). Returns a summary (``num_queries``, ``num_pairs``, ``out``)."""
    form = pair_format(fmt)
    if top_k is not None and int(top_k) < 1:
        raise MRNetVLADError(f"top_k: expected >= 1, got {top_k}")
    check_writable_dir(Path(out), "pairs file")
    per_query = load_ranked_pairs(spec, form.with_score, Path(out))
    rows = [r for q in per_query for r in (q if top_k is None else q[: int(top_k)])]
    if root:
        base = str(root).rstrip("/") + "/"
        rows = [(base + q, base + d, s) for q, d, s in rows]
    write_pairs(out, rows, fmt)
    return {"num_queries": len(per_query), "num_pairs": len(rows), "out": str(out)}
