"""``mrnetvlad plot recall A.json B.json ... --out FILE.png``."""

from __future__ import annotations

from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("plot", help="figures from results files",
                       description="Draw figures from results files as PNG.")
    kinds = p.add_subparsers(dest="plot_kind", metavar="KIND", required=True)
    r = kinds.add_parser(
        "recall", help="Recall@N curves of several runs in one figure",
        description="Recall@N curves of several results files (ours and the paper's released "
        "*_recall.json) in one PNG; our files' bootstrap intervals are drawn as bands.",
    )
    r.add_argument("files", nargs="+", help="results JSON files (FILE#VARIANT picks one variant)")
    r.add_argument("--out", type=Path, required=True, help="PNG file to write")
    r.add_argument("--title", default=None, help="figure title")
    r.add_argument("--max-n", type=int, default=None, help="largest N drawn (default: all)")
    r.set_defaults(func=run_recall)


def run_recall(args) -> int:
    from mrnetvlad.pipelines.score import plot_recall_files

    out = plot_recall_files(args.files, args.out, title=args.title, max_n=args.max_n)
    print(f"wrote {out}")
    return 0
