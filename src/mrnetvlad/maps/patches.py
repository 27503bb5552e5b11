"""A map's patch store: every image's patch descriptors, to re-rank queries online.

A map built with ``map build --patches`` holds, beside its descriptors (``docs/maps.md``)::

    MAP/patch_pca.npz     the patch PCA (pca_weight, pca_bias; float32), fitted once on the map's images
    MAP/patches.G.h5      patch segments: the patches of the images one commit added, in the patch-file
                          format (:func:`mrnetvlad.io.features.write_patch_file`: float16 descriptors,
                          centres, window sizes, levels; the map's fingerprint and patch settings)

The manifest's ``patches`` entry holds the patch settings (sizes, strides, levels, dim, whiten,
pca_samples, pca_images, cell) and the committed state's ``patch_segments`` names the segments.
A segment is written (atomically) *before* the commit that names it, so an image's patches
become visible only with the image, and a crash leaves at most a segment no state names, which
readers ignore and the next writer deletes. ``remove`` writes one segment of the kept images
(a :data:`mrnetvlad.maps.map.REWRITE_HOOKS` hook); ``map verify`` checks the store
(:func:`verify_patches`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import mrnetvlad.maps.store as store
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import atomic_path
from mrnetvlad.io.features import PATCH_DATASETS, patch_names, read_patch_file, write_patch_file
from mrnetvlad.maps.map import REWRITE_HOOKS, Map
from mrnetvlad.models.fingerprint import check_same_model
from mrnetvlad.models.patches import PatchSet

MANIFEST_KEY = "patches"
STATE_KEY = "patch_segments"
PCA_FILE = "patch_pca.npz"
PCA_ARRAYS = ("pca_weight", "pca_bias")


@dataclass
class PatchData:
    """What a new map's patch store starts from: the settings (``RerankSettings.patch_config()``
    plus ``cell``, the backbone's stride in pixels), the PCA arrays and one patch set per image."""

    config: dict
    pca: dict[str, np.ndarray]
    patches: list[PatchSet]


def has_patches(m: Map) -> bool:
    """Whether the map stores patches (it was built with ``--patches``)."""
    return bool(m.manifest.get(MANIFEST_KEY))


def patch_config(m: Map) -> dict:
    """The map's patch settings; one line naming the fix when it has none."""
    if not has_patches(m):
        raise MRNetVLADError(f"map {m.root}: stores no patches, so it cannot re-rank; rebuild it with "
                             "`mrnetvlad map build ... --patches [KEY=VALUE,...]`")
    return dict(m.manifest[MANIFEST_KEY]["config"])


def segment_file(generation: int) -> str:
    return f"patches.{generation}.h5"


def _check_sets(names: Sequence[str], patches: Sequence[PatchSet], config: dict) -> None:
    if len(patches) != len(names):
        raise MRNetVLADError(f"patches: {len(patches)} patch sets for {len(names)} images")
    for n, p in zip(names, patches, strict=True):
        if p.descriptors.ndim != 2 or p.descriptors.shape[1] != int(config["dim"]) or not len(p):
            raise MRNetVLADError(f"patches of {n!r}: expected (N >= 1, {config['dim']}) descriptors, got "
                                 f"{tuple(p.descriptors.shape)}")
        if not np.isfinite(p.descriptors).all():
            raise MRNetVLADError(f"patches of {n!r}: hold NaN or inf")


def write_segment(root: Path, name: str, names: Sequence[str], patches: Sequence[PatchSet], fingerprint: str,
                  config: dict) -> None:
    """Write one patch segment (atomically): the patch sets of ``names``."""
    images = {n: dict(zip(PATCH_DATASETS, (p.descriptors, p.centres, p.sizes, p.levels), strict=True))
              for n, p in zip(names, patches, strict=True)}
    write_patch_file(Path(root) / name, images, fingerprint, config, {})


def initial_patches(root: Path, names: Sequence[str], data: PatchData, fingerprint: str) -> tuple[dict, dict]:
    """Write a new map's PCA and first segment into ``root``; returns its manifest entry and the
    state keys its first commit writes."""
    _check_sets(names, data.patches, data.config)
    missing = [k for k in PCA_ARRAYS if k not in data.pca]
    if missing:
        raise MRNetVLADError(f"patches: the PCA lacks {missing[0]}")
    with atomic_path(Path(root) / PCA_FILE, ".npz") as tmp:
        np.savez(tmp, **{k: np.asarray(data.pca[k], dtype=np.float32) for k in PCA_ARRAYS})
    write_segment(root, segment_file(0), names, data.patches, fingerprint, data.config)
    return {"config": dict(data.config), "pca": PCA_FILE}, {STATE_KEY: [segment_file(0)]}


def read_pca(m: Map) -> dict[str, np.ndarray]:
    """The map's patch PCA arrays (``pca_weight`` (dim, K*D), ``pca_bias`` (dim,))."""
    path = m.root / m.manifest[MANIFEST_KEY].get("pca", PCA_FILE)
    try:
        with np.load(path) as data:
            arrays = {k: np.asarray(data[k]) for k in PCA_ARRAYS}
    except (OSError, KeyError, ValueError) as err:
        raise MRNetVLADError(f"map {m.root}: its patch PCA {path.name} is missing or not readable "
                             f"({type(err).__name__})") from None
    dim = int(m.manifest[MANIFEST_KEY]["config"]["dim"])
    w, b = arrays["pca_weight"], arrays["pca_bias"]
    if w.ndim != 2 or w.shape[0] != dim or b.shape != (dim,) or not (np.isfinite(w).all() and np.isfinite(b).all()):
        raise MRNetVLADError(f"map {m.root}: its patch PCA {path.name} has shapes {w.shape} and {b.shape}, expected "
                             f"({dim}, K*D) and ({dim},) of finite values")
    return arrays


def committed_segments(m: Map) -> list[str]:
    """The patch segments the committed state names (oldest first)."""
    return list(store.read_committed(m.root, STATE_KEY, []))


def read_patches(m: Map, names: Sequence[str], segments: Sequence[str] | None = None) -> dict[str, PatchSet]:
    """The stored patch sets of ``names`` (every one must have patches), from the committed
    segments, newest first; a segment of another model is refused."""
    wanted = set(names)
    found: dict[str, PatchSet] = {}
    for seg in reversed(list(committed_segments(m) if segments is None else segments)):
        if not wanted - set(found):
            break
        path = m.root / seg
        pf = read_patch_file(path, sorted(wanted - set(found)))
        check_same_model(pf.fingerprint, m.fingerprint, f"patch segment {path}", f"map {m.root}")
        for n, d in pf.images.items():
            found[n] = PatchSet(*(np.asarray(d[k]) for k in PATCH_DATASETS))
    missing = sorted(wanted - set(found))
    if missing:
        raise MRNetVLADError(f"map {m.root}: has no stored patches of {missing[0]!r} ({len(missing)} images); "
                             "run `mrnetvlad map verify`")
    return found


def add_with_patches(m: Map, names: Sequence[str], descriptors: np.ndarray, metadata: Sequence[dict] | None,
                     patches: Sequence[PatchSet] | None) -> int:
    """Append images and, when the map stores patches, their patch sets (call inside
    :meth:`Map.writer`): the segment is written first, then named by the add's commit."""
    if not has_patches(m):
        if patches is not None:
            raise MRNetVLADError(f"map {m.root}: stores no patches; add the images without them")
        return m.add(names, descriptors, metadata)
    if patches is None:
        raise MRNetVLADError(f"map {m.root}: stores patches; the new images need theirs (describe them from images, "
                             "not --features)")
    names = m.check_new_names(names)
    if not names:
        return 0
    config = patch_config(m)
    _check_sets(names, patches, config)
    seg = segment_file(m.generation + 1)
    write_segment(m.root, seg, names, patches, m.fingerprint, config)
    return m.add(names, descriptors, metadata, state={STATE_KEY: [*committed_segments(m), seg]})


def _rewrite_segments(m: Map, keep: list[int], generation: int) -> dict:
    """The rewrite hook: one segment of the kept images' patches, named by the rewrite's commit."""
    if not has_patches(m):
        return {}
    rows = m.rows()
    names = [rows[i]["name"] for i in keep]
    if not names:
        return {STATE_KEY: []}
    found = read_patches(m, names)
    seg = segment_file(generation)
    write_segment(m.root, seg, names, [found[n] for n in names], m.fingerprint, patch_config(m))
    return {STATE_KEY: [seg]}


REWRITE_HOOKS.append(_rewrite_segments)


def verify_patches(m: Map) -> dict:
    """Check the patch store agrees with the map: the PCA fits the model, every image has patches
    in exactly one committed segment (of the map's model and settings, float16, finite), no
    segment holds an image the map lacks. Returns counts for ``map verify`` ({} without patches)."""
    if not has_patches(m):
        return {}
    config = patch_config(m)
    pca = read_pca(m)
    if m.model is not None and pca["pca_weight"].shape[1] != m.model.pool.output_dim:
        raise MRNetVLADError(f"map {m.root}: its patch PCA expects {pca['pca_weight'].shape[1]}-dim patches, the "
                             f"model's vocabulary gives {m.model.pool.output_dim}")
    segments = committed_segments(m)
    names, seen = set(m.names()), {}
    for seg in segments:
        path = m.root / seg
        if not path.is_file():
            raise MRNetVLADError(f"map {m.root}: patch segment {seg} named by the committed state is missing")
        listed = patch_names(path)
        twice = sorted(listed & set(seen))
        extra = sorted(listed - names)
        if twice or extra:
            what = f"repeats the patches of {twice[0]!r} (also in {seen[twice[0]]})" if twice else \
                f"holds patches of {extra[0]!r}, which is not in the map"
            raise MRNetVLADError(f"map {m.root}: patch segment {seg} {what}")
        pf = read_patch_file(path, sorted(listed))
        check_same_model(pf.fingerprint, m.fingerprint, f"patch segment {path}", f"map {m.root}")
        if (pf.config or {}) != config:
            raise MRNetVLADError(f"map {m.root}: patch segment {seg} was made with settings {pf.config}, the map's are "
                                 f"{config}")
        for n, d in pf.images.items():
            desc = d[PATCH_DATASETS[0]]
            if desc.dtype != np.float16 or desc.ndim != 2 or desc.shape[1] != int(config["dim"]):
                raise MRNetVLADError(f"map {m.root}: patches of {n!r} in {seg} are {desc.dtype} {desc.shape}, "
                                     f"expected float16 (N, {config['dim']})")
            if not (np.isfinite(desc.astype(np.float32)).all() and np.isfinite(d[PATCH_DATASETS[1]]).all()):
                raise MRNetVLADError(f"map {m.root}: patches of {n!r} in {seg} hold NaN or inf")
            seen[n] = seg
    missing = sorted(names - set(seen))
    if missing:
        raise MRNetVLADError(f"map {m.root}: image {missing[0]!r} has no patches in the committed segments "
                             f"({len(missing)} images)")
    orphans = [p.name for p in m.root.glob("patches.*.h5") if p.name not in segments]
    return {"patch_images": len(seen), "patch_segments": len(segments), "uncommitted_patch_files": len(orphans)}


def patch_bytes(m: Map) -> int:
    """Bytes of the committed patch segments and the PCA."""
    if not has_patches(m):
        return 0
    files = [m.root / s for s in committed_segments(m)] + [m.root / m.manifest[MANIFEST_KEY].get("pca", PCA_FILE)]
    return sum(p.stat().st_size for p in files if p.is_file())
