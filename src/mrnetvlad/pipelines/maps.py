"""``mrnetvlad map build|add|query|info|verify|remove|merge|threshold``: place maps.

``build`` fits the model once on the map's images (k-means vocabulary, as ``evaluate`` does on
its database, with the same seed) unless a checkpoint is given, describes them and writes the
map (:mod:`mrnetvlad.maps`). Every other command uses the map's own model.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from mrnetvlad.config import check_variant, from_dict, parse_resize
from mrnetvlad.data.images import IMAGE_EXTENSIONS, list_images
from mrnetvlad.describe import describe_paths
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import atomic_write_text, check_writable_dir, write_json
from mrnetvlad.maps import (
    Map,
    create_map,
    map_info,
    merge_maps,
    open_map,
    read_feature_file,
    verify_map,
)
from mrnetvlad.maps.build import check_new_map
from mrnetvlad.maps.metadata import read_metadata_csv
from mrnetvlad.pipelines.common import ensure_vocabulary, make_model, seed_everything
from mrnetvlad.training.clustering import ClusterConfig

log = logging.getLogger(__name__)


@dataclass
class MapBuildConfig:
    """Settings of ``map build``."""

    variant: str = "BR"
    scales: str | None = None
    resize: str | None = "640x480"
    batch_size: int = 8
    weights: str = "auto"
    checkpoint: str | None = None
    num_clusters: int = 64
    index: str = "flat"
    index_params: dict = field(default_factory=dict)
    dtype: str = "float16"
    metadata: str | None = None
    threshold: float | None = None
    shard: str | None = None  # "i/n": this machine's part of a sharded build
    seed: int = 0
    skip_small_levels: bool = False
    backbone: str | None = None
    precision: str = "fp32"  # the encoder's: fp32, bf16, auto (bf16 where native)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)


@dataclass
class MapAddConfig:
    """Settings of ``map add``."""

    batch_size: int = 8
    metadata: str | None = None
    features: str | None = None  # an h5 feature file made by the map's model, instead of images
    precision: str | None = None  # the encoder's for new descriptors (None: the map's own)


@dataclass
class MapQueryConfig:
    """Settings of ``map query``."""

    top_k: int = 5
    batch_size: int = 8
    features: str | None = None
    precision: str | None = None  # the encoder's for new descriptors (None: the map's own)


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"i/n"`` as ``(i, n)`` with ``0 <= i < n``; None for None."""
    if text is None:
        return None
    i, sep, n = str(text).partition("/")
    try:
        i_, n_ = int(i), int(n)
    except ValueError:
        i_, n_ = -1, 0
    if not sep or not 0 <= i_ < n_:
        raise MRNetVLADError(f"shard: expected I/N with 0 <= I < N (e.g. 0/4), got {text!r}")
    return i_, n_


def shard_slice(count: int, i: int, n: int) -> slice:
    """The contiguous block of ``count`` sorted images that shard ``i`` of ``n`` describes."""
    return slice(count * i // n, count * (i + 1) // n)


def collect_images(inputs: Sequence[str | Path], image_root: Path | None = None) -> tuple[list[Path], list[str]]:
    """Image paths and their names from folders and files.

    A folder gives every image under it, named relative to it; a file is named relative to
    ``image_root`` when inside it, else by its file name.
    """
    paths: list[Path] = []
    names: list[str] = []
    for item in inputs:
        item = Path(item)
        if item.is_dir():
            found = list_images(item, recursive=True)
            paths += found
            names += [p.relative_to(item).as_posix() for p in found]
        elif item.is_file():
            if item.suffix.lower() not in IMAGE_EXTENSIONS:
                raise MRNetVLADError(f"image {item}: not an image file (expected {', '.join(IMAGE_EXTENSIONS[:3])}, ...)")
            paths.append(item)
            inside = image_root is not None and item.resolve().is_relative_to(image_root.resolve())
            names.append(item.resolve().relative_to(image_root.resolve()).as_posix() if inside else item.name)
        else:
            raise MRNetVLADError(f"image {item}: no such file or folder")
    if not paths:
        raise MRNetVLADError("no images given")
    return paths, names


def build(conf: MapBuildConfig | dict | None, images_dir: Path, out: Path, progress: bool = True) -> Map:
    """Describe every image under ``images_dir`` into a new map at ``out``."""
    conf = from_dict(MapBuildConfig, conf)
    check_variant(conf.variant)
    parse_resize(conf.resize)
    shard = parse_shard(conf.shard)
    if shard and conf.checkpoint is None:
        raise MRNetVLADError("shard: every shard must use one model; give --checkpoint (fit one with "
                             "`mrnetvlad cluster ... --checkpoint-out`)")
    if shard and conf.index != "flat":
        raise MRNetVLADError("shard: shards are exact maps; choose the index when merging (`map merge --index`)")
    images_dir, out = Path(images_dir), Path(out)
    check_new_map(out)
    check_writable_dir(out, "map")
    paths = list_images(images_dir, recursive=True)
    names = [p.relative_to(images_dir).as_posix() for p in paths]
    if shard:
        part = shard_slice(len(paths), *shard)
        paths, names = paths[part], names[part]
        if not paths:
            raise MRNetVLADError(f"shard {conf.shard}: holds no images (only {len(names)} in {images_dir})")
    metadata = read_metadata_csv(Path(conf.metadata), names) if conf.metadata else None
    seed_everything(conf.seed)  # as evaluate: random weights and k-means sampling from the seed
    model = make_model(conf.weights, conf.checkpoint, conf.scales, conf.resize, num_clusters=conf.num_clusters,
                       skip_small_levels=conf.skip_small_levels, backbone=conf.backbone, precision=conf.precision)
    seed_everything(conf.seed)
    kept = ensure_vocabulary(model, paths, None, conf.cluster, keep_levels=True, progress=progress)
    model.eval()
    desc = describe_paths(model, paths, (conf.variant,), conf.batch_size, kept, progress=progress, desc="map")
    m = create_map(out, model, conf.variant, names, desc[conf.variant], metadata, conf.index, conf.index_params,
                   conf.dtype, images_dir, {"index": shard[0], "count": shard[1]} if shard else None, conf.threshold,
                   precision=model.precision)
    log.info("map build: %d images into %s", m.count, out)
    return m


def add(conf: MapAddConfig | dict | None, map_path: Path, inputs: Sequence[Path]) -> int:
    """Append images (or an h5 feature file of the map's model) to a map; returns how many."""
    conf = from_dict(MapAddConfig, conf)
    m = open_map(map_path, precision=conf.precision)
    with m.writer():  # a second writer fails here, before any work
        if conf.features:
            if inputs:
                raise MRNetVLADError("map add: give images or --features, not both")
            names, desc = read_feature_file(Path(conf.features), m)
            metadata = read_metadata_csv(Path(conf.metadata), names) if conf.metadata else None
            return m.add(names, desc, metadata)
        paths, names = collect_images(inputs, m.image_root)
        names = m.check_new_names(names)
        metadata = read_metadata_csv(Path(conf.metadata), names) if conf.metadata else None
        return m.add(names, m.describe(paths, conf.batch_size), metadata)


def write_pairs(path: Path, results: list[dict]) -> Path:
    """hloc's pairs format: one ``QUERY_NAME MAP_NAME`` line per match."""
    lines = [f"{q['name']} {hit['name']}" for q in results for hit in q["matches"]]
    return atomic_write_text(path, "".join(line + "\n" for line in lines))


def query(conf: MapQueryConfig | dict | None, map_path: Path, inputs: Sequence[Path], json_path: Path | None = None,
          pairs_path: Path | None = None) -> dict:
    """Top matches in the map of each query image (no ground truth needed)."""
    conf = from_dict(MapQueryConfig, conf)
    if int(conf.top_k) < 1:
        raise MRNetVLADError(f"top_k: expected >= 1, got {conf.top_k}")
    for p, what in ((json_path, "results file"), (pairs_path, "pairs file")):
        if p is not None:
            check_writable_dir(Path(p), what)
    m = open_map(map_path, precision=conf.precision)
    if conf.features:
        if inputs:
            raise MRNetVLADError("map query: give images or --features, not both")
        names, desc = read_feature_file(Path(conf.features), m)
    else:
        paths, names = collect_images(inputs)
        desc = m.describe(paths, conf.batch_size)
    doc = m.document(m.match(desc, names, int(conf.top_k)), int(conf.top_k))
    if json_path is not None:
        write_json(json_path, doc)
    if pairs_path is not None:
        write_pairs(Path(pairs_path), doc["queries"])
    return doc


def info(map_path: Path) -> dict:
    """``map info``: images, model, index, sizes."""
    return map_info(open_map(map_path))


def verify(map_path: Path) -> dict:
    """``map verify``: raises (one line) unless every part of the map agrees."""
    return verify_map(Path(map_path))


def remove(map_path: Path, names: Sequence[str]) -> int:
    """``map remove``: drop images by name (all or none)."""
    if not names:
        raise MRNetVLADError("map remove: give at least one name")
    return open_map(map_path).remove(list(names))


def threshold(map_path: Path, similarity: float | None) -> float | None:
    """``map threshold``: store (None: clear) the accept threshold; returns it."""
    m = open_map(map_path)
    m.set_threshold(similarity)
    return m.threshold


def merge(parts: Sequence[Path], out: Path, index: str = "flat", index_params: dict | None = None) -> Map:
    """``map merge``: one map from shards (or maps) of one model."""
    return merge_maps(list(parts), out, index, index_params)
