"""Patches of a map's images and online re-ranking: ``map build --patches``, ``map add`` to a
map with patches, ``map query --rerank patches[:KEY=VALUE,...]``.

The code of ``evaluate --rerank`` does the work: :func:`fit_patch_pca` fits the patch PCA on the
map's images when it is built, :func:`describe_patches` describes new and query images with the
map's PCA (:func:`pca_from_arrays`), and :func:`rerank_predictions` re-ranks each query's top K
(:func:`mrnetvlad.retrieval.rerank.rerank_query`). The store itself (segments, commits, verify)
is :mod:`mrnetvlad.maps.patches`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.maps.map import Map
from mrnetvlad.maps.patches import PatchData, has_patches, patch_config, read_patches, read_pca
from mrnetvlad.models.patches import PatchSet
from mrnetvlad.pipelines.patch_files import (
    PatchStore,
    check_model,
    describe_patches,
    fit_patch_pca,
    pca_from_arrays,
)
from mrnetvlad.pipelines.rerank import rerank_predictions
from mrnetvlad.pipelines.rerank_settings import RerankSettings, parse_rerank

#: The ``--rerank`` keys that decide the stored patch descriptors (``map build --patches`` takes these).
BUILD_KEYS = ("sizes", "strides", "levels", "dim", "whiten", "pca_samples", "pca_images")


def _given_keys(text: str) -> list[str]:
    """The KEY of each ``KEY=VALUE`` of a settings string (after ``patches:`` when it has one)."""
    rest = text.partition(":")[2] if text.strip().startswith("patches") else text
    return [t.partition("=")[0].strip() for t in rest.split(",") if "=" in t]


def parse_build_patches(text: str | None) -> RerankSettings:
    """``map build --patches [KEY=VALUE,...]``: the patch description keys (:data:`BUILD_KEYS`);
    a query-time key (k, scoring, ...) is refused naming where it goes."""
    text = (text or "").strip()
    for key in _given_keys(text):
        if key not in BUILD_KEYS and key in {f.name for f in dataclasses.fields(RerankSettings)}:
            raise MRNetVLADError(f"--patches {key}: a query setting, not stored in the map; give it to "
                                 f"`map query --rerank patches:{key}=...` (build keys: {', '.join(BUILD_KEYS)})")
    spec = text if text.startswith("patches") else ("patches:" + text if text else "patches")
    try:
        return parse_rerank(spec)
    except MRNetVLADError as err:
        raise MRNetVLADError(str(err).replace("--rerank", "--patches", 1)) from None


def describe_map_patches(model, paths: Sequence[Path], settings: RerankSettings, batch_size: int = 8, seed: int = 0,
                         progress: bool = True) -> PatchData:
    """A new map's patch store: the PCA fitted on its images (as ``evaluate --rerank`` fits it
    on a database) and every image's patches."""
    check_model(model)
    pca, kept = fit_patch_pca(model, list(paths), settings, batch_size, seed)
    sets = describe_patches(model, list(paths), settings, pca, batch_size, kept, progress, desc="map patches")
    arrays = {"pca_weight": pca.proj.weight.detach().numpy(), "pca_bias": pca.proj.bias.detach().numpy()}
    return PatchData({**settings.patch_config(), "cell": int(model.encoder.stride)}, arrays, sets)


def map_settings(m: Map) -> RerankSettings:
    """The description settings the map's patches were made with."""
    cfg = patch_config(m)
    return RerankSettings(sizes=list(cfg["sizes"]), strides=list(cfg["strides"]), levels=list(cfg["levels"]),
                          dim=int(cfg["dim"]), whiten=bool(cfg["whiten"]), pca_samples=int(cfg["pca_samples"]),
                          pca_images=int(cfg["pca_images"]))


def new_image_patches(m: Map, paths: Sequence[Path], batch_size: int = 8,
                      settings: RerankSettings | None = None) -> list[PatchSet] | None:
    """Patches of image files with the map's model and patch PCA (None: the map stores none)."""
    if not has_patches(m):
        return None
    check_model(m.model)
    pca = pca_from_arrays(read_pca(m))
    return describe_patches(m.model, list(paths), settings or map_settings(m), pca, batch_size, progress=False)


def query_settings(m: Map, spec: str) -> RerankSettings:
    """``--rerank patches[:KEY=VALUE,...]`` against the map's stored patches: description keys
    not given are the map's; sizes and levels given must be stored ones (a subset re-ranks with
    those only); strides, dim, whiten and the PCA sampling must be the map's."""
    # the spec as typed, checked first: errors then quote it, not the map's filled-in settings
    # (its weights are counted against the map's sizes below, not the default three)
    parse_rerank(spec, sizes_known=False)
    stored = map_settings(m)
    given = set(_given_keys(spec))
    if "cache" in given:
        raise MRNetVLADError(f"--rerank cache: map {m.root} keeps its patches itself; leave cache out")
    fill = [f"{k}={','.join(map(str, v)) if isinstance(v, list) else str(v).lower()}"
            for k in BUILD_KEYS if k not in given and k != "strides" for v in [getattr(stored, k)]]
    method, _, rest = spec.strip().partition(":")
    settings = parse_rerank(f"{method}:" + ",".join([*fill, *([rest] if rest.strip() else [])]))
    stride_of = dict(zip(stored.spec().sizes, stored.spec().strides, strict=True))
    for s in settings.sizes:
        if s not in stride_of:
            raise MRNetVLADError(f"--rerank sizes: patch size {s} is not stored in map {m.root} (it stores sizes "
                                 f"{stored.sizes})")
    if "strides" in given and list(settings.spec().strides) != [stride_of[s] for s in settings.sizes]:
        raise MRNetVLADError(f"--rerank strides={','.join(map(str, settings.strides))}: map {m.root} stores sizes "
                             f"{stored.sizes} at strides {list(stored.spec().strides)}")
    bad = [lv for lv in settings.levels if lv not in stored.levels]
    if bad:
        raise MRNetVLADError(f"--rerank levels: level {bad[0]} is not stored in map {m.root} (it stores levels "
                             f"{stored.levels})")
    for key in ("dim", "whiten", "pca_samples", "pca_images"):
        if getattr(settings, key) != getattr(stored, key):
            raise MRNetVLADError(f"--rerank {key}={getattr(settings, key)}: map {m.root} stores patches made with "
                                 f"{key}={getattr(stored, key)}")
    return dataclasses.replace(settings, strides=[stride_of[s] for s in settings.sizes])


def rerank_results(m: Map, results: list[dict], paths: Sequence[Path], settings: RerankSettings, batch_size: int = 8,
                   seed: int = 0) -> dict:
    """Re-order each query's first ``settings.k`` matches (``Map.match`` results of the images
    ``paths``) by patch matching, as ``evaluate --rerank`` does; ``accepted`` follows the new
    best match. Returns the document's ``rerank`` entry."""
    spec = settings.spec()
    q_sets = new_image_patches(m, paths, batch_size, settings)
    by_name = {n: i for i, n in enumerate(m.names())}
    wanted = sorted({hit["name"] for r in results for hit in r["matches"][: settings.k]})
    stored = {n: p.select(spec.sizes, spec.levels) for n, p in read_patches(m, wanted).items()}
    cell = int(patch_config(m)["cell"])
    db_names = m.names()
    seconds, widest = 0.0, 0
    for i, r in enumerate(results):
        k = min(settings.k, len(r["matches"]))
        widest = max(widest, k)
        if k < 2:
            continue
        key = f"\x00query {i}"  # map names hold no NUL, so no map image has this name
        patch_store = PatchStore({key: q_sets[i], **stored}, {}, cell)
        preds = np.array([[by_name[h["name"]] for h in r["matches"]]], dtype=np.int64)
        sims = np.array([[h["similarity"] for h in r["matches"]]], dtype=np.float32)
        new, _, per_query = rerank_predictions(patch_store, [key], db_names, preds, sims,
                                               dataclasses.replace(settings, k=k), seed, progress=False)
        position = {int(p): j for j, p in enumerate(preds[0])}
        r["matches"] = [r["matches"][position[int(p)]] for p in new[0]]
        seconds += per_query
        if r["accepted"] is not None:
            r["accepted"] = bool(r["matches"][0]["similarity"] >= m.threshold)
    # the k that ran (a map of 111 images re-ranks at most 111, k=500 was recorded) and every setting
    # (fusion weights were used and not recorded), as evaluate records them
    return {"method": "patches", "k": widest, "settings": settings.as_ran(widest), "sizes": list(spec.sizes),
            "levels": list(spec.levels), "scoring": settings.scoring,
            "seconds_per_query": round(seconds / max(1, len(results)), 4)}
