"""``mrnetvlad rank QUERIES_DIR DATABASE_DIR --out DIR``."""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.cli.common import (
    KeyValueAction,
    add_config_args,
    add_model_args,
    add_variant_arg,
    add_vocabulary_seed_arg,
    conf_from_args,
)
from mrnetvlad.pipelines.rank import RankConfig


def register(sub) -> None:
    from mrnetvlad.cli.evaluate import index_help, parse_index_param

    p = sub.add_parser("rank", help="top-k database matches of query images, without ground truth",
                       description="Describe DATABASE_DIR and QUERIES_DIR with one model and write each query's top-k "
                       "matches: DIR/predictions.json (names and similarities), DIR/pairs.txt (hloc's format) and "
                       "DIR/matches.png. Names are relative to the folder holding both folders.")
    p.add_argument("queries_dir", type=Path, help="folder of query images (searched recursively)")
    p.add_argument("database_dir", type=Path, help="folder of database images (may be the query folder)")
    p.add_argument("--out", type=Path, default=Path("outputs/rank"), help="output folder")
    add_variant_arg(p)
    add_model_args(p)
    add_vocabulary_seed_arg(p)
    p.add_argument("--vocabulary", default=None, help="vocabulary (.npz): used as it is when it exists, else k-means "
                   "on the database written there")
    p.add_argument("--top-k", type=int, help="matches kept per query")
    p.add_argument("--index", help=index_help())
    p.add_argument("--index-param", dest="index_params", action=KeyValueAction, metavar="KEY=VALUE",
                   type=parse_index_param, help="index setting, repeatable (see evaluate --help)")
    p.add_argument("--grid-queries", type=int, help="queries shown in matches.png (0: no figure)")
    add_config_args(p, RankConfig, "rank")
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.pipelines.rank import main

    doc = main(conf_from_args(RankConfig, args), args.queries_dir, args.database_dir, args.out)
    print(f"rank: {doc['num_queries']} queries x {doc['num_database']} database images, model {doc['fingerprint']}")
    figure = f", {args.out / 'matches.png'}" if (args.out / "matches.png").is_file() else ""
    print(f"wrote {args.out / 'predictions.json'}, {args.out / 'pairs.txt'}{figure}")
    return 0
