"""``mrnetvlad table --datasets corridor,nordland64 --methods ... --out DIR``.

Datasets: ``--datasets`` takes names separated by commas; a spec that holds commas itself
(``utm:Q,DB``, ``traverses:Q,DB,3``) goes in ``--dataset SPEC``, which can be repeated.
"""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.cli.common import (
    EXPLICIT,
    KeyValueAction,
    add_config_args,
    conf_from_args,
    parse_csv,
    parse_pair,
)
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.backbones import backbone_names
from mrnetvlad.models.precision import PRECISIONS
from mrnetvlad.pipelines.methods import method_names
from mrnetvlad.pipelines.table import TableConfig


def register(sub) -> None:
    defaults = TableConfig()
    p = sub.add_parser("table", help="every method x variant on every dataset, in the paper's table form",
                       description="Runs each method (and its variants) on each dataset with the same scoring, "
                       "writes OUT/table.md, OUT/table.png and OUT/table.json; descriptors are cached in OUT/cache.")
    p.add_argument("--datasets", default=None,
                   help=f"comma-separated dataset names (default: {','.join(defaults.datasets)})")
    p.add_argument("--dataset", dest="dataset_specs", action="append", default=None, metavar="SPEC",
                   help="a dataset spec or name, repeatable (for specs with commas, e.g. utm:QUERY_DIR,DB_DIR)")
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
    p.add_argument("--precision", choices=list(PRECISIONS), help="encoder arithmetic: fp32, bf16 or auto (int8 graphs are exported from a checkpoint per variant: use extract/evaluate)")
    p.add_argument("--bootstrap", type=int, help="bootstrap resamples for the intervals")
    add_config_args(p, TableConfig, "table")
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.pipelines.table import main

    for k, v in (args.subsample or {}).items():
        if not v.isdecimal() or int(v) < 1:
            raise MRNetVLADError(f"--subsample: {k}={v} is not a positive integer")
    args.subsample = {k: int(v) for k, v in (args.subsample or {}).items()}
    given = dataset_args(args.datasets, args.dataset_specs)
    if given is not None:
        args.datasets = given
        getattr(args, EXPLICIT, set()).add("datasets")  # wins over a --config's list
    main(conf_from_args(TableConfig, args), args.out)
    print(f"wrote {args.out / 'table.md'} and {args.out / 'table.png'}")
    return 0


def dataset_args(names: str | None, specs: list[str] | None) -> list[str] | None:
    """The datasets of ``--datasets NAMES`` then ``--dataset SPEC``s (None: neither given).

    A comma separates names; a part holding ``:`` is a spec cut at its own commas, refused
    with the option that takes it whole.
    """
    if names is None and not specs:
        return None
    out = []
    if names is not None:
        parts = parse_csv(names)
        if len(parts) > 1 and any(":" in part for part in parts):
            spec = next(part for part in parts if ":" in part)
            raise MRNetVLADError(
                f"--datasets: {names!r} is split at its commas, which cuts the spec {spec!r}; "
                "give each spec with --dataset SPEC (repeatable) and names with --datasets NAME,NAME"
            )
        out += parts
    return out + list(specs or [])
