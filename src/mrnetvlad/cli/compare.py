"""``mrnetvlad compare A.json B.json [--json OUT]``: paired comparison of two runs."""

from __future__ import annotations

from mrnetvlad.cli.common import output_file
from mrnetvlad.cli.recall import add_scoring_args, parse_ns


def register(sub) -> None:
    p = sub.add_parser(
        "compare", help="difference of two runs on the same queries, with paired intervals",
        description="Per-N Recall difference A - B with a paired bootstrap 95% interval and an "
        "exact McNemar test on R@1. Both files need per-query predictions (ours, or the paper's "
        "Tokyo 24/7 / Berlin Kudamm files); runs on different queries are refused.",
    )
    p.add_argument("a", help="results JSON A (FILE#VARIANT for a multi-variant file)")
    p.add_argument("b", help="results JSON B")
    p.add_argument("--json", type=output_file, default=None, help="write the comparison to this JSON file")
    add_scoring_args(p, min_bootstrap=1)  # the paired intervals need resamples
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.pipelines.score import compare_files

    table, _ = compare_files(args.a, args.b, args.json, parse_ns(args.ns), args.bootstrap, args.seed)
    print(table)
    if args.json:
        print(f"wrote {args.json}")
    return 0
