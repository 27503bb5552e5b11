"""Patch descriptors of image files and the patch file that keeps them (``evaluate --rerank``).

The run's model (its encoder and vocabulary) encodes each image on the levels asked; the windows'
NetVLADs (:mod:`mrnetvlad.models.patches`) are PCA-reduced with a projection fitted on sampled
database patches. A patch file (``mrnetvlad.io.features.write_patch_file``: per image its global
descriptor beside its patches, the model fingerprint, the settings and the PCA) is read back
instead of describing again when its model and settings fit; images it lacks are described with
its PCA and the file rewritten. Describing is kill-safe: every ``PART_IMAGES`` images are written
as a part file (``CACHE.parts/``, with the PCA) before the next, a re-run reads them back and
describes only the rest, and the parts go once the patch file holds them.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from mrnetvlad.data.images import iter_batches, should_prefetch
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io.features import (
    DATASET,
    PATCH_DATASETS,
    PATCH_DTYPES,
    patch_names,
    read_patch_file,
    write_patch_file,
)
from mrnetvlad.io.locks import parts_folder_lock
from mrnetvlad.models.fingerprint import check_same_model
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.models.patches import PatchSet, PatchSpec, image_patches, patch_vlads, window_origins
from mrnetvlad.models.pyramid import PyramidSpec
from mrnetvlad.models.whitening import PCAWhitening
from mrnetvlad.pipelines.rerank_settings import RerankSettings

log = logging.getLogger(__name__)

#: Images described between two part files (``CACHE.parts/``): a killed run loses at most these.
PART_IMAGES = 256


# -- patch descriptors of image files -------------------------------------------------------------
def _encode(model: MRNetVLAD, paths: Sequence[Path], spec: PatchSpec, batch_size: int):
    """Yield (index, [level maps (1, D, h, w)]) of each image, levels in ``spec.levels`` order."""
    pyramid = PyramidSpec("stride", tuple(spec.levels))
    for idx, batch in iter_batches(list(paths), model.config.resize, batch_size, prefetch=should_prefetch(model.device)):
        with torch.inference_mode():
            levels = model.encode_levels(batch, spec=pyramid, source=f"image {paths[idx[0]]}", skip_small=False)
        for j, i in enumerate(idx):
            yield i, [lv[j:j + 1] for lv in levels]


def fit_patch_pca(model: MRNetVLAD, paths: Sequence[Path], settings: RerankSettings, batch_size: int = 8,
                  seed: int = 0) -> tuple[PCAWhitening, dict[int, list[torch.Tensor]]]:
    """PCA(-whitening) of patch descriptors sampled from ``settings.pca_images`` of ``paths``
    (evenly spaced; windows drawn uniformly per image). Returns it and those images' maps."""
    spec = settings.spec()
    n_img = min(settings.pca_images, len(paths))
    chosen = sorted({int(round(i)) for i in np.linspace(0, len(paths) - 1, n_img)})
    per_image = max(1, -(-settings.pca_samples // len(chosen)))
    rng = np.random.default_rng(seed)
    samples, kept = [], {}
    for j, maps in _encode(model, [paths[i] for i in chosen], spec, batch_size):
        kept[chosen[j]] = maps
        windows = [(li, s, st, len(window_origins(m.shape[-2], m.shape[-1], s, st)[0]))
                   for li, m in enumerate(maps) for s, st in zip(spec.sizes, spec.strides, strict=True)]
        spec.check_fits({lv: tuple(m.shape[-2:]) for lv, m in zip(spec.levels, maps, strict=True)}, str(paths[chosen[j]]))
        total = sum(w[3] for w in windows)
        pick = np.sort(rng.choice(total, size=min(per_image, total), replace=False))
        start = 0
        for li, s, st, n in windows:
            sel = pick[(pick >= start) & (pick < start + n)] - start
            if len(sel):
                with torch.inference_mode():
                    samples.append(patch_vlads(model.pool, maps[li], s, st, sel).numpy())
            start += n
    x = np.concatenate(samples)[: settings.pca_samples]
    if len(x) <= settings.dim:
        raise MRNetVLADError(f"--rerank dim={settings.dim}: the PCA needs more than {settings.dim} patch samples, the "
                             f"database gave {len(x)} (raise pca_samples / pca_images or lower dim)")
    return PCAWhitening.fit(x, settings.dim, whiten=settings.whiten).eval(), kept


def describe_patches(model: MRNetVLAD, paths: Sequence[Path], settings: RerankSettings, pca: PCAWhitening,
                     batch_size: int = 8, kept: dict[int, list[torch.Tensor]] | None = None,
                     progress: bool = True, desc: str = "patches") -> list[PatchSet]:
    """The patches of each image file (maps of ``kept`` images are not encoded again)."""
    spec, cell = settings.spec(), model.encoder.stride
    out: list[PatchSet | None] = [None] * len(paths)
    bar = tqdm(total=len(paths), desc=desc, unit="img", disable=not progress or None, leave=False)
    for i, maps in (kept or {}).items():
        out[i] = image_patches(model.pool, maps, spec, cell, pca, str(paths[i]))
        bar.update(1)
    todo = [i for i in range(len(paths)) if out[i] is None]
    for j, maps in _encode(model, [paths[i] for i in todo], spec, batch_size):
        out[todo[j]] = image_patches(model.pool, maps, spec, cell, pca, str(paths[todo[j]]))
        bar.update(1)
    bar.close()
    return [p for p in out if p is not None]


def check_model(model: MRNetVLAD) -> None:
    """Patch descriptors need the model's one shared vocabulary."""
    if model.scale_specific:
        raise MRNetVLADError("--rerank: patch descriptors need one shared vocabulary; this model has one per level")


# -- the patch file ---------------------------------------------------------------------------------
def _compatible(path: Path, stored: dict, settings: RerankSettings) -> None:
    want = settings.patch_config()
    spec = settings.spec()
    pairs = dict(zip(stored.get("sizes", []), stored.get("strides", []), strict=False))
    for s, st in zip(spec.sizes, spec.strides, strict=True):
        if s not in pairs:
            raise MRNetVLADError(f"--rerank sizes: patch size {s} is not in patch file {path} (it holds sizes "
                                 f"{stored.get('sizes')}); use those or another cache file")
        if pairs[s] != st:
            raise MRNetVLADError(f"--rerank strides: patch file {path} holds size {s} at stride {pairs[s]}, not {st}")
    missing = [lv for lv in spec.levels if lv not in stored.get("levels", [])]
    if missing:
        raise MRNetVLADError(f"--rerank levels: level {missing[0]} is not in patch file {path} (it holds levels "
                             f"{stored.get('levels')}); use those or another cache file")
    for key in ("dim", "whiten", "pca_samples", "pca_images"):
        if stored.get(key) != want[key]:
            raise MRNetVLADError(f"--rerank {key}={want[key]}: patch file {path} was made with {key}={stored.get(key)}; "
                                 "use the same or another cache file")


def pca_from_arrays(arrays: dict[str, np.ndarray]) -> PCAWhitening:
    """The patch PCA of a patch file (``PatchStore.pca``), to describe new images with it (a
    query answered online against a stored map)."""
    weight, bias = np.asarray(arrays["pca_weight"]), np.asarray(arrays["pca_bias"])
    pca = PCAWhitening(weight.shape[1], weight.shape[0])
    with torch.no_grad():
        pca.proj.weight.copy_(torch.from_numpy(weight))
        pca.proj.bias.copy_(torch.from_numpy(bias))
    return pca.eval()


def to_arrays(p: PatchSet, global_descriptor: np.ndarray | None = None) -> dict[str, np.ndarray]:
    arrays = dict(zip(PATCH_DATASETS, (p.descriptors, p.centres, p.sizes, p.levels), strict=True))
    arrays[DATASET] = global_descriptor
    return arrays


def from_arrays(data: dict[str, np.ndarray]) -> PatchSet:
    return PatchSet(*(np.asarray(data[k]) for k in PATCH_DATASETS))


def as_stored(p: PatchSet) -> PatchSet:
    """``p`` in the types a patch file stores (float16 descriptors): the run that describes
    re-ranks as every later run from its file does (6 of 111 Corridor orders differed)."""
    return PatchSet(*(np.asarray(a, dtype=PATCH_DTYPES[k]) for k, a in zip(PATCH_DATASETS, (
        p.descriptors, p.centres, p.sizes, p.levels), strict=True)))


@dataclass
class PatchStore:
    """Every image's patches by dataset-relative name, and the patch PCA."""

    patches: dict[str, PatchSet]
    pca: dict[str, np.ndarray]
    cell: int
    seconds: float = 0.0

    def bytes_per_image(self) -> float:
        """Stored bytes of the patch datasets per image (float16 descriptors, centres, sizes, levels)."""
        per = [p.descriptors.shape[0] * (p.descriptors.shape[1] * 2 + 8 + 2 + 2) for p in self.patches.values()]
        return float(np.mean(per)) if per else 0.0


def load_or_describe(settings: RerankSettings, fingerprint: str | None, names: dict[str, Path], db_names: Sequence[str],
                     model: MRNetVLAD | None, cache: Path | None, what: str, batch_size: int = 8, seed: int = 0,
                     progress: bool = True, global_descriptors: dict[str, np.ndarray] | None = None,
                     variant: str | None = None) -> PatchStore:
    """The patches of every image of ``names`` (dataset-relative name -> file): read from the
    patch file ``cache`` when it exists (same model fingerprint as ``what``, compatible
    settings; images it lacks are described with its PCA), else described with ``model``
    (PCA fitted on the database images ``db_names``) and written there. A run that may write
    the patch file holds its lock (:func:`describing_into`)."""
    with describing_into(cache, list(names)):
        t0 = time.perf_counter()
        stored: dict[str, PatchSet] = {}
        pca_arrays: dict[str, np.ndarray] = {}
        cell = model.encoder.stride if model is not None else 16  # the backbone's output stride in pixels
        parts = None if cache is None else cache.with_name(cache.name + ".parts")
        # the patch file, then the parts an interrupted run wrote (the first new one holds the PCA)
        part_files = _part_files(parts)
        for source in ([cache] if cache is not None and cache.is_file() else []) + part_files:
            pf = read_patch_file(source)
            check_same_model(pf.fingerprint, fingerprint, f"patch file {source}", what)
            _compatible(source, pf.config or {}, settings)
            if pca_arrays and pf.arrays and not all(np.array_equal(pca_arrays[k], pf.arrays[k]) for k in pca_arrays):
                raise MRNetVLADError(f"patch file {source}: made with another patch PCA than {cache}; delete {parts} "
                                     "to describe those images again")
            stored.update((n, from_arrays(d)) for n, d in pf.images.items())
            pca_arrays = pca_arrays or pf.arrays
            cell = int((pf.config or {}).get("cell", cell))
        missing = [n for n in names if n not in stored]
        config = {**settings.patch_config(), "cell": cell}
        if missing:
            if model is None:
                raise MRNetVLADError(f"patch file {cache}: has no patches of {missing[0]!r} ({len(missing)} images); "
                                     "describe them: give the model (--checkpoint, or --weights with the --vocabulary)")
            check_model(model)
            kept: dict[int, list[torch.Tensor]] = {}
            if pca_arrays:
                pca = pca_from_arrays(pca_arrays)
            else:
                db_paths = [names[n] for n in db_names]
                pca, kept_db = fit_patch_pca(model, db_paths, settings, batch_size, seed)
                index = {n: i for i, n in enumerate(missing)}
                kept = {index[db_names[i]]: maps for i, maps in kept_db.items() if db_names[i] in index}
                pca_arrays = {"pca_weight": pca.proj.weight.detach().numpy(), "pca_bias": pca.proj.bias.detach().numpy()}
            pca_on_disk = bool((cache is not None and cache.is_file()) or part_files)
            for start in range(0, len(missing), PART_IMAGES):  # kill-safe: each chunk is kept as a part file
                chunk = missing[start:start + PART_IMAGES]
                chunk_kept = {i - start: maps for i, maps in kept.items() if start <= i < start + PART_IMAGES}
                new = [as_stored(p) for p in describe_patches(model, [names[n] for n in chunk], settings, pca, batch_size,
                                                              chunk_kept, progress)]
                stored.update(zip(chunk, new, strict=True))
                if parts is not None:
                    parts.mkdir(parents=True, exist_ok=True)
                    write_patch_file(parts / f"part_{time.time_ns()}.h5", {n: to_arrays(stored[n]) for n in chunk},
                                     fingerprint or "", config, {} if pca_on_disk else pca_arrays)
                    pca_on_disk = True
        if cache is not None and (missing or part_files):
            g = global_descriptors or {}
            write_patch_file(cache, {n: to_arrays(p, g.get(n)) for n, p in stored.items()}, fingerprint or "",
                             config, pca_arrays, {"variant": variant} if variant and g else None)
            log.info("wrote patch file %s (%d images)", cache, len(stored))
        if parts is not None and parts.is_dir():
            shutil.rmtree(parts, ignore_errors=True)  # everything they held is in the patch file now
        spec = settings.spec()
        selected = {n: stored[n].select(spec.sizes, spec.levels) for n in names}
        return PatchStore(selected, pca_arrays, cell, time.perf_counter() - t0)


#: The patch files' parts folders this process holds the lock of (taken once, kept by the run).
_HELD: set[Path] = set()


@contextlib.contextmanager
def describing_into(cache: Path | None, names: Sequence[str]) -> Iterator[None]:
    """One run at a time describes into a patch file (``CACHE.parts/lock``): a second one is
    refused at once rather than racing the first for its parts. A run with nothing to write
    (no cache, or one holding every image, replaced whole by writers) takes no lock. Taken
    again inside itself (``evaluate`` takes it before describing the global descriptors, then
    :func:`load_or_describe` describes the patches), it is already held."""
    parts = None if cache is None else cache.with_name(cache.name + ".parts").absolute()
    if parts is None or parts in _HELD or (covers(cache, names) and not _part_files(parts)):
        yield
        return

    def busy(pid: str) -> str:
        return f"patch file {cache}: another run (process {pid}) is describing into it; wait for it to end, or give another cache="

    with parts_folder_lock(parts, "part_*.h5", f"patch file {cache}", busy):
        _HELD.add(parts)
        try:
            yield
        finally:
            _HELD.discard(parts)


def _part_files(parts: Path | None) -> list[Path]:
    """The part files an interrupted description left (oldest first)."""
    if parts is None or not parts.is_dir():
        return []
    return sorted(parts.glob("part_*.h5"), key=lambda p: int(p.stem.split("_")[1]))


def covers(cache: Path | None, names: Sequence[str]) -> bool:
    """Whether the patch file exists and holds every image of ``names`` (then no model is needed)."""
    if cache is None or not cache.is_file():
        return False
    return set(names) <= patch_names(cache)
