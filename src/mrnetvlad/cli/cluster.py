"""``mrnetvlad cluster --dataset SPEC --out VOCAB.npz``."""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.cli.common import add_model_args


def register(sub) -> None:
    p = sub.add_parser("cluster", help="k-means vocabulary of a training database (cached .npz)",
                       description="Sample L2-normalised conv5_3 features from the multi-resolution union of the "
                       "database images and cluster them with faiss k-means; the .npz is reused when it matches.")
    p.add_argument("--dataset", required=True, help="dataset spec (its database images are clustered)")
    p.add_argument("--frames", default=None, help="START:STOP[:STEP] of the database rows")
    p.add_argument("--out", type=Path, required=True, help="vocabulary cache .npz")
    p.add_argument("--checkpoint-out", type=Path, default=None, help="also write the initialised model checkpoint")
    p.add_argument("--num-clusters", type=int, default=64, help="K (default 64)")
    p.add_argument("--max-descriptors", type=int, default=50000, help="features clustered (default 50000)")
    p.add_argument("--niter", type=int, default=100, help="k-means iterations (default 100)")
    add_model_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.config import parse_resize
    from mrnetvlad.models.config import ModelConfig
    from mrnetvlad.pipelines.cluster import main
    from mrnetvlad.training.clustering import ClusterConfig

    size = parse_resize(args.resize)
    conf = ModelConfig(num_clusters=args.num_clusters, scales=args.scales or "1-10", resize=list(size) if size else None,
                       weights=args.weights, skip_small_levels=args.skip_small_levels)
    frames = [int(x) for x in args.frames.split(":")] if args.frames else None
    res = main(args.dataset, args.out, conf, ClusterConfig(max_descriptors=args.max_descriptors, niter=args.niter,
               seed=args.seed, batch_size=args.batch_size), frames, args.checkpoint_out)
    print(f"wrote {res['vocabulary']} (alpha {res['alpha']:.2f}, {res['num_images']} database images)")
    return 0
