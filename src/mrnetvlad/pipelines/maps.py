"""``mrnetvlad map build|add|query|info|verify|remove|merge|threshold``: place maps.

``build`` fits the model once on the map's images (k-means vocabulary, as ``evaluate`` does on
its database, with the same seed) unless a checkpoint is given, describes them and writes the
map (:mod:`mrnetvlad.maps`). Every other command uses the map's own model.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from mrnetvlad.config import check_at_least, from_dict, parse_resize
from mrnetvlad.data.images import IMAGE_EXTENSIONS, list_images
from mrnetvlad.describe import describe_paths
from mrnetvlad.errors import MRNetVLADError, UnusedSetting
from mrnetvlad.evaluation.sequence import DEFAULT_METHOD, DEFAULT_WINDOW, check_sequence_asked
from mrnetvlad.io import (
    atomic_write_text,
    check_distinct_outputs,
    check_not_input,
    check_writable_dir,
    write_json,
)
from mrnetvlad.io.features import check_prefix
from mrnetvlad.io.names import common_folder, natural_key, numbered, relative_names
from mrnetvlad.io.pairs import format_pairs
from mrnetvlad.maps import (
    Map,
    create_map,
    map_info,
    merge_maps,
    open_map,
    read_feature_file,
    verify_map,
)
from mrnetvlad.maps.build import check_map_settings, check_new_map, open_data_only
from mrnetvlad.maps.metadata import FIELDS, read_metadata_csv, read_metadata_table
from mrnetvlad.maps.patches import add_with_patches, has_patches
from mrnetvlad.maps.sequence import (
    SequenceSettings,
    check_sequence,
    sequence_match,
    sequence_threshold,
    set_sequence_threshold,
)
from mrnetvlad.pipelines.common import (
    ModelSettings,
    check_pyramid_fits,
    ensure_vocabulary,
    seed_everything,
)
from mrnetvlad.pipelines.map_patches import (
    describe_map_patches,
    new_image_patches,
    parse_build_patches,
    query_settings,
    rerank_results,
)
from mrnetvlad.pipelines.rerank_settings import RerankSettings
from mrnetvlad.retrieval.search import check_index
from mrnetvlad.training.clustering import ClusterConfig

log = logging.getLogger(__name__)


@dataclass
class MapBuildConfig(ModelSettings):
    """Settings of ``map build``; the model's are :class:`ModelSettings`'s."""

    variant: str = "BR"
    num_clusters: int = 64
    index: str = "flat"
    index_params: dict = field(default_factory=dict)
    dtype: str = "float16"
    metadata: str | None = None
    threshold: float | None = None
    shard: str | None = None  # "i/n": this machine's part of a sharded build
    patches: str | None = None  # store patch descriptors ("KEY=VALUE,..." of the --rerank description keys)
    frame_order: str = "given"  # the order the images are stored in: given (sorted by path) | name (FRAME_ORDERS)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)

    def validate(self) -> None:
        super().validate()
        check_frame_order(self.frame_order)
        if self.precision == "int8":  # the map was built, then every query and add failed: no graph in it
            raise MRNetVLADError("precision: a map describes with the model.pth it keeps, and keeps no int8 graph "
                                 "(its queries and adds would fail); build it with fp32, bf16 or auto")


@dataclass
class MapAddConfig:
    """Settings of ``map add``."""

    batch_size: int = 8
    metadata: str | None = None
    features: str | None = None  # an h5 feature file made by the map's model, instead of images
    precision: str | None = None  # the encoder's for new descriptors (None: the map's own)
    # prepended to every new name ("night/" keeps a second traverse's 0001.jpg apart from the map's)
    prefix: str = ""
    frame_order: str = "given"  # the order new images are appended in (FRAME_ORDERS)

    def validate(self) -> None:
        check_at_least(self, batch_size=1)
        check_prefix(self.prefix)
        check_frame_order(self.frame_order)


@dataclass
class MapQueryConfig:
    """Settings of ``map query``."""

    top_k: int = 5
    batch_size: int = 8
    features: str | None = None
    precision: str | None = None  # the encoder's for new descriptors (None: the map's own)
    sequence: int | None = None  # match the last L frames of the stream (None: single frames)
    seq_method: str = DEFAULT_METHOD
    velocities: list[float] | None = None  # None: the method's own
    seq_window: int = DEFAULT_WINDOW
    frame_order: str = "given"  # the stream's order: given | name (FRAME_ORDERS)
    rerank: str | None = None  # "patches[:KEY=VALUE,...]": re-rank the top K by the map's patches
    seed: int = 0  # RANSAC's

    def validate(self) -> None:
        check_at_least(self, top_k=1, batch_size=1, seed=0)
        check_frame_order(self.frame_order)


#: How the query images are ordered into a stream: as given (a folder's images sorted by path),
#: or by name with digit runs compared as numbers (``f2`` before ``f10``).
FRAME_ORDERS: dict[str, Callable[[Sequence[str]], list[int]]] = {
    "given": lambda names: list(range(len(names))),
    "name": lambda names: sorted(range(len(names)), key=lambda i: natural_key(names[i])),
}


def check_frame_order(order: str) -> None:
    if order not in FRAME_ORDERS:
        raise MRNetVLADError(f"frame_order: unknown {order!r}, expected one of {', '.join(FRAME_ORDERS)}")


def in_frame_order(order: str, paths: Sequence[Path], names: Sequence[str]) -> tuple[list[Path], list[str]]:
    """``paths`` and ``names`` in ``FRAME_ORDERS[order]`` of the names."""
    idx = FRAME_ORDERS[order](names)
    return [paths[i] for i in idx], [names[i] for i in idx]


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
    conf.validate()
    check_map_settings(conf.variant, conf.dtype, conf.threshold)
    parse_resize(conf.resize)
    shard = parse_shard(conf.shard)
    if shard and conf.checkpoint is None:
        raise MRNetVLADError("shard: every shard must use one model; give --checkpoint (fit one with "
                             "`mrnetvlad cluster ... --checkpoint-out`)")
    if shard and conf.index != "flat":
        raise MRNetVLADError("shard: shards are exact maps; choose the index when merging (`map merge --index`)")
    patch_settings = None if conf.patches is None else parse_build_patches(conf.patches)
    if shard and patch_settings:
        raise MRNetVLADError("patches: a sharded build cannot store patches (each shard would fit its own patch PCA)")
    images_dir, out = Path(images_dir), Path(out)
    check_new_map(out)
    check_writable_dir(out, "map", folder=True)
    paths = list_images(images_dir, recursive=True)
    paths, names = in_frame_order(conf.frame_order, paths, [p.relative_to(images_dir).as_posix() for p in paths])
    # the whole folder's CSV serves every shard: rows are checked against all its images (a misspelt
    # name is still refused), each shard keeps its own (a row of another shard's image was refused)
    metadata = read_metadata_csv(Path(conf.metadata), names) if conf.metadata else None
    if shard:
        total, part = len(paths), shard_slice(len(paths), *shard)
        paths, names, metadata = paths[part], names[part], metadata[part] if metadata else None
        if not paths:
            raise MRNetVLADError(f"shard {conf.shard}: holds no images (only {total} in {images_dir})")
    seed_everything(conf.seed)  # as evaluate: random weights from the seed (the vocabulary has conf.cluster.seed)
    model = conf.build_model(num_clusters=conf.num_clusters)
    check_index(conf.index, len(paths), model.descriptor_dim(conf.variant), conf.index_params)  # before any work
    check_pyramid_fits(model, [conf.variant])
    seed_everything(conf.seed)
    kept = ensure_vocabulary(model, paths, None, conf.cluster, keep_levels=True, progress=progress)
    model.eval()
    desc = describe_paths(model, paths, (conf.variant,), conf.batch_size, kept, progress=progress, desc="map")
    del kept
    patches = None if patch_settings is None else describe_map_patches(model, paths, patch_settings, conf.batch_size,
                                                                       conf.seed, progress)
    m = create_map(out, model, conf.variant, names, desc[conf.variant], metadata, conf.index, conf.index_params,
                   conf.dtype, images_dir, {"index": shard[0], "count": shard[1]} if shard else None, conf.threshold,
                   precision=model.precision, patches=patches)
    log.info("map build: %d images into %s", m.count, out)
    return m


def check_features_precision(conf: MapAddConfig | MapQueryConfig) -> None:
    """A feature file's descriptors were made already: a ``precision`` beside it is refused, not dropped."""
    if conf.features and conf.precision is not None:
        raise UnusedSetting("precision", f"feature file {conf.features} holds descriptors made already",
                            f"--precision {conf.precision}")


def add(conf: MapAddConfig | dict | None, map_path: Path, inputs: Sequence[Path]) -> int:
    """Append images (or an h5 feature file of the map's model) to a map; returns how many."""
    conf = from_dict(MapAddConfig, conf)
    conf.validate()
    check_features_precision(conf)
    m = open_map(map_path, precision=conf.precision)
    with m.writer():  # a second writer fails here, before any work
        if conf.features:
            if inputs:
                raise MRNetVLADError("map add: give images or --features, not both")
            if has_patches(m):
                raise MRNetVLADError(f"map add --features: map {map_path} stores patches, which are described from "
                                     "images; add the images instead")
            names, desc = read_feature_file(Path(conf.features), m)
            names = [conf.prefix + n for n in names]
            metadata = read_metadata_csv(Path(conf.metadata), names) if conf.metadata else None
            return m.add(names, desc, metadata)
        paths, names = in_frame_order(conf.frame_order, *collect_images(inputs, m.image_root))
        names = m.check_new_names([conf.prefix + n for n in names])
        metadata = read_metadata_csv(Path(conf.metadata), names) if conf.metadata else None
        return add_images(m, paths, names, metadata, conf.batch_size)


def add_images(m: Map, paths: Sequence[Path], names: Sequence[str], metadata: Sequence[dict] | None = None,
               batch_size: int = 8) -> int:
    """Describe image files with the map's model, and their patches when the map stores them, and
    append them (call inside :meth:`Map.writer`): ``map add`` and the service's ``/add``."""
    names = m.check_new_names(names)
    desc = m.describe(paths, batch_size)
    return add_with_patches(m, names, desc, metadata, new_image_patches(m, paths, batch_size))


def match_document(m: Map, desc, names: Sequence[str], paths: Sequence[Path], top_k: int,
                   rerank: RerankSettings | None = None, batch_size: int = 8, seed: int = 0) -> dict:
    """The single-frame query document of ``map query`` and the service's ``/query``: each
    query's top ``top_k``, first re-ranked by the map's patches when ``rerank`` is given
    (:func:`query_settings` of ``patches[:KEY=VALUE,...]``; then ``paths`` are the query images
    their patches come from)."""
    if rerank is None:
        return m.document(m.match(desc, names, top_k), top_k)
    results = m.match(desc, names, max(top_k, rerank.k))
    entry = rerank_results(m, results, paths, rerank, batch_size, seed)
    for r in results:
        r["matches"] = r["matches"][:top_k]
    return {**m.document(results, top_k), "rerank": entry}


def query(conf: MapQueryConfig | dict | None, map_path: Path, inputs: Sequence[Path], json_path: Path | None = None,
          pairs_path: Path | None = None) -> dict:
    """Top matches in the map of each query image (no ground truth needed)."""
    conf = from_dict(MapQueryConfig, conf)
    conf.validate()
    check_sequence_asked(conf.sequence, conf.seq_method, conf.velocities, conf.seq_window)
    check_distinct_outputs({"--json": json_path, "--pairs": pairs_path})
    for p, what, flag in ((json_path, "results file", "--json"), (pairs_path, "pairs file", "--pairs")):
        if p is not None:
            check_writable_dir(Path(p), what)
            check_not_input(Path(p), [*inputs, conf.features], flag, folders=(Path(map_path),))
    if conf.sequence is not None and conf.rerank:
        raise MRNetVLADError("map query: --sequence and --rerank do not combine (re-ranking orders single-frame "
                             "matches); choose one")
    if conf.rerank and conf.features:
        raise MRNetVLADError("map query --rerank: needs the query images (their patches are described from them), "
                             "not --features")
    check_features_precision(conf)
    m = open_map(map_path, precision=conf.precision)
    seq = None
    if conf.sequence is not None:
        seq = check_sequence(m, SequenceSettings(conf.sequence, conf.seq_method,
                                                 None if conf.velocities is None else tuple(conf.velocities),
                                                 conf.seq_window))
    rerank = query_settings(m, conf.rerank) if conf.rerank else None  # refused before anything is described
    if conf.features:
        if inputs:
            raise MRNetVLADError("map query: give images or --features, not both")
        names, desc = read_feature_file(Path(conf.features), m)
        order = FRAME_ORDERS[conf.frame_order](names)  # the stream's order
        names, desc, paths = [names[i] for i in order], desc[order], []
    else:
        paths, names = collect_images(inputs)
        if len(set(names)) < len(names):  # q/0001.jpg and ref/0001.jpg were both "0001.jpg" in the results
            names = relative_names(paths)
            log.info("map query: query file names repeat; named relative to %s", common_folder(paths))
        paths, names = in_frame_order(conf.frame_order, paths, names)
        desc = m.describe(paths, conf.batch_size)
    # one file given twice: NAME#2 in the results, as the service names it; the pairs keep file names
    file_names, names = names, numbered(names)
    top_k = int(conf.top_k)
    if seq is not None:
        results, entry = sequence_match(m, desc, names, seq, top_k)
        doc = {**m.document(results, top_k), "sequence": {**entry, "frame_order": conf.frame_order}}
    else:
        doc = match_document(m, desc, names, paths, top_k, rerank, conf.batch_size, conf.seed)
    # hloc's pairs, one `QUERY MATCH` line per match: made (names checked) before anything is written
    pairs = None if pairs_path is None else format_pairs(
        [(file_names[i], hit["name"], hit["similarity"]) for i, q in enumerate(doc["queries"]) for hit in q["matches"]],
        "hloc")
    if json_path is not None:
        write_json(json_path, doc)
    if pairs is not None:
        atomic_write_text(pairs_path, pairs)
    return doc


def info(map_path: Path) -> dict:
    """``map info``: images, model, index, sizes."""
    return map_info(open_data_only(Path(map_path)))


def verify(map_path: Path) -> dict:
    """``map verify``: raises (one line) unless every part of the map agrees."""
    return verify_map(Path(map_path))


def remove(map_path: Path, names: Sequence[str]) -> int:
    """``map remove``: drop images by name (all or none)."""
    if not names:
        raise MRNetVLADError("map remove: give at least one name")
    return open_data_only(Path(map_path)).remove(list(names))


def set_metadata(map_path: Path, csv_path: Path) -> tuple[list[str], int]:
    """``map metadata``: set the metadata of images already in the map from a CSV with a ``name``
    column (the fields in its header; an empty cell clears one; other fields stay). Returns the
    fields set and how many images changed."""
    m = open_data_only(Path(map_path))  # SQLite only: the model is not loaded
    columns, records = read_metadata_table(Path(csv_path), m.names(), among=f"the images of map {map_path}")
    if not columns:
        raise MRNetVLADError(f"metadata {csv_path}: no metadata column beside 'name' (expected any of {', '.join(FIELDS)})")
    if not records:
        raise MRNetVLADError(f"metadata {csv_path}: lists no image")
    return columns, m.set_metadata({name: {c: fields.get(c) for c in columns} for name, fields in records.items()})


def threshold(map_path: Path, similarity: float | None, sequence: SequenceSettings | None = None) -> float | None:
    """``map threshold``: store (None: clear) the accept threshold; returns it. With
    ``sequence``, ``similarity`` is the threshold on the best sequence score of those settings."""
    m = open_data_only(Path(map_path))
    if sequence is not None:
        set_sequence_threshold(m, sequence, similarity)
        return sequence_threshold(m, sequence)
    m.set_threshold(similarity)
    return m.threshold


def merge(parts: Sequence[Path], out: Path, index: str = "flat", index_params: dict | None = None) -> Map:
    """``map merge``: one map from shards (or maps) of one model."""
    return merge_maps(list(parts), out, index, index_params)
