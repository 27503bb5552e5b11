"""Descriptor methods the evaluation can run: MR-NetVLAD, NetVLAD and the baselines.

* ``mrnetvlad`` — the model with its pyramid (default L=10); variants BR, BR+MLR, BR+SPC.
* ``netvlad`` — the same model with L=1 (training-free here: ImageNet VGG-16 + k-means
  vocabulary; trained when a checkpoint is given); ``BR+SPC`` of it is NV+SPC.
* ``gem``, ``densevlad``, ``hog``, ``cohog`` — :mod:`mrnetvlad.baselines`; one descriptor each.

Model methods are :data:`MODEL_METHODS`; baselines are those registered in
:mod:`mrnetvlad.baselines` (``register_method``). Both lists feed ``--help``, the checks and the
rows of ``mrnetvlad table``.

Every method returns ranked predictions, so they are all scored by the same code.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mrnetvlad.baselines import (
    BASELINES,
    UNAVAILABLE_METHODS,
    check_requirements,
    get_method,
    method_arguments,
    method_class,
)
from mrnetvlad.config import changed, parse_resize
from mrnetvlad.data.dataset import Dataset
from mrnetvlad.data.images import load_image
from mrnetvlad.errors import MRNetVLADError, UnusedSetting
from mrnetvlad.models.precision import check_feature_precision
from mrnetvlad.retrieval.search import check_index

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class ModelMethod:
    """A method that is the MR-NetVLAD model itself: its variants (in table order) and labels."""

    name: str
    labels: dict[str, str]  # variant -> row label of comparison tables
    help: str
    refused: dict[str, str] = field(default_factory=dict)  # variant -> why it is not offered


MODEL_METHODS: dict[str, ModelMethod] = {
    m.name: m for m in (
        ModelMethod("netvlad", {"BR": "NetVLAD (NV)", "BR+SPC": "NV + SPC"}, "L=1; with BR+SPC: NV+SPC",
                    {"BR+MLR": "netvlad has one resolution (L=1); BR+MLR would equal BR"}),
        ModelMethod("mrnetvlad", {"BR": "MR-NetVLAD BR", "BR+SPC": "MR-NetVLAD BR + SPC",
                                  "BR+MLR": "MR-NetVLAD BR + MLR"}, "the pyramid, default L=10"),
    )
}

#: The baselines by name: the live registry of :mod:`mrnetvlad.baselines` (methods registered
#: there appear here).
BASELINE_METHODS = BASELINES


def method_names() -> list[str]:
    """Every method ``evaluate`` and ``table`` accept: the baselines, then the model methods."""
    return [e.name for e in BASELINE_METHODS.values()] + list(MODEL_METHODS)


def methods_help() -> str:
    """One line naming every method (for ``--help``)."""
    model = [f"{m.name} ({m.help})" for m in reversed(MODEL_METHODS.values())]
    base = [f"{e.name} ({e.help})" if e.help else e.name for e in BASELINE_METHODS.values()]
    return ", ".join(model + base)


def table_rows() -> list[tuple[str, str, str]]:
    """Rows of the comparison table: ``(method, variant, label)`` of every registered method."""
    rows = [(e.name, "BR", e.label) for e in BASELINE_METHODS.values()]
    return rows + [(m.name, v, label) for m in MODEL_METHODS.values() for v, label in m.labels.items()]


def uses_encoder(method: str) -> bool:
    """True when ``method`` runs the model's encoder (the model methods, and baselines that pool
    its map, such as ``gem``): ``--precision`` means something to it."""
    return method in MODEL_METHODS or "encoder" in method_arguments(method)


# The model settings an evaluation of feature files does not use (they were fixed when the files were made).
FEATURE_FILE_IGNORES = ("weights", "checkpoint", "backbone", "scales", "resize", "skip_small_levels", "precision",
                        "vocabulary", "cluster")


def ignored_settings(method: str, conf=None) -> dict[str, str]:
    """The settings of an evaluation that ``method`` does not use, each with why: a run that sets
    one away from its default is refused (:func:`check_settings`) rather than run without it.
    With ``conf``, also those its ``features`` make unused (all the model's, unless ``rerank``
    must describe patches with that model)."""
    if conf is not None and getattr(conf, "features", None) and method in MODEL_METHODS and not conf.rerank:
        why = f"feature files {conf.features} hold descriptors made already"
        return dict.fromkeys(FEATURE_FILE_IGNORES, why)
    if method == "netvlad":
        return {"scales": "netvlad has one resolution (L=1)"}
    if method in MODEL_METHODS:
        return {}
    own = {"scales": f"{method} describes one resolution (no pyramid)", "vocabulary": f"{method} has no NetVLAD vocabulary",
           "cluster": f"{method} fits no NetVLAD vocabulary",
           "features": f"{method} describes the images itself (feature files hold the model's descriptors)"}
    if not method_class(method).uses_inner_product:  # it ranks the database itself: no faiss index
        own |= dict.fromkeys(("index", "index_params"), f"{method} ranks by its own similarity (no search index)")
    if uses_encoder(method):
        return own
    return own | {k: f"{method} runs no encoder" for k in ("weights", "checkpoint", "backbone", "precision")}


def check_settings(method: str, conf) -> None:
    """Refuse a setting of ``conf`` (an evaluation's config) that ``method`` would ignore; fp32 and
    auto are every method's precision (auto picks fp32 where no encoder runs)."""
    defaults = type(conf)()
    for name, why in ignored_settings(method, conf).items():
        value = getattr(conf, name)
        shown = changed(name, value, getattr(defaults, name))
        if shown is not None and not (name == "precision" and value in (None, "fp32", "auto")):
            raise UnusedSetting(name, why, shown)
    if method not in MODEL_METHODS and uses_encoder(method):  # before any work, not when the encoder first runs
        check_feature_precision(getattr(conf, "precision", None), f"{method} pools the encoder's feature map")


def check_method(method: str, variants: Sequence[str], conf=None) -> None:
    """Refuse unknown methods, variants a method does not have, settings it would ignore (with
    ``conf``), and a baseline whose optional modules are not installed (one line naming the
    install command, before any work)."""
    if method in UNAVAILABLE_METHODS:
        raise MRNetVLADError(f"method {method!r} is not available: {UNAVAILABLE_METHODS[method]}")
    if method not in method_names():
        raise MRNetVLADError(f"method: unknown {method!r}, expected one of {', '.join(method_names())}")
    model = MODEL_METHODS.get(method)
    for v in variants:
        if model is not None and v in model.refused:
            raise MRNetVLADError(f"variant: {model.refused[v]}")
    if model is None and list(variants) != ["BR"]:
        raise MRNetVLADError(f"variant: {method} has no descriptor variants (only the default)")
    if conf is not None:
        check_settings(method, conf)
    if method in BASELINE_METHODS:
        check_requirements(method)


@dataclass
class MethodOutput:
    """Descriptors (or ranked predictions for non-inner-product methods) of one variant."""

    variant: str
    queries: np.ndarray
    database: np.ndarray
    info: dict = field(default_factory=dict)
    # Set for methods matched by their own similarity (CoHOG): (indices, scores).
    ranked: tuple[np.ndarray, np.ndarray] | None = None


def load_arrays(paths: Sequence[Path], resize: Sequence[int] | None, desc: str, progress: bool) -> list[np.ndarray]:
    """uint8 RGB arrays of the images, resized to (width, height) if given."""
    from PIL import Image

    out = []
    for p in tqdm(paths, desc=desc, unit="img", disable=not progress or None, leave=False):
        img = load_image(p)
        if resize is not None and img.size != tuple(resize):
            img = img.resize(tuple(resize), Image.BILINEAR)
        out.append(np.asarray(img, dtype=np.uint8))
    return out


def run_baseline(method: str, dataset: Dataset, conf, top_k: int, progress: bool = True) -> MethodOutput:
    """Describe a dataset with a baseline (fitted on its database only) and rank if needed."""
    size = parse_resize(conf.resize)
    kwargs, used = {}, {}
    if uses_encoder(method):  # a method pooling the encoder's feature map, in the run's precision
        model = conf.build_model(scales=None, skip_small_levels=False).eval()
        kwargs = {"encoder": model.encoder_at_precision(), "normalize": model.normalize_input,
                  "conf": {"feature_dim": model.encoder.out_dim}}
        used = {"precision": model.precision}
    impl = get_method(method, **kwargs)

    def check_search(dim: int | None) -> None:  # the run's index, refused before the images it would search
        if impl.uses_inner_product and dim is not None:
            check_index(conf.index, dataset.num_database, dim, conf.index_params)

    dim = impl.known_dim()
    check_search(dim)
    t0 = time.perf_counter()
    db_imgs = load_arrays(dataset.database, size, "database images", progress)
    db = impl.fit_describe(db_imgs)
    del db_imgs
    if dim is None:  # known once fitted (DenseVLAD): still before the queries are described
        check_search(db.shape[1])
    q = impl.describe(load_arrays(dataset.queries, size, "query images", progress))
    info = {**impl.info(), **used, "describe_seconds": round(time.perf_counter() - t0, 2)}
    # as score_variant: top_k places need top_k * db_group_size database entries
    k = min(len(db), int(top_k) * int(dataset.db_group_size))
    ranked = None if impl.uses_inner_product else impl.rank(q, db, k)
    return MethodOutput("BR", q, db, info, ranked)
