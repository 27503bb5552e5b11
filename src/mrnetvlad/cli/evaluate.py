"""``mrnetvlad evaluate --dataset SPEC --json FILE``."""

from __future__ import annotations

import argparse

from mrnetvlad.cli.common import (
    KeyValueAction,
    add_config_args,
    add_model_args,
    add_vocabulary_seed_arg,
    conf_from_args,
    output_file,
)
from mrnetvlad.cli.loop_args import add_loop_closure_args, parse_loop_closure_args
from mrnetvlad.config import VARIANTS
from mrnetvlad.data.registry import list_datasets, spec_forms
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.pipelines.evaluate import EvaluateConfig
from mrnetvlad.pipelines.methods import methods_help
from mrnetvlad.retrieval.search import index_types, parse_index_setting


def dataset_help() -> str:
    """The dataset spec forms and named datasets, from the dataset registry."""
    return f"{', '.join(spec_forms())} or a name ({', '.join(list_datasets())})"


def index_help() -> str:
    """The registered index types with their help, from the index registry."""
    return "faiss index: " + "; ".join(f"{n} ({h})" for n, h in index_types().items()) + "; or a faiss factory string"


def register(sub) -> None:
    p = sub.add_parser("evaluate", help="Recall@N of a descriptor variant on a dataset",
                       description="Describe a dataset's database and queries, search with faiss and print "
                       "Recall@N with bootstrap 95% intervals; writes results JSON and per-query predictions.")
    p.add_argument("--dataset", default=None, help=f"required (here or in --config): {dataset_help()}")
    p.add_argument("--method", help=methods_help())
    p.add_argument("--variant", dest="variants", action="append", choices=list(VARIANTS),
                   help="BR (the default), BR+MLR or BR+SPC; repeat for several")
    p.add_argument("--json", type=output_file, default=None, help="results JSON to write (predictions are written beside it)")
    p.add_argument("--radius", type=float, default=None, help="localisation radius overriding the dataset's default")
    p.add_argument("--index", help=index_help())
    p.add_argument("--index-param", dest="index_params", action=KeyValueAction, metavar="KEY=VALUE",
                   type=parse_index_param, help="index setting, repeatable: nprobe, nlist, k_factor, sketch_dim, m, "
                   "refine, nbits, seed")
    p.add_argument("--top-k", type=int, help="predictions kept per query")
    p.add_argument("--vocabulary", default=None, help="vocabulary file (.npz): used as it is when it exists (never "
                   "rebuilt or overwritten), else k-means on the database written there")
    p.add_argument("--features", default=None, metavar="Q.h5,DB.h5",
                   help="score descriptors extracted before (`mrnetvlad extract`; same model fingerprint) instead of "
                   "describing the images; each image is looked up by its path relative to its side's folder, after "
                   "the file's --prefix")
    p.add_argument("--rerank", default=None, metavar="patches[:KEY=VALUE,...]",
                   help="re-rank the top k of the global ranking by multi-resolution patch matching; keys: k (100), "
                   "sizes (2,5,8), strides (1), levels (1; e.g. 1,2,4), dim (128), whiten, pca_samples, pca_images, "
                   "scoring (ransac|rapid), model (homography|affine), threshold, iterations, weights, global_weight, "
                   "cache (patch file; default beside --json). See docs/patch_rerank.md")
    p.add_argument("--bootstrap", type=int, help="bootstrap resamples for the intervals (0: none)")
    add_loop_closure_args(p)
    add_model_args(p)
    add_vocabulary_seed_arg(p)
    add_config_args(p, EvaluateConfig, "evaluate", required=("dataset",))
    p.set_defaults(func=run)


def parse_index_param(text: str) -> tuple[str, int | float | str]:
    """argparse type of ``--index-param KEY=VALUE`` (see ``retrieval.search.parse_index_setting``)."""
    try:
        return parse_index_setting(text)
    except MRNetVLADError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def run(args) -> int:
    from mrnetvlad.evaluation.report import format_loop_closure, format_table
    from mrnetvlad.pipelines.evaluate import main

    parse_loop_closure_args(args)
    res = main(conf_from_args(EvaluateConfig, args), args.json)
    variants = res["variants"] if "variants" in res else {res["variant"]: res}
    print(format_table(variants))
    # the global run's row: every field with a global_ twin (recalls, intervals, auc_pr, ...) replaced by it
    before = {f"{v} global": {**r, **{k[len("global_"):]: r[k] for k in r if k.startswith("global_")}}
              for v, r in variants.items() if "global_recalls" in r}
    if before:
        print("before re-ranking:\n" + format_table(before))
    extra = format_loop_closure(variants)
    if extra:
        print(extra)
    if args.json:
        print(f"wrote {args.json}")
    return 0
