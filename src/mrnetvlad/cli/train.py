"""``mrnetvlad train (--config FILE | --preset NAME) --out DIR [--resume]``."""

from __future__ import annotations

from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("train", help="triplet-train MR-NetVLAD from a config or preset (then PCA and test)",
                       description="Vocabulary k-means, GPS-mined triplet training with the low-resolution pyramid, "
                       "optional PCA-whitening fit on the training database and a test Recall@N, as the config says. "
                       "Launch with torchrun for multi-GPU DDP.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--config", type=Path, default=None, help="training YAML (fields of TrainConfig)")
    src.add_argument("--preset", default=None, help="a shipped preset, e.g. pitts30k-l10, pitts30k-l1, nordland64-smoke")
    p.add_argument("--out", type=Path, default=None, help="output folder (checkpoints, history.json, results.json)")
    p.add_argument("--resume", type=Path, default=None, metavar="DIR",
                   help="continue the run in DIR from DIR/last.pth, with the config stored there")
    p.add_argument("--epochs", type=int, default=None, help="override epochs")
    p.add_argument("--scales", default=None, help="override model.scales (e.g. 1, '1,2,4', 1-10, gaussian:2)")
    p.add_argument("--device", default=None, help="override device (cpu, cuda, cuda:0)")
    p.add_argument("--seed", type=int, default=None, help="override seed")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args) -> int:
    import json

    from mrnetvlad.errors import MRNetVLADError
    from mrnetvlad.pipelines.train import load_train_config, main
    from mrnetvlad.training.distributed import distributed_context

    over = {"epochs": args.epochs, "model.scales": args.scales, "device": args.device, "seed": args.seed}
    if args.resume is not None:
        from mrnetvlad.config import from_dict
        from mrnetvlad.models.checkpoint import read_checkpoint
        from mrnetvlad.training.trainer import TrainConfig

        data = read_checkpoint(Path(args.resume) / "last.pth")
        if "train_config" not in data or not isinstance(data["train_config"], str):
            raise MRNetVLADError(f"--resume {args.resume}: last.pth holds no training config")
        conf_dict = json.loads(data["train_config"])
        for k, v in over.items():
            if v is not None and not k.startswith("model."):
                conf_dict[k] = v
        conf = from_dict(TrainConfig, conf_dict)
        out = Path(args.resume)
    else:
        if args.out is None:
            raise MRNetVLADError("train: --out DIR is required (or --resume DIR)")
        conf = load_train_config(args.config, args.preset, over)
        out = args.out
    with distributed_context(conf.device) as (rank, world, device):
        conf.device = device
        res = main(conf, out, resume=args.resume is not None, progress=not args.no_progress, dist=(rank, world))
    if rank == 0:
        for v, r in (res.get("test") or {}).items():
            rec = "  ".join(f"R@{n} {100 * x:.1f}" for n, x in r["recalls"].items())
            print(f"{v:8s} {rec}")
        print(f"wrote {out}/best.pth and {out}/results.json")
    return 0
