"""``mrnetvlad fit-pca --checkpoint FILE [--dataset SPEC]``."""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.config import VARIANTS


def register(sub) -> None:
    p = sub.add_parser("fit-pca", help="fit PCA-whitening on the training database, append it to a checkpoint",
                       description="Describe the TRAINING database (the one recorded in the checkpoint, or --dataset) "
                       "and fit PCA-whitening per variant; the test set is never used.")
    p.add_argument("--checkpoint", type=Path, required=True, help="trained mrnetvlad checkpoint")
    p.add_argument("--out", type=Path, default=None, help="output checkpoint (default: replace --checkpoint atomically)")
    p.add_argument("--dataset", default=None, help="training dataset spec (default: the checkpoint's training set)")
    p.add_argument("--frames", default=None, help="START:STOP[:STEP] of the training set")
    p.add_argument("--dim", type=int, default=4096, help="output dimension (default 4096)")
    p.add_argument("--variant", action="append", choices=list(VARIANTS), help="variants to fit (default BR and BR+MLR)")
    p.add_argument("--scales", default=None, help="pyramid for BR+MLR (default: the checkpoint's test scales)")
    p.add_argument("--batch-size", type=int, default=8, help="images per forward pass")
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.pipelines.fit_pca import main

    frames = [int(x) for x in args.frames.split(":")] if args.frames else None
    res = main(args.checkpoint, args.out, args.dataset, frames, args.dim, tuple(args.variant or ("BR", "BR+MLR")),
               args.scales, args.batch_size)
    print(f"wrote {res['checkpoint']} (PCA {res['dims']} on {res['train_database']} training database images)")
    return 0
