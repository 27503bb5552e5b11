"""``mrnetvlad plot matches RUN.json``: the matched patch pairs of a query and its top candidate
in a re-ranked run (``evaluate --rerank``), from the run's patch file.

Each patch size's mutual nearest neighbours are drawn between the two images (at the run's base
resolution, where the centres are); RANSAC's inliers in colour (with ``scoring=rapid``, every
mutual match counts as one).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from mrnetvlad.config import parse_resize
from mrnetvlad.data.images import load_image
from mrnetvlad.data.registry import load_dataset
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.plots import plot_patch_matches
from mrnetvlad.evaluation.reader import load_results, split_variant
from mrnetvlad.io.features import read_patch_file
from mrnetvlad.io.names import common_folder, relative_names
from mrnetvlad.pipelines.patch_files import from_arrays
from mrnetvlad.pipelines.rerank_settings import RerankSettings
from mrnetvlad.retrieval.rerank import mutual_matches, ransac_inliers, size_groups


def _entry(path: Path, variant: str | None) -> dict:
    doc = json.loads(path.read_text(encoding="utf-8"))
    if "variants" in doc:
        variants = doc["variants"]
        if variant is None and len(variants) == 1:
            variant = next(iter(variants))
        if variant not in variants:
            raise MRNetVLADError(f"{path}: choose a variant as {path}#VARIANT (it holds {', '.join(variants)})")
        doc = variants[variant]
    if not isinstance(doc.get("rerank"), dict) or not doc["rerank"].get("patch_file"):
        raise MRNetVLADError(f"{path}: not a re-ranked run with a patch file (evaluate --rerank patches ... --json)")
    return doc


def plot_matches(results: str | Path, out: str | Path, query: int = 0) -> Path:
    """Draw query ``query`` of a re-ranked results file and its top candidate; returns ``out``."""
    path, variant = split_variant(str(results))
    run = load_results(str(results))  # first: its one-line errors (a missing file was a traceback)
    entry = _entry(path, variant)
    if not 0 <= query < len(run.predictions):
        raise MRNetVLADError(f"--query {query}: the run has queries 0..{len(run.predictions) - 1}")
    info = entry["rerank"]
    settings = RerankSettings(**{k: v for k, v in info["settings"].items() if k in RerankSettings.__dataclass_fields__})
    patch_path = Path(info["patch_file"])
    patch_path = patch_path if patch_path.is_absolute() else path.parent / patch_path
    pf = read_patch_file(patch_path)
    dataset = load_dataset(entry["config"]["dataset"], radius=entry["config"].get("radius"))
    root = common_folder([*dataset.queries, *dataset.database])
    q_names, db_names = relative_names(dataset.queries, root), relative_names(dataset.database, root)
    top = int(run.predictions[query, 0])
    names = (q_names[query], db_names[top])
    missing = [n for n in names if n not in pf.images]
    if missing:
        raise MRNetVLADError(f"patch file {patch_path}: has no patches of {missing[0]!r}")
    spec = settings.spec()
    cell = int(round(float(info.get("cell", 16))))
    steps = {(s, lv): float(lv * cell * st) for s, st in zip(spec.sizes, spec.strides, strict=True) for lv in spec.levels}
    qg, cg = (size_groups(from_arrays(pf.images[n]).select(spec.sizes, spec.levels), spec.sizes, steps) for n in names)
    drawn = []
    for size, a, b in zip(spec.sizes, qg, cg, strict=True):
        qi, ci = mutual_matches(a.descriptors @ b.descriptors.T)
        if settings.scoring == "ransac":
            inl = ransac_inliers(a.centres[qi], b.centres[ci], settings.threshold * a.steps[qi], settings.model,
                                 settings.iterations)
        else:
            inl = np.ones(len(qi), dtype=bool)
        drawn.append((f"size {size}", a.centres[qi], b.centres[ci], inl))
    size = parse_resize(entry["config"].get("resize"))
    images = [load_image(p) for p in (dataset.queries[query], dataset.database[top])]
    if size is not None:
        images = [im.resize(size, Image.BILINEAR) for im in images]
    correct = bool(np.isin(top, dataset.positives[query]))
    title = f"{names[0]} -> {names[1]} (re-ranked top-1, {'correct' if correct else 'wrong'})"
    return plot_patch_matches(np.asarray(images[0]), np.asarray(images[1]), drawn, out, title, correct)
