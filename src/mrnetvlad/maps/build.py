"""Creating a map directory from described images, and merging maps (or the shards of one).

A new map is assembled in a temporary folder beside the target and renamed into place at the
end, so an interrupted build leaves no map (and no half of one) at ``out``.
"""

from __future__ import annotations

import contextlib
import errno
import glob
import logging
import os
import shutil
import tempfile
import time
import uuid
from collections.abc import Sequence
from pathlib import Path

import numpy as np

import mrnetvlad.maps.store as store
from mrnetvlad import __version__
from mrnetvlad.config import check_variant, to_dict
from mrnetvlad.errors import Conflict, MRNetVLADError
from mrnetvlad.io.modes import folder_mode, like_folder
from mrnetvlad.maps.locks import file_lock
from mrnetvlad.maps.map import Map
from mrnetvlad.maps.metadata import FIELDS, check_name, check_records, check_threshold
from mrnetvlad.maps.model import load_map_model
from mrnetvlad.maps.patches import (
    PatchData,
    has_patches,
    initial_patches,
    patch_config,
    read_patches,
    read_pca,
)
from mrnetvlad.maps.sequence import sequence_thresholds
from mrnetvlad.models.checkpoint import save_checkpoint
from mrnetvlad.models.fingerprint import check_same_model, model_fingerprint
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.retrieval.search import build_index, resolve_index_config

log = logging.getLogger(__name__)


def check_new_map(out: Path) -> None:
    """Refuse to build over an existing map or a non-empty folder."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise MRNetVLADError(f"map {out}: already exists and is not empty; choose a new --out (or `mrnetvlad map add` to it)")


def check_map_settings(variant: str, dtype: str, threshold: float | None) -> None:
    """A new map's variant, storage dtype and accept threshold (checked before any image is described)."""
    check_variant(variant)
    if dtype not in store.DTYPES:
        raise MRNetVLADError(f"dtype: expected one of {', '.join(store.DTYPES)}, got {dtype!r}")
    check_threshold(threshold)


def create_map(out: str | Path, model: MRNetVLAD, variant: str, names: Sequence[str], descriptors: np.ndarray,
               metadata: Sequence[dict] | None = None, index: str = "flat", index_params: dict | None = None,
               dtype: str = "float16", image_root: str | Path | None = None, shard: dict | None = None,
               threshold: float | None = None, precision: str | None = None, patches: PatchData | None = None) -> Map:
    """Write a new map at ``out`` (atomically) and return it opened (with ``model``).

    Args:
        model: the map's model; saved inside the map as a mrnetvlad checkpoint.
        variant: the descriptor variant ``descriptors`` were made with.
        names: image names relative to the image folder (unique).
        descriptors: (N, dim) descriptors, row i of ``names[i]``.
        metadata: one dict of metadata fields (:data:`mrnetvlad.maps.metadata.FIELDS`) per image.
        index: ``flat`` (exact), ``ivfpq-refine`` or another registered index / faiss factory
            string (:mod:`mrnetvlad.retrieval.search`), trained on these descriptors.
        dtype: how descriptors are stored, ``float16`` or ``float32``.
        image_root: the folder the names are relative to (thumbnails in the service).
        shard: ``{"index": i, "count": n}`` for one part of a sharded build (``merge_maps``).
        threshold: accept threshold on the best match's similarity (None: none).
        precision: the encoder's precision the descriptors were made in (None: the model's own,
            ``model.precision``; it is what the map's queries and adds then use).
        patches: the patch store's settings, PCA and one patch set per image
            (:mod:`mrnetvlad.maps.patches`; None: the map stores no patches).
    """
    out = Path(out)
    check_map_settings(variant, dtype, threshold)
    precision = precision or getattr(model, "precision", "fp32")
    names = [check_name(n) for n in names]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise MRNetVLADError(f"name {dup!r}: given twice (names must be unique in a map)")
    descriptors = np.asarray(descriptors)
    dim = model.descriptor_dim(variant)
    if descriptors.shape != (len(names), dim):
        raise MRNetVLADError(f"descriptors of shape {tuple(descriptors.shape)}, expected ({len(names)}, {dim})")
    if not names:
        raise MRNetVLADError(f"map {out}: no images to build it from")
    metadata = check_records(metadata, len(names))
    check_new_map(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_killed_builds(out)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}{BUILD_INFIX}"))
    try:
        os.chmod(tmp, folder_mode(out.parent))  # mkdtemp makes 0700 folders; a group folder's setgid bit kept
        # the build holds the lock of the folder it fills: a killed build's folder is then known
        # as one (its lock free) and removed by the next build of the map (remove_killed_builds)
        with like_folder(tmp), file_lock(tmp):
            (tmp / BUILDING).touch()  # what says the folder is a build's, not a map someone named like one
            manifest = _write_parts(tmp, model, variant, names, descriptors, metadata, index, index_params, dtype,
                                    image_root, shard, threshold, precision, patches)
            (tmp / BUILDING).unlink()
            try:
                with contextlib.suppress(FileNotFoundError):
                    out.rmdir()  # an empty folder given as --out
                os.rename(tmp, out)
            except OSError as err:
                if err.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                    raise
                raise Conflict(f"map {out}: another build made it while this one ran; choose a new --out (this "
                               "build's map is not kept)") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return Map(out, manifest, model)


BUILD_INFIX = ".build-"  # a build fills .MAP.build-XXXXXXXX, then renames it MAP
BUILDING = "BUILDING"  # in a build's folder until just before its rename


def remove_killed_builds(out: Path) -> None:
    """Remove the folders of builds of ``out`` that were killed (SIGKILL skips their cleanup:
    a hidden folder the size of the map was left beside it). A build in progress holds its
    folder's lock, so its folder is left alone."""
    for folder in out.parent.glob(f".{glob.escape(out.name)}{BUILD_INFIX}" + "?" * 8):  # mkdtemp's 8 characters
        if not (folder / BUILDING).is_file():  # a map (or a copy of one) named like a build's folder: not ours
            continue
        try:
            with file_lock(folder):
                shutil.rmtree(folder, ignore_errors=True)
        except MRNetVLADError:  # a build that runs (Conflict), or another user's (NotPermitted)
            continue
        log.info("map %s: removed %s, left by a build that was killed", out, folder.name)


def _write_parts(root: Path, model, variant, names, descriptors, metadata, index, index_params, dtype, image_root,
                 shard, threshold, precision, patches) -> dict:
    # The writers' lock file is part of the map from the start (create_map holds it while the
    # build runs): a first `map add` that is then refused would otherwise leave it behind.
    save_checkpoint(model, root / store.MODEL)
    fingerprint = model_fingerprint(model, variant)
    patch_entry, patch_state = initial_patches(root, names, patches, fingerprint) if patches else (None, {})
    stored = np.ascontiguousarray(descriptors, dtype=store.DTYPES[dtype][0])
    desc_name = store.descriptor_file(dtype, 0)
    store.append_descriptors(root, desc_name, dtype, stored.shape[1], 0, stored)
    cfg = resolve_index_config(index, len(names), stored.shape[1], index_params)
    index_name = None
    if cfg["factory"] != "Flat":
        fidx, cfg = build_index(stored, index, index_params=index_params)
        index_name = store.index_file(0)
        store.write_index_file(root, index_name, fidx)
    con = store.connect(root, create=True)
    try:
        con.execute("BEGIN IMMEDIATE")
        store.insert_rows(con, 0, names, metadata)
        store.write_state(con, count=len(names), generation=0, descriptors=desc_name, index=index_name, index_count=len(names),
                          threshold=None if threshold is None else float(threshold), **patch_state)
        con.execute("COMMIT")
    finally:
        con.close()
    manifest = {
        "format": store.FORMAT,
        "version": store.VERSION,
        "model_fingerprint": fingerprint,
        "variant": variant,
        "dim": int(stored.shape[1]),
        "dtype": dtype,
        "model": store.MODEL,
        "model_config": to_dict(model.config),
        "precision": precision,  # the encoder's when the map was described (queries may use another)
        "index": {k: v for k, v in cfg.items() if k not in ("num_database",)},
        "image_root": str(Path(image_root).resolve()) if image_root else None,
        "shard": shard,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "build": uuid.uuid4().hex,  # which build: a rebuild at the same path within the second is another map
        "mrnetvlad": __version__,
        **({"patches": patch_entry} if patch_entry else {}),
    }
    store.write_manifest(root, manifest)
    return manifest


def open_data_only(root: Path) -> Map:
    """A map opened for its descriptors and rows, without loading its model (merging, info,
    remove, threshold, metadata: none describes an image)."""
    return Map(root, store.read_manifest(root), model=None)


def order_parts(parts: list[Map]) -> list[Map]:
    """Shards in shard order (a complete set of one sharded build), other maps as given."""
    shards = [p.manifest.get("shard") for p in parts]
    if not any(shards):
        return parts
    if not all(shards):
        plain = next(p for p, s in zip(parts, shards) if not s)
        raise MRNetVLADError(f"map {plain.root}: is not a shard, but other maps given are; merge shards alone")
    counts = {int(s["count"]) for s in shards}
    if len(counts) != 1:
        raise MRNetVLADError(f"shards: come from builds split in different numbers of parts ({sorted(counts)})")
    n = counts.pop()
    have = sorted(int(s["index"]) for s in shards)
    if have != list(range(n)):
        missing = sorted(set(range(n)) - set(have))
        what = f"shard {missing[0]}/{n} is missing" if missing else "a shard is given twice"
        raise MRNetVLADError(f"shards: {what} (got {', '.join(f'{i}/{n}' for i in have)})")
    return sorted(parts, key=lambda p: int(p.manifest["shard"]["index"]))


def merge_maps(parts: Sequence[str | Path], out: str | Path, index: str = "flat",
               index_params: dict | None = None) -> Map:
    """One map from several maps of one model (e.g. the shards of ``map build --shard i/n``)."""
    if not parts:
        raise MRNetVLADError("map merge: give at least one map")
    check_new_map(Path(out))
    maps = order_parts([open_data_only(Path(p)) for p in parts])
    first = maps[0]
    for m in maps[1:]:
        a, b = first.manifest.get("model_config", {}), m.manifest.get("model_config", {})
        differ = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
        with_settings = (f" (their models differ in {', '.join(differ)})" if differ else
                         " (their settings agree: their weights or vocabularies differ)")
        check_same_model(first.fingerprint, m.fingerprint, f"map {first.root}", f"map {m.root}{with_settings}")
    seen: dict[str, Path] = {}
    for m in maps:
        for n in m.names():
            if n in seen:
                raise MRNetVLADError(f"name {n!r}: in both map {seen[n]} and map {m.root} (names must be unique)")
            seen[n] = m.root
    patches = merged_patches(maps, Path(out))
    model = load_map_model(first.root, first.manifest)
    descriptors = np.concatenate([np.asarray(m.descriptors(), dtype=np.float32) for m in maps])
    rows = [r for m in maps for r in m.rows()]
    settings = merged_settings(maps)
    merged = create_map(out, model, first.variant, [r["name"] for r in rows], descriptors,
                        [{k: r.get(k) for k in FIELDS} for r in rows], index, index_params, settings["dtype"],
                        settings["image_root"], None, settings["threshold"], precision=settings["precision"],
                        patches=patches)
    # the parts' service uploads (thumbnails of images added over HTTP): the merged map lost them
    uploads = [(name, m.root / store.UPLOADS / name) for m in maps for name in m.names()]
    store.keep_uploads(merged.root, [(name, src) for name, src in uploads if src.is_file()])
    return merged


def merged_settings(maps: Sequence[Map]) -> dict:
    """The merged map's storage dtype, image folder, accept threshold and precision. Where the
    parts differ it is said once: float32 is kept if any part stores it (nothing rounded), no
    threshold (one part's would be applied to all), the first part's image folder and precision.
    Sequence thresholds are not carried over (said when a part has one)."""
    def values(get) -> list:
        return list(dict.fromkeys(get(m) for m in maps))

    def said(what: str, got: list, then: str) -> None:
        log.warning("map merge: the parts' %s differ (%s); %s", what, ", ".join(map(str, got)), then)

    out = {"dtype": values(lambda m: m.manifest["dtype"]), "image_root": values(lambda m: m.manifest.get("image_root")),
           "threshold": values(lambda m: m.threshold), "precision": values(lambda m: m.manifest.get("precision", "fp32"))}
    if len(out["dtype"]) > 1:
        said("descriptor dtypes", out["dtype"], "the merged map stores float32")
        out["dtype"] = ["float32"]
    if len(out["threshold"]) > 1:
        said("accept thresholds", out["threshold"], "the merged map has none (set one: mrnetvlad map threshold)")
        out["threshold"] = [None]
    if len(out["image_root"]) > 1:
        said("image folders", out["image_root"], f"thumbnails use {out['image_root'][0]} (serve --image-root)")
    if any(sequence_thresholds(m) for m in maps):
        log.warning("map merge: the parts' sequence thresholds are not carried over; set them on the merged map "
                    "(mrnetvlad map threshold --sequence L --score S)")
    if len(out["precision"]) > 1:
        said("precisions", out["precision"], f"the merged map records {out['precision'][0]} (descriptors differ "
             "slightly)")
    return {k: v[0] for k, v in out.items()}


def merged_patches(maps: Sequence[Map], out: Path) -> PatchData | None:
    """The merged map's patch store: every part's patches when all parts store them with the same
    settings and the same patch PCA (e.g. copies of one map, each added to); otherwise none, with
    a warning saying why (patches under another PCA are not comparable, and re-describing them
    needs the images)."""
    if not any(has_patches(m) for m in maps):
        return None
    why = None
    if not all(has_patches(m) for m in maps):
        why = "not every part stores patches"
    else:
        config, pca = patch_config(maps[0]), read_pca(maps[0])
        for m in maps[1:]:
            other = read_pca(m)
            if patch_config(m) != config or not all(np.array_equal(pca[k], other[k]) for k in pca):
                why = f"map {m.root} stores patches of other settings or another patch PCA than map {maps[0].root}"
                break
    if why:
        log.warning("map merge: %s, so the merged map %s stores no patches (rebuild it with `map build --patches` "
                    "to re-rank)", why, out)
        return None
    sets = []
    for m in maps:
        names = m.names()
        found = read_patches(m, names)
        sets += [found[n] for n in names]
    return PatchData(config, pca, sets)
