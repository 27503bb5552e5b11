"""``mrnetvlad plot recall|pr|resolution|clusters|matches ... --out FILE.png``."""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.cli.common import add_config_args, add_model_args, conf_from_args, output_file
from mrnetvlad.pipelines.figures import SensitivityConfig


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
    r.add_argument("--out", type=output_file, required=True, help="PNG file to write")
    r.add_argument("--title", default=None, help="figure title")
    r.add_argument("--max-n", type=int, default=None, help="largest N drawn (default: all)")
    r.set_defaults(func=run_recall)

    pr = kinds.add_parser(
        "pr", help="precision-recall curves of several runs in one figure",
        description="Precision over recall of every variant (and sequence-matching / multi-match curve) in "
        "the results files, one colour each, AUC in the legend, the 100%-precision point marked.",
    )
    pr.add_argument("files", nargs="+", help="results JSON files (FILE#VARIANT picks one variant)")
    pr.add_argument("--out", type=output_file, required=True, help="PNG file to write")
    pr.add_argument("--title", default=None, help="figure title")
    pr.set_defaults(func=run_pr)

    s = kinds.add_parser(
        "resolution", help="Recall@1 of BR and BR+MLR as the test-time base resolution is scaled (paper Fig. 3)",
        description="Fits the vocabulary once at --resize, then describes queries and database at "
        "--resize scaled by each factor; writes OUT (PNG) and OUT with suffix .json.",
    )
    s.add_argument("--dataset", help="dataset spec or name")
    s.add_argument("--factors", default=",".join(f"{f:g}" for f in SensitivityConfig().factors),
                   help="comma-separated scale factors")
    s.add_argument("--out", type=output_file, required=True, help="PNG file to write")
    add_model_args(s, resize_default="320x240")
    add_config_args(s, SensitivityConfig, "plot-resolution")
    s.set_defaults(func=run_resolution)

    c = kinds.add_parser(
        "clusters", help="hard assignment of each pyramid level's features to the VLAD centres",
        description="Draws, over IMAGE, the centre each conv5_3 feature of each pyramid level is "
        "assigned to, with per-centre histograms of the contributing levels.",
    )
    c.add_argument("image", type=Path, help="the image")
    c.add_argument("--database", type=Path, default=None, help="image folder to fit a k-means vocabulary (no checkpoint)")
    c.add_argument("--out", type=output_file, required=True, help="PNG file to write")
    # one image; k-means has its own seed; --resize: a checkpoint's own size, else 320x240 (run_clusters)
    add_model_args(c, resize_default=None, without=("batch_size", "seed"))
    c.set_defaults(func=run_clusters)

    m = kinds.add_parser(
        "matches", help="matched patch pairs of a query and its top candidate in a re-ranked run",
        description="Draws a query of an `evaluate --rerank patches` run beside its re-ranked top-1, with "
        "lines joining their mutually nearest patches (RANSAC inliers in colour), from the run's patch file.",
    )
    m.add_argument("results", help="results JSON of the re-ranked run (FILE#VARIANT picks one variant)")
    m.add_argument("--query", type=int, default=0, help="query index")
    m.add_argument("--out", type=output_file, required=True, help="PNG file to write")
    m.set_defaults(func=run_matches)


def run_resolution(args) -> int:
    from mrnetvlad.errors import MRNetVLADError
    from mrnetvlad.pipelines.figures import resolution_sensitivity

    try:
        args.factors = [float(f) for f in args.factors.split(",") if f.strip()]
    except ValueError:
        raise MRNetVLADError(f"--factors: {args.factors!r} is not a comma-separated list of numbers") from None
    vars(args).pop("skip_small_levels")  # the sweep always skips levels that no longer fit
    conf = conf_from_args(SensitivityConfig, args, command="plot-resolution")
    res = resolution_sensitivity(conf, args.out)
    for v, r in res["recall_at_1"].items():
        print(f"{v:<8} " + "  ".join(f"x{f:g}: {100 * x:.1f}" for f, x in zip(res["factors"], r)))
    print(f"wrote {args.out} and {args.out.with_suffix('.json')}")
    return 0


def run_clusters(args) -> int:
    from mrnetvlad.cli.common import checkpoint_resize
    from mrnetvlad.data.images import list_images
    from mrnetvlad.pipelines.figures import cluster_assignments

    database = list_images(args.database) if args.database else None
    # as every command: a checkpoint is described at the size it was made at unless --resize says otherwise
    resize = args.resize or (checkpoint_resize(args.checkpoint) if args.checkpoint else None) or "320x240"
    out = cluster_assignments(args.image, database, args.out, resize, args.scales, args.weights, args.checkpoint,
                              backbone=args.backbone, precision=args.precision, skip_small_levels=args.skip_small_levels)
    print(f"wrote {out}")
    return 0


def run_recall(args) -> int:
    from mrnetvlad.pipelines.score import plot_recall_files

    out = plot_recall_files(args.files, args.out, title=args.title, max_n=args.max_n)
    print(f"wrote {out}")
    return 0


def run_matches(args) -> int:
    from mrnetvlad.pipelines.match_figure import plot_matches

    print(f"wrote {plot_matches(args.results, args.out, args.query)}")


def run_pr(args) -> int:
    from mrnetvlad.pipelines.score import plot_pr_files

    out = plot_pr_files(args.files, args.out, title=args.title)
    print(f"wrote {out}")
    return 0
