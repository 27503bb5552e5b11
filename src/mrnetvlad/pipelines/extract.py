"""``mrnetvlad extract``: global descriptors of an image folder into an h5 feature file.

Resumable and kill-safe (see :mod:`mrnetvlad.io.features`): re-running skips images
already in the file and recomputes only missing batches.

The vocabulary (without a checkpoint): ``vocabulary`` names a file that, when it exists, is used
as it is (never rebuilt, never written) even though it was fitted on other images: queries are
described with the database's vocabulary that way. Otherwise k-means on these images, written
to ``vocabulary`` or the cache ``OUT.vocabulary.npz``; a cache fitted on other images is refused,
never replaced. The file records the model fingerprint of the variant, and each name is
``prefix`` + the image's path relative to ``images_dir``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mrnetvlad.config import check_variant, from_dict, parse_resize, to_dict
from mrnetvlad.data.images import list_images
from mrnetvlad.describe import KeptLevels, describe_paths
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import check_writable_dir
from mrnetvlad.io.feature_parts import PartWriter, extraction_lock, read_stamps, stamp
from mrnetvlad.io.features import check_compatible, check_prefix, read_config
from mrnetvlad.models.fingerprint import model_fingerprint
from mrnetvlad.pipelines.common import (
    ModelSettings,
    check_pyramid_fits,
    ensure_vocabulary,
    seed_everything,
)
from mrnetvlad.training.clustering import ClusterConfig, load_vocabulary_file
from mrnetvlad.training.vocabulary_key import cache_key, differs_only_in_images

log = logging.getLogger(__name__)


@dataclass
class ExtractConfig(ModelSettings):
    """Settings of ``extract``; the model's are :class:`ModelSettings`'s."""

    variant: str = "BR"
    vocabulary: str | None = None
    dtype: str = "float32"
    prefix: str = ""
    # the k-means vocabulary fitted without a checkpoint or --vocabulary (its batch_size is the extraction's)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)


def main(conf: ExtractConfig | dict | None, images_dir: Path, out: Path, progress: bool = True) -> Path:
    """Describe every image under ``images_dir`` into ``out`` (h5); returns ``out``.

    ``conf``: an :class:`ExtractConfig`, a dict of its fields, or None for the defaults."""
    conf = from_dict(ExtractConfig, conf)
    check_variant(conf.variant)
    if conf.dtype not in ("float32", "float16"):
        raise MRNetVLADError(f"dtype: expected float32 or float16, got {conf.dtype!r}")
    parse_resize(conf.resize)
    conf.validate()  # before the folder is listed (build_model checks it again, cheaply)
    check_prefix(conf.prefix)
    images_dir, out = Path(images_dir), Path(out)
    paths = list_images(images_dir, recursive=True)
    check_writable_dir(out, "feature file")
    if out.is_file():  # extract adds to it: a file in the way (an image given as --out) is refused before k-means
        read_config(out)
    with extraction_lock(out):  # before k-means: a second extract to this file is refused at once
        written, fingerprint = _extract(conf, images_dir, paths, out, progress)
    log.info("extract: wrote %d new descriptors to %s (model %s)", written, out, fingerprint)
    return out


def _extract(conf: ExtractConfig, images_dir: Path, paths: list[Path], out: Path, progress: bool) -> tuple[int, str]:
    """The locked part of :func:`main`: (descriptors written, model fingerprint)."""
    seed_everything(conf.seed)
    model = conf.build_model()
    check_pyramid_fits(model, [conf.variant])
    vocab_file = Path(conf.vocabulary) if conf.vocabulary else out.with_name(out.name + ".vocabulary.npz")
    kept = None
    if conf.checkpoint is None and conf.vocabulary and vocab_file.is_file():
        load_vocabulary_file(model, vocab_file)
    elif conf.checkpoint is None:
        cluster = replace(conf.cluster, batch_size=conf.batch_size)
        key = cache_key(model, paths, cluster)  # made once: stats every image (and hashes a random encoder)
        if not conf.vocabulary and _made_with(out, vocab_file, key):
            log.info("extract: the folder changed since %s was made; its own vocabulary %s is used as it is",
                     out.name, vocab_file.name)
            load_vocabulary_file(model, vocab_file)
        else:
            # one encoder pass per image: the vocabulary pass's maps are aggregated, not re-encoded
            # (in batches of the extraction's size: the kept maps are those a second pass would give)
            kept = ensure_vocabulary(model, paths, cache_file=vocab_file, conf=cluster, keep_levels=True, progress=progress,
                                     cache_key=key)
    names = [conf.prefix + p.relative_to(images_dir).as_posix() for p in paths]
    fingerprint = model_fingerprint(model, conf.variant)
    run_config = {
        "fingerprint": fingerprint,
        "folder": str(images_dir.resolve()),  # appending from another folder is refused (check_compatible)
        "prefix": conf.prefix,
        "variant": conf.variant,
        "model": to_dict(model.config),
        "checkpoint": str(Path(conf.checkpoint).resolve()) if conf.checkpoint else None,  # the file, from anywhere
        "vocabulary": None if conf.checkpoint else str(vocab_file.name),
        "precision": model.precision,
        "dtype": conf.dtype,
        "dim": model.descriptor_dim(conf.variant),
    }
    stamps = [stamp(p) for p in paths]
    held = {}
    if out.is_file():
        check_compatible(out, run_config)
        held = read_stamps(out)
        if any(s is None for s in held.values()):
            log.warning("feature file %s: made before image stamps were recorded, so images changed since cannot be "
                        "told; delete it to describe every image again", out)
    # an image changed since its descriptor was made is described again; one gone is dropped
    now = dict(zip(names, stamps, strict=True))
    changed = {n for n, s in held.items() if n in now and s is not None and s != now[n]}
    gone = set(held) - set(now)
    done = set(held) - changed - gone
    writer = PartWriter(out, run_config, fingerprint)
    batches = [list(range(i, min(len(paths), i + conf.batch_size))) for i in range(0, len(paths), conf.batch_size)]
    todo = [b for b, idx in enumerate(batches) if any(names[i] not in done for i in idx)
            and not writer.done(b, [names[i] for i in idx], [stamps[i] for i in idx])]
    to_describe = set(todo)
    in_parts = sum(names[i] not in done for b, idx in enumerate(batches) if b not in to_describe for i in idx)
    notes = [f"{n} {what}" for n, what in ((in_parts, "in parts of an interrupted run"),
                                           (len(changed), "changed since (described again)"),
                                           (len(gone), f"no longer in {images_dir} (dropped)")) if n]
    log.info("extract: %d images: %d described in %s, %d batches to describe%s", len(paths), len(done & set(now)),
             out.name, len(todo), "".join("; " + n for n in notes))
    dtype = np.float16 if conf.dtype == "float16" else np.float32
    bar = tqdm(total=sum(len(batches[b]) for b in todo), desc="extract", unit="img", disable=not progress or None)
    model.eval()
    try:
        _extract_batches(model, conf, writer, todo, batches, paths, names, stamps, dtype, bar, kept)
    finally:
        bar.close()  # an error message then starts on its own line
    return writer.finalise(len(batches), drop=changed | gone), fingerprint


def _made_with(out: Path, vocab_file: Path, key: str) -> bool:
    """Whether ``out`` exists and was made with its own vocabulary cache ``vocab_file`` fitted
    with the settings of ``key`` on other images (the folder changed since): its re-run then uses that
    vocabulary as it is, so that changed, added and removed images are brought up to date (a new
    vocabulary would make a new model, whose file this is not). Other settings are still refused."""
    if not (out.is_file() and vocab_file.is_file() and (read_config(out) or {}).get("vocabulary") == vocab_file.name):
        return False
    try:
        with np.load(vocab_file, allow_pickle=False) as data:
            stored = str(data["key"])
    except (OSError, KeyError, ValueError):
        return False
    return differs_only_in_images(stored, key)


def _extract_batches(model, conf: ExtractConfig, writer: PartWriter, todo: list[int], batches: list[list[int]],
                     paths: list[Path], names: list[str], stamps: list, dtype, bar, kept: KeptLevels | None = None) -> None:
    for b in todo:
        idx = batches[b]
        encoded = kept.subset(idx) if kept is not None else None
        desc = describe_paths(model, [paths[i] for i in idx], (conf.variant,), len(idx), encoded=encoded, dtype=dtype,
                              progress=False)
        writer.write(b, [names[i] for i in idx], desc[conf.variant], [stamps[i] for i in idx])
        bar.update(len(idx))
