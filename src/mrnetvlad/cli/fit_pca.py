"""``mrnetvlad fit-pca --checkpoint FILE [--dataset SPEC]``."""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.cli.common import add_config_args, conf_from_args, output_file, parse_frames
from mrnetvlad.config import VARIANTS
from mrnetvlad.pipelines.fit_pca import FitPCAConfig


def register(sub) -> None:
    p = sub.add_parser("fit-pca", help="fit PCA-whitening on the training database, append it to a checkpoint",
                       description="Describe the TRAINING database (the one recorded in the checkpoint, or --dataset) "
                       "and fit PCA-whitening per variant; the test set is never used.")
    p.add_argument("--checkpoint", type=Path, required=True, help="trained mrnetvlad checkpoint")
    p.add_argument("--out", type=output_file, default=None, help="output checkpoint (default: replace --checkpoint atomically)")
    p.add_argument("--dataset", default=None, help="training dataset spec (default: the checkpoint's training set)")
    p.add_argument("--frames", type=parse_frames, default=None, help="START:STOP[:STEP]: the rows of the training dataset used (default: the checkpoint's training frames)")
    p.add_argument("--dim", type=int, help="output dimension")
    p.add_argument("--variant", dest="variants", action="append", choices=list(VARIANTS),
                   help="variants to fit, repeatable (default: BR and BR+MLR)")
    p.add_argument("--scales", default=None, help="pyramid for BR+MLR (default: the checkpoint's test scales)")
    p.add_argument("--batch-size", type=int, help="images per forward pass")
    add_config_args(p, FitPCAConfig, "fit-pca")
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.pipelines.fit_pca import main

    res = main(conf_from_args(FitPCAConfig, args), args.checkpoint, args.out)
    print(f"wrote {res['checkpoint']} (PCA {res['dims']} on {res['train_database']} training database images)")
    return 0
