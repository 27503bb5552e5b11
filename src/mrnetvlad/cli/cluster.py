"""``mrnetvlad cluster --dataset SPEC --out VOCAB.npz``."""

from __future__ import annotations

from mrnetvlad.cli.common import (
    add_config_args,
    add_model_args,
    add_vocabulary_seed_arg,
    conf_from_args,
    output_file,
    parse_frames,
)
from mrnetvlad.pipelines.cluster import ClusterRunConfig


def register(sub) -> None:
    p = sub.add_parser("cluster", help="k-means vocabulary of a training database (cached .npz)",
                       description="Sample L2-normalised conv5_3 features from the multi-resolution union of the "
                       "database images and cluster them with faiss k-means; the .npz is reused when it matches.")
    p.add_argument("--dataset", default=None, help="dataset spec (its database images are clustered); required "
                   "here or in --config")
    p.add_argument("--frames", type=parse_frames, default=None, help="START:STOP[:STEP] of the database rows")
    p.add_argument("--out", type=output_file, required=True, help="vocabulary cache .npz")
    p.add_argument("--checkpoint-out", type=output_file, default=None, help="also write the initialised model checkpoint")
    p.add_argument("--num-clusters", type=int, default=64, help="K")
    p.add_argument("--max-descriptors", type=int, default=50000, help="features clustered")
    p.add_argument("--niter", type=int, default=100, help="k-means iterations")
    # no --checkpoint: cluster fits the vocabulary of --weights' encoder (a checkpoint's PCA would not fit it)
    add_model_args(p, without=("checkpoint", "seed"))
    add_vocabulary_seed_arg(p, aliases=("--seed",))
    add_config_args(p, ClusterRunConfig, "cluster", required=("dataset",))
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.config import parse_resize
    from mrnetvlad.pipelines.cluster import main

    size = parse_resize(args.resize)
    args.resize = list(size) if size else None  # ModelConfig keeps [width, height]
    res = main(conf_from_args(ClusterRunConfig, args), args.out, args.checkpoint_out)
    print(f"{'reused' if res['reused'] else 'wrote'} {res['vocabulary']} (alpha {res['alpha']:.2f}, {res['num_images']} database images, "
          f"{res['precision']} features)")
    return 0
