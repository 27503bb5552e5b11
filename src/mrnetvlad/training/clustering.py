"""Vocabulary initialisation: k-means on sampled, L2-normalised multi-resolution features.

The sampling is the NetVLAD reference's (Nanne/pytorch-NetVlad ``get_clusters``, the
re-implementation the paper says it trains with; the paper itself gives no sampling details):
50k local features, 100 per image from 500 randomly chosen database images, clustered with faiss
k-means (100 iterations). The paper's change is where the features come from: the *union* of
all pyramid levels (the same ``MRNetVLAD.encode_levels`` used everywhere). Here the image count
is ``ClusterConfig.max_images`` (fewer when the database is smaller) and the per-image count
``ClusterConfig.per_image``; by default (``per_image: null``) enough per image to reach
``max_descriptors`` from the chosen images, at least ``min_per_image`` (100 per image for 500 or
more images, as the reference; more from a smaller database), then at most ``max_descriptors``
of them (seeded). The layer is initialised with NetVLAD's "vladv1" rule
(:meth:`MultiResNetVLAD.init_from_clusters`). The centres and alpha can be cached in an ``.npz``.

Scale-specific vocabularies (``model.scale_clusters``, the supplementary ablation): one k-means
of ``K_l`` centres per pyramid level, on features sampled from that level alone. The sampling is
the shared one applied to each level: the same images, the per-image count from each level's
map (all of them when it has fewer positions), up to ``max_descriptors`` per level; each level's
alpha comes from its own sample. Cached as ``centroids_l`` / ``alpha_l`` per level.
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from mrnetvlad.config import check_at_least
from mrnetvlad.data.images import iter_batches, should_prefetch
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import atomic_path
from mrnetvlad.models.fingerprint import model_fingerprint
from mrnetvlad.models.netvlad import ScaleSpecificNetVLAD
from mrnetvlad.training.vocabulary_key import cache_key as vocabulary_key
from mrnetvlad.training.vocabulary_key import key_difference, same_key

log = logging.getLogger(__name__)


@dataclass
class ClusterConfig:
    """Settings of the vocabulary k-means (see the module docstring for the sampling).

    Attributes:
        max_descriptors: the most sampled features clustered (per level when scale-specific).
        min_per_image: the least features per image when ``per_image`` is not set.
        max_images: how many database images are sampled (all of them when fewer).
        per_image: features sampled per image; None: ``max(min_per_image,
            ceil(max_descriptors / images))``.
        niter: k-means iterations.
        seed: seeds the image choice, the per-image positions and the subsampling.
        batch_size: images per encoder batch.
    """

    max_descriptors: int = 50000
    min_per_image: int = 100
    max_images: int = 500
    niter: int = 100
    seed: int = 123
    batch_size: int = 8
    per_image: int | None = None

    def validate(self) -> None:
        check_at_least(self, "cluster.", max_descriptors=1, min_per_image=1, max_images=1, niter=1, batch_size=1,
                       seed=0)
        if self.per_image is not None and self.per_image < 1:
            raise MRNetVLADError(f"cluster.per_image: expected >= 1 or null, got {self.per_image}")

    def images_and_per_image(self, num_paths: int) -> tuple[int, int]:
        """How many of ``num_paths`` images are sampled, and how many features from each."""
        n_img = min(self.max_images, num_paths)
        if self.per_image is not None:
            return n_img, self.per_image
        return n_img, max(self.min_per_image, math.ceil(self.max_descriptors / max(n_img, 1)))

    def key_fields(self) -> dict:
        """The settings that identify a cached vocabulary (``per_image`` only when set, so keys
        made before it existed still match; not ``batch_size``, which batches the same features:
        a resumed ``extract --batch-size 4`` was refused its own vocabulary)."""
        fields = dict(vars(self))
        del fields["batch_size"]
        if fields["per_image"] is None:
            del fields["per_image"]
        return fields


def sample_features(levels: Sequence[torch.Tensor], per_image: int, generator: torch.Generator) -> torch.Tensor:
    """``per_image`` random L2-normalised features per image from the union of its levels.

    ``levels``: (B, D, h, w) maps of one batch. Returns (B * min(per_image, N), D) float32.
    """
    union = torch.cat([lv.flatten(2) for lv in levels], dim=2)  # (B, D, N)
    union = F.normalize(union.float(), p=2, dim=1)
    b, _, n = union.shape
    take = min(per_image, n)
    idx = torch.stack([torch.randperm(n, generator=generator)[:take] for _ in range(b)])  # (B, take)
    picked = torch.gather(union, 2, idx.unsqueeze(1).expand(-1, union.shape[1], -1))
    return picked.permute(0, 2, 1).reshape(-1, union.shape[1]).cpu()


def kmeans(features: np.ndarray, k: int, niter: int = 100, seed: int = 123) -> np.ndarray:
    """faiss k-means centres (k, d) float32 of (n, d) float32 features."""
    import faiss

    features = np.ascontiguousarray(features, dtype=np.float32)
    if features.shape[0] < k:
        raise MRNetVLADError(
            f"vocabulary: {features.shape[0]} sampled features are fewer than the {k} clusters asked; "
            "use more images or larger images"
        )
    km = faiss.Kmeans(features.shape[1], k, niter=niter, seed=seed, verbose=False, spherical=False)
    km.train(features)
    return np.asarray(km.centroids, dtype=np.float32).reshape(k, features.shape[1])


def image_level_batches(model, batch_size: int) -> Callable[[Sequence[Path]], Iterable[tuple[list[int], list[torch.Tensor]]]]:
    """The default feature source: decode images and run ``model.encode_levels`` on batches.

    The vocabulary samples the union of the levels' features; a level too small for a conv5_3
    map holds none, so it is left out (one warning naming it) rather than refused: a model whose
    descriptors need only the base level (BR, BR+SPC) then works at any image size. A
    scale-specific vocabulary needs every level (each has its own centres): there it is an error.
    """
    skip = None if _scale_specific(model) else True

    def batches(paths: Sequence[Path]):
        for idx, batch in iter_batches(paths, model.config.resize, batch_size, prefetch=should_prefetch(model.device)):
            yield idx, model.encode_levels(batch, multires=True, source=f"image {paths[idx[0]]}", skip_small=skip)

    return batches


def _scale_specific(model) -> bool:
    return isinstance(model.pool, ScaleSpecificNetVLAD)


def _init_from_file(model, data, source: str | Path) -> float | list[float]:
    """Initialise ``model``'s layer from an open vocabulary ``.npz`` (shapes checked)."""
    if "centroids" not in data and "num_levels" not in data:  # a checkpoint (.pth is a zip np.load opens)...
        raise MRNetVLADError(f"vocabulary {source}: not a vocabulary .npz (it holds no centroids); give the .npz "
                             "`cluster` or `extract` wrote (a checkpoint goes to --checkpoint)")
    if _scale_specific(model):
        if "num_levels" not in data:
            raise MRNetVLADError(f"vocabulary {source}: holds one shared vocabulary; the model has a scale-specific one "
                                 f"({model.pool.num_levels} levels)")
        n = int(data["num_levels"])
        if n != model.pool.num_levels:
            raise MRNetVLADError(f"vocabulary {source}: has {n} levels, the model {model.pool.num_levels}")
        return model.pool.init_from_level_clusters(
            [data[f"centroids_{i}"] for i in range(n)], alphas=[float(data[f"alpha_{i}"]) for i in range(n)]
        )
    if "centroids" not in data:
        raise MRNetVLADError(f"vocabulary {source}: holds a scale-specific vocabulary; the model has one shared vocabulary")
    return model.pool.init_from_clusters(data["centroids"], alpha=float(data["alpha"]))


def _say_precision(model, data, source: str | Path) -> None:
    """Say when a vocabulary fitted on features of another encoder precision is used (allowed:
    the features differ in their last bits, the centres are as good)."""
    fitted = str(data["precision"]) if "precision" in data else None  # absent: written before it was recorded
    if fitted is not None and fitted != model.precision:
        log.info("vocabulary %s: fitted on %s features, describing in %s", source, fitted, model.precision)


# What a command that describes images can do with a cache fitted on other images or settings.
DESCRIBE_HINT = ("pass it as --vocabulary to describe these images with it (without k-means settings such as "
                 "--vocabulary-seed), or delete it to fit a new one")


def load_cached_vocabulary(model, cache_file: str | Path | None, key: str,
                           hint: str = DESCRIBE_HINT) -> float | list[float] | None:
    """Initialise from ``cache_file`` if it was made with ``key``; returns alpha (None: no file).

    A cache is never replaced: one made with another key (other images or settings) or that
    cannot be read is refused with one line saying how to use it anyway or how to fit anew
    (``hint``: the command's own way, e.g. ``cluster``'s "write it to another --out").
    Shared vocabulary: ``centroids``, ``alpha``. Scale-specific: ``num_levels`` and, per level
    ``l``, ``centroids_l``, ``alpha_l`` (the alphas are returned as a list).
    """
    if cache_file is None or not Path(cache_file).is_file():
        return None
    try:
        with np.load(cache_file, allow_pickle=False) as data:
            stored = str(data["key"])
            if not same_key(stored, key):
                raise MRNetVLADError(
                    f"vocabulary cache {cache_file}: was fitted on other {key_difference(stored, key)}; it is never "
                    f"replaced: {hint}"
                )
            alpha = _init_from_file(model, data, cache_file)
            _say_precision(model, data, cache_file)
    except MRNetVLADError:
        raise
    except (OSError, KeyError, ValueError) as err:
        raise MRNetVLADError(f"vocabulary cache {cache_file}: unreadable ({type(err).__name__}); delete it to fit a "
                             "new one") from None
    log.info("vocabulary: reused %s", cache_file)
    return alpha


def load_vocabulary_file(model, path: str | Path) -> float | list[float]:
    """Use the vocabulary in ``path`` as it is (never rebuilt, never written): the way queries
    are described with the database's vocabulary. Returns alpha.

    Raises:
        MRNetVLADError: the file is missing or unreadable, or does not fit the model (number of
            clusters, feature dimension, backbone, pyramid levels of a scale-specific one).
    """
    path = Path(path)
    if not path.is_file():
        raise MRNetVLADError(f"vocabulary {path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as data:
            backbone = str(data["backbone"]) if "backbone" in data else None
            if backbone is not None and backbone != model.config.backbone:
                raise MRNetVLADError(f"vocabulary {path}: was fitted on {backbone} features, the model uses "
                                     f"{model.config.backbone} (pass --backbone {backbone})")
            stored_fp = str(data["fingerprint"]) if "fingerprint" in data else None
            alpha = _init_from_file(model, data, path)
            _say_precision(model, data, path)
    except MRNetVLADError as err:  # name the file in the layer's own "vocabulary: ..." messages
        text = str(err)
        raise MRNetVLADError(text if text.startswith(f"vocabulary {path}") else
                             f"vocabulary {path}: does not fit the model ({text.split(': ', 1)[-1]})") from None
    except (OSError, KeyError, ValueError, TypeError) as err:
        # numpy reads any non-npz file as a pickle, and talked of loading it unsafely
        why = "not a .npz file" if "pickled" in str(err) else f"{type(err).__name__}: {err}"
        raise MRNetVLADError(f"vocabulary {path}: not a readable vocabulary .npz ({why})") from None
    if stored_fp is not None and stored_fp != model_fingerprint(model):
        log.warning("vocabulary %s: fitted with other weights or settings (model %s, now %s): descriptors made now "
                    "do not match those made with it", path, stored_fp, model_fingerprint(model))
    log.info("vocabulary: %s (read only)", path)
    return alpha


def _save_cache(model, cache_file: str | Path, key: str, n_img: int, arrays: dict[str, np.ndarray]) -> None:
    """Write a vocabulary cache atomically, with the model's fingerprint and what it fits."""
    meta = {"key": np.array(key), "fingerprint": np.array(model_fingerprint(model)),
            "backbone": np.array(str(model.config.backbone)), "num_images": np.int64(n_img),
            "precision": np.array(str(model.precision))}  # the encoder's while the features were sampled
    try:
        with atomic_path(cache_file, ".npz", exclusive=True) as tmp:  # a cache is never replaced
            with open(tmp, "wb") as fh:
                np.savez(fh, **meta, **arrays)
    except FileExistsError:
        raise MRNetVLADError(f"vocabulary {cache_file}: another run wrote it while this one was fitting its own (a "
                             "cache is never replaced); run again to use it, or give another --vocabulary") from None


def build_vocabulary(
    model,
    paths: Sequence[str | Path],
    conf: ClusterConfig | None = None,
    cache_file: str | Path | None = None,
    progress: bool = True,
    keep_levels: bool = False,
    keep_budget_bytes: int = 2 * 1024**3,
    level_batches: Callable[[Sequence[Path]], Iterable[tuple[list[int], list[torch.Tensor]]]] | None = None,
    cache_key: str | None = None,
    hint: str = DESCRIBE_HINT,
) -> tuple[float | list[float], dict[int, list[torch.Tensor]]]:
    """Fit the model's vocabulary on ``paths`` (database images) and initialise its layer.

    Args:
        model: a :class:`~mrnetvlad.models.model.MRNetVLAD`.
        paths: database image paths; up to ``conf.max_images`` are sampled (seeded).
        cache_file: ``.npz`` holding the centroids and alpha (and the model fingerprint); reused
            if it was made with the same images and settings, refused if made with others (a
            cache is never replaced), written atomically when it does not exist.
        keep_levels: also return the encoded pyramid of each sampled image (as the encoder gave
            it: descriptors aggregated from it equal a second pass; while under
            ``keep_budget_bytes``) so callers can aggregate them without re-encoding.
        level_batches: where the multi-resolution features come from: a function of the chosen
            paths yielding ``(indices, levels)`` batches (default: decode + ``encode_levels``;
            training passes its frozen-prefix cache).
        cache_key: identifies the settings in the cache (default: derived from model and conf).
        hint: what the refusal of a cache fitted on other images or settings tells the user to do.

    Returns:
        ``(alpha, {image index: levels})``; for a scale-specific vocabulary alpha is the list of
        the per-level alphas.
    """
    conf = conf or ClusterConfig()
    conf.validate()
    paths = [Path(p) for p in paths]
    if not paths:
        raise MRNetVLADError("vocabulary: no images to cluster")
    key = cache_key or vocabulary_key(model, paths, conf)
    alpha = load_cached_vocabulary(model, cache_file, key, hint)
    if alpha is not None:
        return alpha, {}
    rng = np.random.default_rng(conf.seed)
    n_img, per_image = conf.images_and_per_image(len(paths))
    log.info("vocabulary: k-means on features of %d of %d images", n_img, len(paths))
    chosen = np.sort(rng.choice(len(paths), size=n_img, replace=False)) if n_img < len(paths) else np.arange(len(paths))
    generator = torch.Generator().manual_seed(conf.seed)
    source = level_batches or image_level_batches(model, conf.batch_size)
    kept: dict[int, list[torch.Tensor]] = {}
    kept_bytes = 0
    scale_specific = _scale_specific(model)
    # scale-specific: each level's k-means gets its own sample (the same per-image count from that
    # level's map, up to max_descriptors per level); shared: one sample of the union
    samples: list = [[] for _ in range(model.pool.num_levels)] if scale_specific else []
    was_training = model.training
    model.eval()
    bar = tqdm(total=n_img, desc="vocabulary features", unit="img", disable=not progress or None, leave=False)
    with torch.inference_mode(), contextlib.closing(bar):  # closed on errors too
        for idx, levels in source([paths[i] for i in chosen]):
            if scale_specific:
                if len(levels) != len(samples):
                    raise MRNetVLADError(f"vocabulary: expected {len(samples)} pyramid levels per image, got {len(levels)}")
                for bucket, lv in zip(samples, levels):
                    bucket.append(sample_features([lv], per_image, generator))
            else:
                samples.append(sample_features(levels, per_image, generator))
            # a pyramid with levels left out is kept only where descriptors leave them out too
            if keep_levels and (len(levels) == model.pyramid.num_levels or model.config.skip_small_levels):
                size = sum(lv.numel() * lv.element_size() for lv in levels)
                if kept_bytes + size <= keep_budget_bytes:
                    for j, i in enumerate(idx):
                        kept[int(chosen[i])] = [lv[j : j + 1].cpu() for lv in levels]
                    kept_bytes += size
            bar.update(len(idx))
    model.train(was_training)
    if scale_specific:
        return _fit_levels(model, samples, rng, conf, key, cache_file, n_img), kept
    descriptors = _subsample(torch.cat(samples).numpy(), conf.max_descriptors, rng)
    centroids = kmeans(descriptors, model.config.num_clusters, conf.niter, conf.seed)
    alpha = model.pool.init_from_clusters(centroids, descriptors)
    log.info("vocabulary: %d centres from %d features of %d images, alpha %.2f",
             centroids.shape[0], descriptors.shape[0], n_img, alpha)
    if cache_file is not None:
        _save_cache(model, cache_file, key, n_img, {"centroids": centroids, "alpha": np.float64(alpha)})
    return alpha, kept


def _subsample(descriptors: np.ndarray, budget: int, rng: np.random.Generator) -> np.ndarray:
    """At most ``budget`` rows of ``descriptors`` (seeded, order kept)."""
    if descriptors.shape[0] > budget:
        pick = rng.choice(descriptors.shape[0], size=budget, replace=False)
        descriptors = descriptors[np.sort(pick)]
    return descriptors


def _fit_levels(model, samples: list[list[torch.Tensor]], rng: np.random.Generator, conf: ClusterConfig, key: str,
                cache_file: str | Path | None, n_img: int) -> list[float]:
    """One k-means per pyramid level (``K_l`` centres on that level's features), per-level init."""
    pool = model.pool
    descs = [_subsample(torch.cat(bucket).numpy(), conf.max_descriptors, rng) for bucket in samples]
    cents = [kmeans(d, k, conf.niter, conf.seed) for d, k in zip(descs, pool.level_clusters)]
    alphas = pool.init_from_level_clusters(cents, descs)
    log.info("vocabulary: scale-specific %s centres from %s features of %d images, alphas %s",
             pool.level_clusters, [d.shape[0] for d in descs], n_img, ", ".join(f"{a:.2f}" for a in alphas))
    if cache_file is not None:
        arrays = {f"centroids_{i}": c for i, c in enumerate(cents)}
        arrays.update({f"alpha_{i}": np.float64(a) for i, a in enumerate(alphas)})
        _save_cache(model, cache_file, key, n_img, {"num_levels": np.int64(len(cents)), **arrays})
    return alphas
