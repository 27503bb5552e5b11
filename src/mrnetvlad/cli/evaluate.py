"""``mrnetvlad evaluate --dataset SPEC --json FILE``."""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.cli.common import add_model_args
from mrnetvlad.config import VARIANTS


def register(sub) -> None:
    p = sub.add_parser("evaluate", help="Recall@N of a descriptor variant on a dataset",
                       description="Describe a dataset's database and queries, search with faiss and print "
                       "Recall@N with bootstrap 95%% intervals; writes results JSON and per-query predictions.")
    p.add_argument("--dataset", required=True, help="vprbench:DIR, traverses:Q,DB[,tol], csv:Q.csv,DB.csv, utm:Q,DB, "
                   "mat:FILE[,ROOT], patchnetvlad:QLIST,DBLIST,GT.npz[,ROOT] or a name (corridor, nordland64, ...)")
    p.add_argument("--method", default="mrnetvlad", help="mrnetvlad (default), netvlad (L=1; with BR+SPC: NV+SPC), "
                   "gem, densevlad, hog, cohog")
    p.add_argument("--variant", action="append", choices=list(VARIANTS), help="BR (default), BR+MLR or BR+SPC; repeat for several")
    p.add_argument("--json", type=Path, default=None, help="results JSON to write (predictions are written beside it)")
    p.add_argument("--radius", type=float, default=None, help="localisation radius overriding the dataset's default")
    p.add_argument("--index", default="flat", help="faiss index: flat (exact), ivfpq-refine (fast, keeps the "
                   "exact order), ivfpq, or a faiss factory string")
    p.add_argument("--index-param", action="append", default=[], metavar="KEY=VALUE", type=parse_index_param,
                   help="index setting, repeatable: nprobe, nlist, k_factor, sketch_dim, m, refine, nbits, seed")
    p.add_argument("--top-k", type=int, default=100, help="predictions kept per query (default 100)")
    p.add_argument("--vocabulary", default=None, help="k-means vocabulary cache file (.npz), reused when it matches")
    p.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples for the intervals (0: none)")
    add_model_args(p)
    p.set_defaults(func=run)


def parse_index_param(text: str) -> tuple[str, int | float | str]:
    """argparse type of ``--index-param KEY=VALUE`` (see ``retrieval.search.parse_index_setting``)."""
    import argparse

    from mrnetvlad.errors import MRNetVLADError
    from mrnetvlad.retrieval.search import parse_index_setting

    try:
        return parse_index_setting(text)
    except MRNetVLADError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def run(args) -> int:
    from mrnetvlad.evaluation.report import format_table
    from mrnetvlad.pipelines.evaluate import EvaluateConfig, main

    conf = EvaluateConfig(
        dataset=args.dataset, method=args.method, variants=args.variant or ["BR"], resize=args.resize, scales=args.scales,
        weights=args.weights, backbone=args.backbone, checkpoint=args.checkpoint, vocabulary=args.vocabulary, batch_size=args.batch_size,
        top_k=args.top_k, index=args.index, index_params=dict(args.index_param), radius=args.radius, seed=args.seed, bootstrap=args.bootstrap,
        skip_small_levels=args.skip_small_levels,
    )
    res = main(conf, args.json)
    variants = res["variants"] if "variants" in res else {res["variant"]: res}
    print(format_table(variants))
    if args.json:
        print(f"wrote {args.json}")
    return 0
