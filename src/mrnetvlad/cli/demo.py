"""``mrnetvlad demo``: the main job on the Corridor dataset."""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.cli.common import add_config_args, add_vocabulary_seed_arg, conf_from_args
from mrnetvlad.config import VARIANTS
from mrnetvlad.models.backbones import backbone_names
from mrnetvlad.models.precision import PRECISIONS
from mrnetvlad.pipelines.demo import DemoConfig


def register(sub) -> None:
    p = sub.add_parser("demo", help="evaluate BR, BR+MLR, BR+SPC on Corridor and draw matches (~25 s to 2 min on 2 cores)",
                       description="Builds a k-means vocabulary on Corridor's database with ImageNet VGG-16 weights, "
                       "evaluates BR, BR+MLR and BR+SPC, prints Recall@N, writes OUT/results.json and OUT/matches.png.")
    p.add_argument("--data", type=Path, default=None, help="Corridor folder (default: $MRNETVLAD_DATA/corridor)")
    p.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder")
    p.add_argument("--weights", help="encoder weights (see `mrnetvlad extract --help`)")
    p.add_argument("--resize", help="demo resolution ('none': Corridor's own 160x120; pyramid levels that do "
                   "not fit are then left out of BR+MLR, with a warning)")
    p.add_argument("--backbone", choices=backbone_names(), help="encoder (default vgg16)")
    p.add_argument("--grid-variant", choices=list(VARIANTS),
                   help="variant drawn in matches.png (default: BR+MLR)")
    p.add_argument("--precision", choices=list(PRECISIONS), help="encoder arithmetic: fp32, bf16 or auto (int8 needs a checkpoint's exported graphs; the demo fits its own vocabulary)")
    add_vocabulary_seed_arg(p)
    add_config_args(p, DemoConfig, "demo")
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.pipelines.demo import main

    main(conf_from_args(DemoConfig, args), data=args.data, out=args.out)
    return 0
