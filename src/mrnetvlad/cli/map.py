"""``mrnetvlad map build|add|query|info|verify|remove|merge|threshold|metadata``."""

from __future__ import annotations

import json
from pathlib import Path

from mrnetvlad.cli.common import (
    KeyValueAction,
    add_config_args,
    add_model_args,
    add_variant_arg,
    add_vocabulary_seed_arg,
    conf_from_args,
    output_file,
)
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.sequence import DEFAULT_METHOD, DEFAULT_WINDOW, SEQUENCE_METHODS
from mrnetvlad.models.precision import PRECISIONS
from mrnetvlad.pipelines.maps import FRAME_ORDERS, MapAddConfig, MapBuildConfig, MapQueryConfig


def _index_args(p) -> None:
    from mrnetvlad.cli.evaluate import index_help, parse_index_param

    p.add_argument("--index", default="flat", help=index_help())
    p.add_argument("--index-param", dest="index_params", action=KeyValueAction, metavar="KEY=VALUE",
                   type=parse_index_param, help="index setting, repeatable (nprobe, nlist, k_factor, sketch_dim, m, refine, seed)")


def register(sub) -> None:
    p = sub.add_parser("map", help="place maps: build once, query and add for hours",
                       description="A map is a directory: the model, float16 descriptors, a faiss index and SQLite "
                       "metadata (docs/maps.md). Queries always use the map's own model.")
    cmds = p.add_subparsers(dest="map_command", metavar="COMMAND", required=True)

    b = cmds.add_parser("build", help="describe an image folder into a new map",
                        description="Fits the model on the images (k-means vocabulary) unless --checkpoint is given, "
                        "describes every image under IMAGES_DIR and writes the map.")
    b.add_argument("images_dir", type=Path, help="folder of images (searched recursively); names are relative to it")
    b.add_argument("--out", type=Path, required=True, help="the map directory to create")
    add_variant_arg(b)
    add_model_args(b)  # --precision int8 is refused with its reason (a map keeps model.pth, no int8 graph)
    add_vocabulary_seed_arg(b)
    b.add_argument("--num-clusters", type=int, help="vocabulary size K when fitting (no --checkpoint)")
    _index_args(b)
    b.add_argument("--float32", dest="dtype", action="store_const", const="float32", default="float16",
                   help="store descriptors as float32 instead of float16")
    b.add_argument("--metadata", default=None, help="CSV with a 'name' column and metadata fields (docs/maps.md)")
    b.add_argument("--threshold", type=float, default=None, help="accept threshold on the best match's similarity")
    b.add_argument("--shard", default=None, metavar="I/N", help="describe only part I of N (needs --checkpoint); "
                   "join the parts with `map merge`")
    b.add_argument("--patches", nargs="?", const="", default=None, metavar="KEY=VALUE,...",
                   help="also store patch descriptors for `map query --rerank` (keys: sizes, strides, levels, dim, "
                   "whiten, pca_samples, pca_images; the patch PCA is fitted on the map's images)")
    _frame_order_arg(b, "the order the images are stored in, which --sequence matches along (and, without "
                        "--checkpoint, the order k-means samples them in: another order fits another vocabulary)")
    add_config_args(b, MapBuildConfig, "map-build")
    b.set_defaults(func=run_build)

    a = cmds.add_parser("add", help="append images to a map with the map's model (no re-clustering)")
    a.add_argument("map", type=Path, help="the map directory")
    a.add_argument("images", type=Path, nargs="*", help="image folders (names relative to each) or image files")
    a.add_argument("--metadata", default=None, help="CSV with a 'name' column and metadata fields")
    a.add_argument("--features", default=None, help="an h5 feature file of the map's model, instead of images")
    a.add_argument("--batch-size", type=int, default=8, help="images per forward pass")
    a.add_argument("--precision", choices=list(PRECISIONS), default=None, help="encoder arithmetic for new descriptors (default: the map's own)")
    a.add_argument("--prefix", default="", help="prepended to every new name, e.g. night/ (names must be unique in a map)")
    _frame_order_arg(a, "the order new images are appended in, which --sequence matches along")
    a.set_defaults(func=run_add)

    q = cmds.add_parser("query", help="top matches in the map of each query image (no ground truth)")
    q.add_argument("map", type=Path, help="the map directory")
    q.add_argument("images", type=Path, nargs="*", help="query folders (names relative to each) or image files")
    q.add_argument("--top-k", type=int, default=5, help="matches per query")
    q.add_argument("--json", type=output_file, default=None, help="results JSON to write")
    q.add_argument("--pairs", type=output_file, default=None, help="hloc pairs file to write (QUERY MATCH per line)")
    q.add_argument("--features", default=None, help="an h5 feature file of the map's model, instead of images")
    q.add_argument("--batch-size", type=int, default=8, help="images per forward pass")
    q.add_argument("--precision", choices=list(PRECISIONS), default=None, help="encoder arithmetic for new descriptors (default: the map's own)")
    _frame_order_arg(q, "the query stream's order")
    _sequence_args(q, "match each query's last L frames of the stream against the map's ordered frames")
    q.add_argument("--rerank", default=None, metavar="patches[:KEY=VALUE,...]",
                   help="re-rank the top k by the map's stored patches (map build --patches), as evaluate --rerank")
    q.set_defaults(func=run_query)

    i = cmds.add_parser("info", help="images, model, index and sizes of a map")
    i.add_argument("map", type=Path, help="the map directory")
    i.add_argument("--json", action="store_true", help="print JSON")
    i.set_defaults(func=run_info)

    v = cmds.add_parser("verify", help="exit 0 when descriptors, index, metadata and manifest agree")
    v.add_argument("map", type=Path, help="the map directory")
    v.set_defaults(func=run_verify)

    r = cmds.add_parser("remove", help="remove images from a map by name")
    r.add_argument("map", type=Path, help="the map directory")
    r.add_argument("names", nargs="+", help="image names as stored in the map")
    r.set_defaults(func=run_remove)

    m = cmds.add_parser("merge", help="join shards (or maps of one model) into one map")
    m.add_argument("parts", type=Path, nargs="+", help="map directories (e.g. the shards of `map build --shard`)")
    m.add_argument("--out", type=Path, required=True, help="the map directory to create")
    _index_args(m)
    m.set_defaults(func=run_merge)

    t = cmds.add_parser("threshold", help="store the accept threshold of a map")
    t.add_argument("map", type=Path, help="the map directory")
    g = t.add_mutually_exclusive_group(required=True)
    g.add_argument("--similarity", type=float, help="accept a query when its best similarity is >= this")
    g.add_argument("--clear", action="store_true", help="remove the threshold (accepted is then null)")
    g.add_argument("--score", type=float, help="with --sequence: accept a sequence match when its score is >= this "
                   "(evaluate --sequence L --target-precision P reports one)")
    _sequence_args(t, "the threshold is on the best sequence score of these settings (map query --sequence L ...)")
    t.set_defaults(func=run_threshold)

    e = cmds.add_parser("metadata", help="set the metadata of images already in a map from a CSV")
    e.add_argument("map", type=Path, help="the map directory")
    e.add_argument("csv", type=Path, help="CSV with a 'name' column and the fields to set (docs/maps.md); an empty "
                   "cell clears that field, fields not in the header stay")
    e.set_defaults(func=run_metadata)


def _frame_order_arg(p, what: str) -> None:
    p.add_argument("--frame-order", default="given", metavar="|".join(FRAME_ORDERS),
                   help=f"{what}: as given (a folder: sorted by path) or by name, digits as numbers (f2 before f10)")


def _sequence_args(p, what: str) -> None:
    p.add_argument("--sequence", type=int, default=None, metavar="L", help=what)
    p.add_argument("--seq-method", default=DEFAULT_METHOD, metavar="|".join(SEQUENCE_METHODS),
                   help="; ".join(f"{m.name}: {m.help}" for m in SEQUENCE_METHODS.values()))
    p.add_argument("--velocities", default=None, metavar="V[,V2,...]",
                   help="map frames per query frame tried by the sequence search (default: the method's)")
    p.add_argument("--seq-window", type=int, default=DEFAULT_WINDOW,
                   help="seqslam contrast enhancement: map frames on each side")


def _velocities(text: str | None) -> list[float] | None:
    if text is None:
        return None
    try:
        return [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise MRNetVLADError(f"--velocities: {text!r} is not a comma-separated list of numbers") from None


def _sequence_settings(args):
    from mrnetvlad.evaluation.sequence import check_sequence_asked
    from mrnetvlad.maps.sequence import SequenceSettings

    vel = _velocities(args.velocities)
    # refused, not dropped: settings without --sequence, a seqmatch window (map threshold stored it)
    check_sequence_asked(args.sequence, args.seq_method, vel, args.seq_window)
    if args.sequence is None:
        return None
    return SequenceSettings(args.sequence, args.seq_method, None if vel is None else tuple(vel), args.seq_window)


def run_build(args) -> int:
    from mrnetvlad.pipelines.maps import build

    m = build(conf_from_args(MapBuildConfig, args, command="map-build"), args.images_dir, args.out)
    print(f"wrote map {args.out} ({m.count} images, fingerprint {m.fingerprint})")
    return 0


def run_add(args) -> int:
    from mrnetvlad.pipelines.maps import add

    conf = conf_from_args(MapAddConfig, args, command="map-add")  # every option a config field (tested)
    n = add(conf, args.map, args.images)
    print(f"added {n} images to {args.map}")
    return 0


def run_query(args) -> int:
    from mrnetvlad.pipelines.maps import query

    args.velocities = _velocities(args.velocities)
    conf = conf_from_args(MapQueryConfig, args, command="map-query")  # every option a config field (tested)
    doc = query(conf, args.map, args.images, args.json, args.pairs)
    if args.json is None:
        accepted = {True: "yes", False: "no", None: "-"}  # "-": the map has no threshold for it
        for q in doc["queries"]:
            # every match of --top-k (the best alone was printed, and Python's None for JSON's null)
            hits = "\t".join(f"{h['name']} {h['similarity']:.4f}" + (f" score={h['score']:.4f}" if "score" in h else "")
                              for h in q["matches"]) or "-"
            print(f"{q['name']}\taccepted={accepted[q['accepted']]}\t{hits}")
    else:
        print(f"wrote {args.json} ({len(doc['queries'])} queries)")
    return 0


def run_info(args) -> int:
    from mrnetvlad.pipelines.maps import info

    doc = info(args.map)
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    model = doc["model"]
    since = index_tail(doc)
    print(f"map {doc['map']}: {doc['images']} images, {doc['variant']} {doc['dim']}-D {doc['dtype']}, "
          f"index {doc['index']['factory']}{f' (its {since})' if since else ''}, threshold {'none' if doc['threshold'] is None else doc['threshold']}")
    print(f"model {doc['model_fingerprint']}: {model['backbone']} K={model['num_clusters']} resize={model['resize']} "
          f"scales={model['scales']} weights={model['weights']}")
    for t in doc["sequence_thresholds"]:  # docs/maps.md: info lists them (only --json did)
        window = f" window={t['window']}" if t.get("window") is not None else ""
        print(f"sequence threshold: {t['method']} L={t['length']} velocities={','.join(f'{v:g}' for v in t['velocities'])}"
              f"{window} score {t['score']}")
    if doc["patches"]:
        print("patches: " + ", ".join(f"{k}={v}" for k, v in doc["patches"].items()))
    sizes = doc["sizes_bytes"]
    print("sizes: " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in sizes.items())
          + f"; {doc['bytes_per_image']:.0f} bytes per image (without the model)")
    return 0


def index_tail(doc: dict) -> str:
    """``file holds N, M added since`` for a compressed map whose index file lags its images
    (``map info``'s and ``map verify``'s document), else ''."""
    rows = doc["index_file_rows"]
    return f"file holds {rows}, {doc['images'] - rows} added since" if rows is not None and rows < doc["images"] else ""


def run_verify(args) -> int:
    from mrnetvlad.pipelines.maps import verify

    doc = verify(args.map)
    notes = [f"its index {since}"] if (since := index_tail(doc)) else []
    if doc["uncommitted_bytes"]:
        notes.append(f"{doc['uncommitted_bytes']} bytes of an interrupted write, dropped by the next writer")
    if doc["uncommitted_files"]:
        notes.append(f"{len(doc['uncommitted_files'])} file(s) of an interrupted write ({doc['uncommitted_file_bytes']} "
                     f"bytes: {', '.join(doc['uncommitted_files'][:3])}), removed by the next add or remove")
    if doc["uploads_without_image"]:
        notes.append(f"{len(doc['uploads_without_image'])} file(s) under uploads/ that no image names (a service add "
                     f"killed before its commit: {', '.join(doc['uploads_without_image'][:3])}); an add of the name replaces one")
    print(f"map {args.map}: ok, {doc['images']} images" + (f" ({'; '.join(notes)})" if notes else ""))
    return 0


def run_remove(args) -> int:
    from mrnetvlad.pipelines.maps import remove

    print(f"removed {remove(args.map, args.names)} images from {args.map}")
    return 0


def run_merge(args) -> int:
    from mrnetvlad.pipelines.maps import merge

    m = merge(args.parts, args.out, args.index, args.index_params)
    print(f"wrote map {args.out} ({m.count} images from {len(args.parts)} maps)")
    return 0


def run_threshold(args) -> int:
    from mrnetvlad.pipelines.maps import threshold

    seq = _sequence_settings(args)
    if (args.score is not None) != (seq is not None and not args.clear):
        raise MRNetVLADError("map threshold: --score goes with --sequence L (a sequence threshold); --similarity is "
                             "the single-frame threshold")
    value = threshold(args.map, None if args.clear else (args.score if seq else args.similarity), seq)
    what = f"sequence threshold ({seq.resolved().method}, L={seq.length})" if seq else "threshold"
    print(f"map {args.map}: {what} {value}")
    return 0


def run_metadata(args) -> int:
    from mrnetvlad.pipelines.maps import set_metadata

    columns, n = set_metadata(args.map, args.csv)
    print(f"map {args.map}: set {', '.join(columns)} of {n} images")
    return 0
