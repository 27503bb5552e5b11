"""Reading results files: ours (any version) and the paper's released ``*_recall.json``.

Ours are described in ``docs/results.md`` and written by :mod:`mrnetvlad.evaluation.writer`.
A file without ``"version"`` was written before the format was versioned; it has the same keys
and is read the same way. A file of a later version than :data:`RESULTS_VERSION` is refused.

The paper's released files (``<dataset>_recall.json``) are a JSON-encoded *string* holding an
object with ``recalls`` (a list: R@1 ... R@100), and for some datasets ``predictions`` and
``gt`` (ranked database indices and positives per query).

Ground truth: our predictions files carry it. For an older predictions file without it, the
caller may pass ``ground_truth``, a function of the run's ``config["dataset"]`` spec and
``config["radius"]`` returning ``(positives, query_names, db_group_size)``; this module loads
no dataset itself.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import re
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.recall import prediction_width
from mrnetvlad.evaluation.writer import RESULTS_FORMAT, RESULTS_VERSION, previous_copy

log = logging.getLogger(__name__)

#: The precision-recall keys of an entry kept in :attr:`RunResults.pr` (``docs/results.md``).
PR_KEYS = ("auc_pr", "recall_at_100_precision", "precision_at_recall", "accept_threshold", "pr_curve",
           "multi_match", "sequence")

# (dataset spec, radius or None) -> (positives, query names, db_group_size)
GroundTruthSource = Callable[[str, float | None], tuple[list[np.ndarray], list[str], int]]


@dataclass
class RunResults:
    """One run's results, from our JSON or a paper file.

    ``predictions``/``positives`` are ``None`` where the file does not carry them (the paper's
    Oxford and Pittsburgh files have recalls only).
    """

    path: Path
    source: str  # "mrnetvlad" or "paper"
    label: str
    recalls: dict[str, float]
    num_queries: int | None
    predictions: np.ndarray | list | None = None
    similarities: np.ndarray | None = None
    positives: list[np.ndarray] | None = None
    db_group_size: int = 1
    query_names: list[str] | None = None
    database_names: list[str] | None = None
    fingerprint: str | None = None  # the model identity of the run's variant (ours, when recorded)
    config: dict = field(default_factory=dict)
    intervals: dict | None = None
    dataset: str | None = None
    version: int | None = None  # None: the paper's file or an unversioned one of ours
    # precision-recall fields of the entry (auc_pr, recall_at_100_precision, pr_curve, sequence, ...)
    pr: dict = field(default_factory=dict)
    predictions_path: Path | None = None  # the predictions file the run was read with

    @property
    def files(self) -> tuple[Path, ...]:
        """The files the run was read from (results JSON, its predictions)."""
        return (self.path,) if self.predictions_path is None else (self.path, self.predictions_path)

    @property
    def has_predictions(self) -> bool:
        return self.predictions is not None and self.positives is not None

    @property
    def width(self) -> int:
        """Candidates per query in the predictions (the longest row; distinct places, the fewest
        of any row, where ``db_group_size`` > 1; 0 without predictions)."""
        return 0 if self.predictions is None else prediction_width(self.predictions, self.db_group_size)


def _paper_label(path: Path) -> tuple[str, str]:
    dataset = path.name[: -len("_recall.json")] if path.name.endswith("_recall.json") else path.stem
    parts = path.resolve().parts
    if "paper-results" in parts:
        i = len(parts) - 1 - parts[::-1].index("paper-results")
        method = "/".join(parts[i + 1 : -1])
    else:
        method = path.parent.name
    return method or path.stem, dataset


def _load_paper(path: Path, doc: dict) -> RunResults:
    rec = doc.get("recalls")
    if not isinstance(rec, list) or not rec:
        raise MRNetVLADError(f"{path}: 'recalls' must be a list of R@1..R@N values")
    recalls = {str(i + 1): float(v) for i, v in enumerate(rec)}
    preds = doc.get("predictions")
    gt = doc.get("gt")
    if (preds is None) != (gt is None):
        raise MRNetVLADError(f"{path}: has {'predictions' if gt is None else 'gt'} without the other")
    predictions = positives = None
    num_queries = None
    if preds is not None:
        if len(preds) != len(gt):
            raise MRNetVLADError(f"{path}: {len(preds)} prediction rows but {len(gt)} gt rows")
        try:
            lengths = {len(p) for p in preds}
            predictions = (
                np.asarray(preds, dtype=np.int64) if len(lengths) == 1 else [np.asarray(p, dtype=np.int64) for p in preds]
            )
            positives = [np.asarray(g, dtype=np.int64).reshape(-1) for g in gt]
        except (TypeError, ValueError, OverflowError) as err:  # NaN, null, strings, ragged rows
            raise MRNetVLADError(f"{path}: predictions and gt must be lists of integer indices ({err})") from None
        num_queries = len(preds)
    method, dataset = _paper_label(path)
    return RunResults(
        path=path,
        source="paper",
        label=f"{method} (paper)",
        recalls=recalls,
        num_queries=num_queries,
        predictions=predictions,
        positives=positives,
        db_group_size=1,  # released Tokyo predictions are already one crop per panorama
        dataset=dataset,
        config={"method": method, "dataset": dataset},
    )


def _previous_bytes(path: Path, sha256: str) -> bytes | None:
    """The bytes of ``path``'s kept copy (:func:`mrnetvlad.evaluation.writer.keep_previous`)
    when they are those of ``sha256``."""
    try:
        raw = previous_copy(path).read_bytes()
    except OSError:
        return None
    return raw if hashlib.sha256(raw).hexdigest() == sha256 else None


def load_predictions(path: str | Path, sha256: str | None = None, results: Path | None = None) -> dict:
    """Arrays of a predictions ``.npz`` (``positives`` rebuilt as a list), no pickle allowed;
    ``sha256``: the digest the ``results`` file recorded for it (another file is refused).

    Older files name ``indices`` ``predictions`` and ``query_names`` ``queries``; both are read.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
        if sha256 is not None and hashlib.sha256(raw).hexdigest() != sha256:
            raw = _previous_bytes(path, sha256)  # checked against sha256 there: hashed once either way
            if raw is None:
                raise MRNetVLADError(f"predictions file {path}: is not the one {results} was written with (its "
                                     "SHA-256 differs: another run's, or a second run wrote it meanwhile); run "
                                     "evaluate again")
            # a re-run was killed before its results: this run's predictions are kept
            log.warning("predictions file %s: replaced by a re-run that did not finish; reading the copy %s "
                        "kept of the one %s names", path, previous_copy(path).name, results)
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError as err:
        raise MRNetVLADError(f"predictions file {path}: not found") from err
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as err:
        raise MRNetVLADError(f"predictions file {path}: cannot read ({err or type(err).__name__})") from None
    if "indices" not in data and "predictions" in data:
        data["indices"] = data.pop("predictions")
    if "indices" not in data:
        raise MRNetVLADError(f"predictions file {path}: no 'indices' (or 'predictions') array")
    ind = data["indices"]
    if ind.ndim != 2 or not np.issubdtype(ind.dtype, np.integer):
        raise MRNetVLADError(f"predictions file {path}: 'indices' must be a (queries, k) array of integer database "
                             f"indices, got {ind.dtype} of shape {ind.shape}")
    if "query_names" not in data and "queries" in data:
        data["query_names"] = data.pop("queries")
    if "positives_flat" in data:
        flat, off = data.pop("positives_flat"), data.pop("positives_offsets")
        if off.ndim != 1 or off.size != len(data["indices"]) + 1 or off[-1] != flat.size:
            raise MRNetVLADError(f"predictions file {path}: positives_offsets do not match the queries")
        data["positives"] = [flat[off[i] : off[i + 1]] for i in range(off.size - 1)]
    return data


def _normalise_intervals(iv: object) -> dict | None:
    """``{"1": [lo, hi]}`` (what we write) or ``{"method":..., "recalls": {"1": [lo, hi]}}``
    -> the latter form."""
    if not isinstance(iv, dict) or not iv:
        return None
    if isinstance(iv.get("recalls"), dict):
        return iv
    bounds = {str(k): v for k, v in iv.items() if str(k).isdecimal()}
    return {"method": "bootstrap", "recalls": bounds} if bounds else None


def _load_ours(path: Path, doc: dict, label: str | None, version: int | None,
               ground_truth: GroundTruthSource | None) -> RunResults:
    if not isinstance(doc.get("recalls"), dict):
        raise MRNetVLADError(f"{path}: 'recalls' must map N to a fraction")
    for n, v in doc["recalls"].items():  # "high" was a ValueError traceback, 87.4 printed as 8740.00%
        if not re.fullmatch(r"[1-9][0-9]*", str(n)) or isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v <= 1.0:
            raise MRNetVLADError(f"{path}: recalls[{n!r}] is {v!r}, expected N >= 1 mapped to a fraction in [0, 1] "
                                 "(never percent)")
    config = doc.get("config") or {}
    dataset = doc.get("dataset") or config.get("dataset")
    if isinstance(dataset, dict):
        dataset = dataset.get("name")
    if label is None:
        label = str(doc.get("label") or doc.get("variant") or config.get("name") or path.stem)
    run = RunResults(
        path=path,
        source="mrnetvlad",
        label=label,
        recalls={str(k): float(v) for k, v in doc["recalls"].items()},
        num_queries=doc.get("num_queries"),
        config=config,
        intervals=_normalise_intervals(doc.get("intervals")),
        dataset=None if dataset is None else str(dataset),
        version=version,
        fingerprint=None if doc.get("fingerprint") is None else str(doc["fingerprint"]),
        pr={k: doc[k] for k in PR_KEYS if k in doc},
    )
    ref = doc.get("predictions_file")
    if not ref:
        return run
    pf = Path(ref)
    pf = pf if pf.is_absolute() else path.parent / pf
    data = load_predictions(pf, doc.get("predictions_sha256"), path)
    run.predictions_path = pf
    run.predictions = data["indices"]
    run.similarities = data.get("similarities")
    run.db_group_size = int(data.get("db_group_size", 1))
    if data.get("query_names") is not None:
        run.query_names = [str(s) for s in data["query_names"]]
    if data.get("database_names") is not None:
        run.database_names = [str(s) for s in data["database_names"]]
    run.positives = data.get("positives")
    if run.positives is None and ground_truth is not None and isinstance(config.get("dataset"), str):
        radius = config.get("radius")
        run.positives, names_ds, run.db_group_size = ground_truth(
            config["dataset"], None if radius is None else float(radius)
        )
        if run.query_names is not None and run.query_names != names_ds:
            raise MRNetVLADError(
                f"{pf}: its query names do not match dataset '{config['dataset']}' as loaded now"
            )
    if run.num_queries is not None and len(run.predictions) != run.num_queries:
        raise MRNetVLADError(
            f"{path}: num_queries is {run.num_queries} but {pf} has {len(run.predictions)} rows"
        )
    if run.positives is not None and len(run.positives) != len(run.predictions):
        raise MRNetVLADError(
            f"{pf}: {len(run.predictions)} prediction rows but {len(run.positives)} ground-truth rows"
        )
    return run


def _read_doc(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise MRNetVLADError(f"{path}: no such results file") from err
    except OSError as err:
        raise MRNetVLADError(f"{path}: cannot read ({err.strerror or err})") from err
    except UnicodeDecodeError:
        hint = " (a predictions file: give the results .json beside it)" if path.suffix == ".npz" else ""
        raise MRNetVLADError(f"{path}: not a results file (not UTF-8 JSON text){hint}") from None
    try:
        doc = json.loads(text)
        if isinstance(doc, str):  # the paper's files: a JSON-encoded string of JSON
            doc = json.loads(doc)
    except json.JSONDecodeError as err:
        raise MRNetVLADError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from err
    if not isinstance(doc, dict) or not ({"recalls", "variants", "cells"} & set(doc) or isinstance(doc.get("test"), dict)):
        raise MRNetVLADError(f"{path}: expected a results object with 'recalls'")
    return doc


def _version(path: Path, doc: dict) -> int | None:
    """The file's format version; ``None`` for an unversioned (older) file."""
    fmt = doc.get("format", RESULTS_FORMAT)
    if fmt != RESULTS_FORMAT:
        raise MRNetVLADError(f"{path}: 'format' is {fmt!r}, expected {RESULTS_FORMAT!r}")
    version = doc.get("version")
    if version is None:
        return None
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise MRNetVLADError(f"{path}: 'version' must be an integer >= 1, got {version!r}")
    if version > RESULTS_VERSION:
        raise MRNetVLADError(
            f"{path}: results version {version} is newer than this mrnetvlad reads (up to {RESULTS_VERSION})"
        )
    return version


def _entries(doc: dict) -> dict[str, dict] | None:
    """Named entries of a multi-run file (``variants``, a training run's ``test``, or ``cells``
    flattened to ``DATASET/LABEL``); ``None`` for a one-run file."""
    if isinstance(doc.get("variants"), dict):
        return doc["variants"]
    if isinstance(doc.get("test"), dict) and "recalls" not in doc:  # a training run's results.json: its test
        return doc["test"]
    if isinstance(doc.get("cells"), dict):
        return {f"{ds}/{label}": entry for ds, row in doc["cells"].items() if isinstance(row, dict)
                for label, entry in row.items()}
    return None


def split_variant(spec: str | Path) -> tuple[Path, str | None]:
    """``"run.json#BR+MLR"`` -> ``(Path("run.json"), "BR+MLR")``; no ``#``: variant ``None``."""
    text = str(spec)
    if "#" in text and not Path(text).exists():
        file, _, variant = text.rpartition("#")
        return Path(file), variant or None
    return Path(text), None


_SEQUENCE_RUN = re.compile(r"(?:(?P<variant>.*)/)?seq(?P<length>\d+)")


def _pick_entry(path: Path, doc: dict, variant: str | None, then: str = "") -> tuple[str | None, dict]:
    """The name (None for a one-run file) and entry of ``variant`` in one of our results files."""
    entries = _entries(doc)
    if entries is None:
        if variant is not None and variant != doc.get("variant"):  # one run: #VARIANT must name it
            held = f"variant {doc['variant']}" if doc.get("variant") else "one run of no variant"
            raise MRNetVLADError(f"{path}: holds {held}, not {variant}")
        return None, doc
    names = list(entries)
    if variant is None and len(names) == 1:
        variant = names[0]
    if variant not in entries:
        same = [n for n in names if variant is not None and n.lower() == variant.lower()]
        if len(same) != 1:
            given = f"#{variant} is not one of them; " if variant is not None else ""
            raise MRNetVLADError(f"{path}: holds variants {', '.join(names)}; {given}choose one as {path}#VARIANT{then}")
        variant = same[0]  # #br for BR: the spelling is unambiguous
    return variant, entries[variant]


def _sequence_run(path: Path, entry: dict, length: str, label: str | None, version: int | None,
                  ground_truth: GroundTruthSource | None) -> RunResults:
    """The sequence-matching run of length ``length`` recorded in a variant's ``entry``."""
    seqs = entry.get("sequence") if isinstance(entry.get("sequence"), dict) else {}
    if length not in seqs:
        held = f"sequence lengths {', '.join(seqs)}" if seqs else "no sequence runs (evaluate --sequence L)"
        raise MRNetVLADError(f"{path}: {label or 'its run'} holds {held}, not seq{length}")
    base = {k: entry.get(k) for k in ("config", "num_queries", "fingerprint", "dataset") if entry.get(k) is not None}
    name = f"{path.stem} {label or entry.get('variant') or 'run'} seq{length}"
    return _load_ours(path, {**base, **seqs[length]}, name, version, ground_truth)


def load_results(path: str | Path, variant: str | None = None,
                 ground_truth: GroundTruthSource | None = None) -> RunResults:
    """Read one run: our results JSON (with its predictions file) or a paper ``*_recall.json``.

    A file holding several variants (``{"variants": {"BR": {...}, ...}}``) needs ``variant``
    (or ``FILE#VARIANT``) unless it holds only one; a table's cells are named ``DATASET/LABEL``.
    ``VARIANT/seqL`` (``seqL`` alone in a one-variant file) is that variant's sequence-matching
    run of length L (``evaluate --sequence L``). ``ground_truth``: see the module docstring.
    """
    path, v2 = split_variant(path)
    variant = variant or v2
    doc = _read_doc(path)
    if isinstance(doc.get("recalls"), list):
        if variant is not None:
            raise MRNetVLADError(f"{path}: a paper results file holds one run, not variants; drop #{variant}")
        return _load_paper(path, doc)
    version = _version(path, doc)
    seq = None if variant is None else _SEQUENCE_RUN.fullmatch(variant)
    if seq is not None and variant not in (_entries(doc) or {}):
        name, entry = _pick_entry(path, doc, seq["variant"], f"/seq{seq['length']}")
        return _sequence_run(path, entry, seq["length"], name, version, ground_truth)
    name, entry = _pick_entry(path, doc, variant)
    return _load_ours(path, entry, None if name is None else f"{path.stem} {name}", version, ground_truth)


def load_all_results(path: str | Path, ground_truth: GroundTruthSource | None = None) -> list[RunResults]:
    """Every run in a file: each variant (or cell) of a multi-run file, else the one run."""
    path, variant = split_variant(path)
    if variant is not None:
        return [load_results(path, variant, ground_truth)]
    entries = _entries(_read_doc(path))
    if entries is not None:
        return [load_results(path, v, ground_truth) for v in entries]
    return [load_results(path, None, ground_truth)]
