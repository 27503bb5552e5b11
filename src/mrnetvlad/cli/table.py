"""``mrnetvlad table --datasets corridor,nordland64 --methods ... --out DIR``."""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.cli.common import (
    KeyValueAction,
    add_config_args,
    conf_from_args,
    parse_csv,
    parse_pair,
)
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.backbones import backbone_names
from mrnetvlad.models.precision import COMMAND_PRECISIONS
from mrnetvlad.pipelines.methods import method_names
from mrnetvlad.pipelines.table import TableConfig


def register(sub) -> None:
    defaults = TableConfig()
    p = sub.add_parser("table", help="every method x variant on every dataset, in the paper's table form",
                       description="Runs each method (and its variants) on each dataset with the same scoring, "
                       "writes OUT/table.md, OUT/table.png and OUT/table.json; descriptors are cached in OUT/cache.")
    p.add_argument("--datasets", type=parse_csv, default=",".join(defaults.datasets),
                   help="comma-separated dataset specs or names")
    p.add_argument("--methods", type=parse_csv, default=",".join(defaults.methods),
                   help=f"comma-separated methods, of: {', '.join(method_names())}")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--subsample", action=KeyValueAction, type=parse_pair, default=None, metavar="DATASET=N",
                   help="keep every N-th image of DATASET, repeatable (default: "
                   f"{','.join(f'{k}={v}' for k, v in defaults.subsample.items())})")
    p.add_argument("--resize", action=KeyValueAction, type=parse_pair, default=None, metavar="DATASET=WxH",
                   help="resolution per dataset, repeatable (defaults: "
                   f"{', '.join(f'{k}={v}' for k, v in defaults.resize.items())})")
    p.add_argument("--weights", help="encoder weights (see `mrnetvlad extract --help`)")
    p.add_argument("--checkpoint", default=None, help="trained checkpoint for the netvlad/mrnetvlad rows")
    p.add_argument("--backbone", choices=backbone_names(), help="encoder of the model rows (default vgg16)")
    p.add_argument("--precision", choices=list(COMMAND_PRECISIONS), help="encoder arithmetic: fp32, bf16 or auto")
    p.add_argument("--bootstrap", type=int, help="bootstrap resamples for the intervals")
    add_config_args(p, TableConfig, "table")
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.pipelines.table import main

    for k, v in (args.subsample or {}).items():
        if not v.isdigit() or int(v) < 1:
            raise MRNetVLADError(f"--subsample: {k}={v} is not a positive integer")
    args.subsample = {k: int(v) for k, v in (args.subsample or {}).items()}
    main(conf_from_args(TableConfig, args), args.out)
    print(f"wrote {args.out / 'table.md'} and {args.out / 'table.png'}")
    return 0
