"""``mrnetvlad pairs --queries q.h5 --db db.h5 --top-k N --out pairs.txt``."""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.cli.common import KeyValueAction, add_config_args, conf_from_args, output_file
from mrnetvlad.io.pairs import PAIR_FORMATS
from mrnetvlad.pipelines.pairs import PairsConfig


def register(sub) -> None:
    from mrnetvlad.cli.evaluate import index_help, parse_index_param

    p = sub.add_parser("pairs", help="retrieval pairs of two h5 feature files (hloc's pairs format)",
                       description="Each query's top-k database images by descriptor similarity, one 'QUERY DB' line "
                       "per pair with the names as stored (prefixes included). Both files must come from the same "
                       "model (fingerprint). Self-pairs are left out only when the two files are the same file.")
    p.add_argument("--queries", type=Path, required=True, help="h5 feature file of the queries")
    p.add_argument("--db", type=Path, required=True, help="h5 feature file of the database (may be the same file)")
    p.add_argument("--out", type=output_file, required=True, help="pairs file to write")
    p.add_argument("--top-k", type=int, help="database images paired with each query")
    p.add_argument("--format", choices=list(PAIR_FORMATS), help="hloc ('Q DB'), patchnetvlad ('Q, DB' with "
                   "Patch-NetVLAD's header) or kapture ('Q, DB, SCORE')")
    p.add_argument("--index", help=index_help())
    p.add_argument("--index-param", dest="index_params", action=KeyValueAction, metavar="KEY=VALUE",
                   type=parse_index_param, help="index setting, repeatable (see evaluate --help)")
    add_config_args(p, PairsConfig, "pairs")
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.pipelines.pairs import main

    res = main(conf_from_args(PairsConfig, args), args.queries, args.db, args.out)
    print(f"wrote {res['out']} ({res['num_pairs']} pairs, model {res['fingerprint']})")
    return 0
