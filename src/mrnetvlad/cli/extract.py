"""``mrnetvlad extract IMAGES_DIR --out feats.h5``."""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.cli.common import add_model_args, add_variant_arg


def register(sub) -> None:
    p = sub.add_parser("extract", help="describe an image folder into an h5 feature file (resumable)",
                       description="Global descriptors of every image under IMAGES_DIR, one h5 group per relative "
                       "path holding dataset 'global_descriptor' (hloc's layout). Re-running skips done images.")
    p.add_argument("images_dir", type=Path, help="folder of images (searched recursively)")
    p.add_argument("--out", type=Path, required=True, help="output h5 file")
    add_variant_arg(p)
    add_model_args(p)
    p.add_argument("--vocabulary", default=None, help="k-means vocabulary cache (.npz) when no checkpoint is given "
                   "(default OUT.vocabulary.npz, built from these images)")
    p.add_argument("--float16", action="store_true", help="store descriptors as float16")
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.pipelines.extract import ExtractConfig, main

    conf = ExtractConfig(
        variant=args.variant, scales=args.scales, resize=args.resize, batch_size=args.batch_size,
        weights=args.weights, backbone=args.backbone, checkpoint=args.checkpoint, vocabulary=args.vocabulary,
        dtype="float16" if args.float16 else "float32", seed=args.seed, skip_small_levels=args.skip_small_levels,
    )
    out = main(args.images_dir, args.out, conf)
    print(f"wrote {out}")
    return 0
