"""``mrnetvlad export-predictions RUN.json --format hloc|patchnetvlad|kapture --out FILE``."""

from __future__ import annotations

from mrnetvlad.cli.common import output_file
from mrnetvlad.io.pairs import PAIR_FORMATS


def register(sub) -> None:
    p = sub.add_parser("export-predictions", help="saved predictions as an hloc / Patch-NetVLAD / Kapture pairs file",
                       description="Write the ranked predictions of an `evaluate` results file (FILE#VARIANT picks a "
                       "variant) or of `rank`'s predictions.json as pairs: hloc 'Q DB', Patch-NetVLAD's "
                       "PatchNetVLAD_predictions.txt 'Q, DB', or Kapture's '# query_image, map_image, score' csv.")
    p.add_argument("source", help="results JSON of evaluate (FILE#VARIANT) or predictions.json of rank")
    p.add_argument("--format", default="hloc", choices=list(PAIR_FORMATS), help="pairs file format")
    p.add_argument("--out", type=output_file, required=True, help="pairs file to write")
    p.add_argument("--top-k", type=int, default=None, help="pairs kept per query (default: every stored one)")
    p.add_argument("--root", default=None, help="written before every name (e.g. the dataset folder, for full paths)")
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.pipelines.predictions_export import main

    res = main(args.source, args.out, args.format, args.top_k, args.root)
    print(f"wrote {res['out']} ({res['num_pairs']} pairs of {res['num_queries']} queries, {args.format})")
    return 0
