"""Results files: writing ours atomically, reading ours and the paper's released files.

Our results JSON::

    {
      "format": "mrnetvlad-results", "version": 1,
      "recalls": {"1": 0.71, "5": 0.83, ...},          # fractions
      "num_queries": 315,
      "intervals": {"method": ..., "confidence": 0.95, "n_boot": ..., "seed": ...,
                    "recalls": {"1": [low, high], ...}},
      "config": {...},                                 # model, dataset, index, ... as given
      "predictions_file": "run.predictions.npz"        # relative to the JSON's folder
    }

The predictions ``.npz`` holds ``indices`` (Nq, k) int64 database indices best first,
``similarities`` (Nq, k) float32, the ground truth as ``positives_flat`` + ``positives_offsets``
(query ``i`` owns ``flat[offsets[i]:offsets[i+1]]``), ``db_group_size``, and optionally
``query_names`` / ``database_names``. It is read with ``allow_pickle=False``.

The paper's released files (``<dataset>_recall.json``) are a JSON-encoded *string* holding an
object with ``recalls`` (a list: R@1 ... R@100), and for some datasets ``predictions`` and
``gt``; :func:`load_results` reads both kinds into one :class:`RunResults`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import atomic_path, atomic_write_text

RESULTS_FORMAT = "mrnetvlad-results"
RESULTS_VERSION = 1


def _flatten_positives(positives: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    arrays = [np.asarray(p, dtype=np.int64).reshape(-1) for p in positives]
    offsets = np.zeros(len(arrays) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([a.size for a in arrays])
    flat = np.concatenate(arrays) if arrays else np.zeros(0, dtype=np.int64)
    return flat, offsets


def write_predictions(
    path: str | Path,
    indices: np.ndarray,
    similarities: np.ndarray | None = None,
    positives: Sequence[np.ndarray] | None = None,
    db_group_size: int = 1,
    query_names: Sequence[str] | None = None,
    database_names: Sequence[str] | None = None,
) -> Path:
    """Write per-query predictions (and the ground truth used) to an ``.npz`` atomically."""
    indices = np.asarray(indices, dtype=np.int64)
    if indices.ndim != 2:
        raise MRNetVLADError(f"predictions must be (num_queries, k), got shape {indices.shape}")
    arrays: dict[str, np.ndarray] = {"indices": indices, "db_group_size": np.int64(db_group_size)}
    if similarities is not None:
        sims = np.asarray(similarities, dtype=np.float32)
        if sims.shape != indices.shape:
            raise MRNetVLADError(f"similarities {sims.shape} do not match indices {indices.shape}")
        arrays["similarities"] = sims
    if positives is not None:
        if len(positives) != len(indices):
            raise MRNetVLADError(
                f"{len(positives)} ground-truth rows for {len(indices)} queries of predictions"
            )
        arrays["positives_flat"], arrays["positives_offsets"] = _flatten_positives(positives)
    if query_names is not None:
        if len(query_names) != len(indices):
            raise MRNetVLADError(f"{len(query_names)} query names for {len(indices)} queries")
        arrays["query_names"] = np.asarray([str(n) for n in query_names], dtype=str)
    if database_names is not None:
        arrays["database_names"] = np.asarray([str(n) for n in database_names], dtype=str)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    return Path(path)


def write_results(
    path: str | Path,
    recalls: dict[str, float],
    num_queries: int,
    config: dict | None = None,
    intervals: dict | None = None,
    predictions_file: str | Path | None = None,
    extra: dict | None = None,
) -> Path:
    """Write a results JSON atomically; ``predictions_file`` is stored relative to it."""
    path = Path(path)
    pred_ref = None
    if predictions_file is not None:
        pf = Path(predictions_file)
        try:
            pred_ref = os.path.relpath(pf.resolve(), path.resolve().parent)
        except ValueError:  # different drives on Windows
            pred_ref = str(pf.resolve())
    doc = {
        "format": RESULTS_FORMAT,
        "version": RESULTS_VERSION,
        "recalls": {str(k): float(v) for k, v in recalls.items()},
        "num_queries": int(num_queries),
        "intervals": intervals,
        "config": config or {},
        "predictions_file": pred_ref,
    }
    for k, v in (extra or {}).items():
        if k in doc:
            raise MRNetVLADError(f"results: extra key '{k}' would overwrite a standard key")
        doc[k] = v
    return atomic_write_text(path, json.dumps(doc, indent=2, sort_keys=False, allow_nan=False) + "\n")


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
    config: dict = field(default_factory=dict)
    intervals: dict | None = None
    dataset: str | None = None

    @property
    def has_predictions(self) -> bool:
        return self.predictions is not None and self.positives is not None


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


def load_predictions(path: str | Path) -> dict:
    """Arrays of a predictions ``.npz`` (``positives`` rebuilt as a list), no pickle allowed."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError as err:
        raise MRNetVLADError(f"predictions file {path}: not found") from err
    except (OSError, ValueError) as err:
        raise MRNetVLADError(f"predictions file {path}: cannot read ({err})") from err
    if "indices" not in data and "predictions" in data:
        data["indices"] = data.pop("predictions")
    if "indices" not in data:
        raise MRNetVLADError(f"predictions file {path}: no 'indices' (or 'predictions') array")
    if "positives_flat" in data:
        flat, off = data.pop("positives_flat"), data.pop("positives_offsets")
        if off.ndim != 1 or off.size != len(data["indices"]) + 1 or off[-1] != flat.size:
            raise MRNetVLADError(f"predictions file {path}: positives_offsets do not match the queries")
        data["positives"] = [flat[off[i] : off[i + 1]] for i in range(off.size - 1)]
    return data


def _normalise_intervals(iv: object) -> dict | None:
    """Accept ``{"method":..., "recalls": {"1": [lo, hi]}}`` or a bare ``{"1": [lo, hi]}``."""
    if not isinstance(iv, dict) or not iv:
        return None
    if isinstance(iv.get("recalls"), dict):
        return iv
    bounds = {str(k): v for k, v in iv.items() if str(k).isdigit()}
    return {"method": "bootstrap", "recalls": bounds} if bounds else None


def _positives_from_dataset(spec: str, radius: object, path: Path) -> tuple[list[np.ndarray], list[str], int]:
    from mrnetvlad.data.registry import load_dataset

    ds = load_dataset(spec, radius=None if radius is None else float(radius), check_images=False)
    return ds.positives, [str(q) for q in ds.queries], ds.db_group_size


def _load_ours(path: Path, doc: dict, label: str | None = None) -> RunResults:
    if not isinstance(doc["recalls"], dict):
        raise MRNetVLADError(f"{path}: 'recalls' must map N to a fraction")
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
    )
    ref = doc.get("predictions_file")
    if not ref:
        return run
    pf = Path(ref)
    pf = pf if pf.is_absolute() else path.parent / pf
    data = load_predictions(pf)
    run.predictions = data["indices"]
    run.similarities = data.get("similarities")
    run.db_group_size = int(data.get("db_group_size", 1))
    names = data.get("query_names", data.get("queries"))
    if names is not None:
        run.query_names = [str(s) for s in names]
    run.positives = data.get("positives")
    if run.positives is None and isinstance(config.get("dataset"), str):
        # Predictions written without the ground truth: rebuild it from the dataset spec.
        run.positives, names_ds, run.db_group_size = _positives_from_dataset(
            config["dataset"], config.get("radius"), path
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
    try:
        doc = json.loads(text)
        if isinstance(doc, str):  # the paper's files: a JSON-encoded string of JSON
            doc = json.loads(doc)
    except json.JSONDecodeError as err:
        raise MRNetVLADError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from err
    if not isinstance(doc, dict) or ("recalls" not in doc and "variants" not in doc):
        raise MRNetVLADError(f"{path}: expected a results object with 'recalls'")
    return doc


def split_variant(spec: str | Path) -> tuple[Path, str | None]:
    """``"run.json#BR+MLR"`` -> ``(Path("run.json"), "BR+MLR")``; no ``#``: variant ``None``."""
    text = str(spec)
    if "#" in text and not Path(text).exists():
        file, _, variant = text.rpartition("#")
        return Path(file), variant or None
    return Path(text), None


def load_results(path: str | Path, variant: str | None = None) -> RunResults:
    """Read one run: our results JSON (with its predictions file) or a paper ``*_recall.json``.

    A file holding several variants (``{"variants": {"BR": {...}, ...}}``) needs ``variant``
    (or ``FILE#VARIANT``) unless it holds only one.
    """
    path, v2 = split_variant(path)
    variant = variant or v2
    doc = _read_doc(path)
    if "variants" in doc and isinstance(doc["variants"], dict):
        names = list(doc["variants"])
        if variant is None and len(names) == 1:
            variant = names[0]
        if variant not in doc["variants"]:
            raise MRNetVLADError(
                f"{path}: holds variants {', '.join(names)}; choose one as {path}#VARIANT"
            )
        return _load_ours(path, doc["variants"][variant], label=f"{path.stem} {variant}")
    if isinstance(doc.get("recalls"), list):
        return _load_paper(path, doc)
    return _load_ours(path, doc)


def load_all_results(path: str | Path) -> list[RunResults]:
    """Every run in a file: each variant of a multi-variant file, else the one run."""
    path, variant = split_variant(path)
    if variant is not None:
        return [load_results(path, variant)]
    doc = _read_doc(path)
    if "variants" in doc and isinstance(doc["variants"], dict):
        return [load_results(path, v) for v in doc["variants"]]
    return [load_results(path)]
