"""``mrnetvlad table --datasets corridor,nordland64 --methods ... --out DIR``."""

from __future__ import annotations

from pathlib import Path


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def register(sub) -> None:
    p = sub.add_parser("table", help="every method x variant on every dataset, in the paper's table form",
                       description="Runs each method (and its variants) on each dataset with the same scoring, "
                       "writes OUT/table.md, OUT/table.png and OUT/table.json; descriptors are cached in OUT/cache.")
    p.add_argument("--datasets", default="corridor,nordland64", help="comma-separated dataset specs or names")
    p.add_argument("--methods", default="hog,cohog,densevlad,gem,netvlad,mrnetvlad", help="comma-separated methods")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--subsample", action="append", default=None, metavar="DATASET=N",
                   help="keep every N-th image of DATASET (default nordland64=12)")
    p.add_argument("--resize", action="append", default=None, metavar="DATASET=WxH",
                   help="resolution per dataset (defaults: corridor=320x240, nordland64=320x160)")
    p.add_argument("--weights", default="auto", help="encoder weights (see `mrnetvlad extract --help`)")
    p.add_argument("--checkpoint", default=None, help="trained checkpoint for the netvlad/mrnetvlad rows")
    p.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples for the intervals")
    p.set_defaults(func=run)


def _pairs(items: list[str] | None, what: str) -> dict[str, str]:
    from mrnetvlad.errors import MRNetVLADError

    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key or not value:
            raise MRNetVLADError(f"{what}: {item!r} is not DATASET=VALUE")
        out[key] = value
    return out


def run(args) -> int:
    from mrnetvlad.errors import MRNetVLADError
    from mrnetvlad.pipelines.table import TableConfig, main

    conf = TableConfig(datasets=_csv(args.datasets), methods=_csv(args.methods), weights=args.weights,
                       checkpoint=args.checkpoint, bootstrap=args.bootstrap)
    conf.resize.update(_pairs(args.resize, "--resize"))
    for k, v in _pairs(args.subsample, "--subsample").items():
        if not v.isdigit() or int(v) < 1:
            raise MRNetVLADError(f"--subsample: {k}={v} is not a positive integer")
        conf.subsample[k] = int(v)
    main(conf, args.out)
    print(f"wrote {args.out / 'table.md'} and {args.out / 'table.png'}")
    return 0
