"""``mrnetvlad extract IMAGES_DIR --out feats.h5``."""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.cli.common import (
    add_config_args,
    add_model_args,
    add_variant_arg,
    add_vocabulary_seed_arg,
    conf_from_args,
    output_file,
)
from mrnetvlad.pipelines.extract import ExtractConfig


def register(sub) -> None:
    p = sub.add_parser("extract", help="describe an image folder into an h5 feature file (resumable)",
                       description="Global descriptors of every image under IMAGES_DIR, one h5 group per relative "
                       "path holding dataset 'global_descriptor' (hloc's layout) and the model fingerprint in the file's "
                       "attributes. Re-running skips done images.")
    p.add_argument("images_dir", type=Path, help="folder of images (searched recursively)")
    p.add_argument("--out", type=output_file, required=True, help="output h5 file")
    add_variant_arg(p)
    add_model_args(p)
    add_vocabulary_seed_arg(p)
    p.add_argument("--vocabulary", default=None, help="vocabulary (.npz) when no checkpoint is given: an existing file "
                   "is used as it is, never rebuilt or overwritten (describe queries with the database's "
                   "DB.h5.vocabulary.npz); a new one is k-means on these images (default cache OUT.vocabulary.npz)")
    p.add_argument("--prefix", default="", help="prepended to every name in the h5 file (e.g. 'query/'), so query and "
                   "database names never collide in hloc")
    p.add_argument("--float16", dest="dtype", action="store_const", const="float16", default="float32",
                   help="store descriptors as float16")
    add_config_args(p, ExtractConfig, "extract")
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.pipelines.extract import main

    out = main(conf_from_args(ExtractConfig, args), args.images_dir, args.out)
    print(f"wrote {out}")
    return 0
