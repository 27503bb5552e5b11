"""``mrnetvlad train (--config FILE | --preset NAME) --out DIR [--resume]``."""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.cli.common import conf_from_args
from mrnetvlad.config import list_presets
from mrnetvlad.models.backbones import backbone_names
from mrnetvlad.models.precision import PRECISIONS


def register(sub) -> None:
    p = sub.add_parser("train", help="triplet-train MR-NetVLAD from a config or preset (then PCA and test)",
                       description="Vocabulary k-means, GPS-mined triplet training with the low-resolution pyramid, "
                       "optional PCA-whitening fit on the training database and a test Recall@N, as the config says. "
                       "Launch with torchrun for multi-GPU DDP.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--config", type=Path, default=None, metavar="YAML", help="training YAML (fields of TrainConfig)")
    src.add_argument("--preset", default=None, help=f"a shipped preset, one of: {', '.join(list_presets())}")
    p.add_argument("--out", type=Path, default=None, help="output folder (checkpoints, history.json, results.json)")
    p.add_argument("--resume", type=Path, default=None, metavar="DIR",
                   help="continue the run in DIR from DIR/last.pth, with the config stored there")
    p.add_argument("--epochs", type=int, default=None, help="override epochs")
    p.add_argument("--scales", dest="model.scales", default=None,
                   help="override model.scales (e.g. 1, '1,2,4', 1-10, gaussian:2)")
    p.add_argument("--backbone", dest="model.backbone", default=None, choices=backbone_names(),
                   help="override the encoder (model.backbone)")
    p.add_argument("--device", default=None, help="override device (cpu, cuda, cuda:0)")
    p.add_argument("--precision", default=None, choices=list(PRECISIONS),
                   help="encoder arithmetic (fp32, bf16, auto): cache refreshes, evaluations, training forwards")
    p.add_argument("--seed", type=int, default=None, help="override seed")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.config import load_preset, load_yaml
    from mrnetvlad.errors import MRNetVLADError, UnusedSetting
    from mrnetvlad.pipelines.train import TrainConfig, main, read_epoch, read_train_config
    from mrnetvlad.training.distributed import distributed_context

    if args.resume is not None:
        # a resumed run keeps the settings and model it was started with: what would change them is refused
        fixed = {"--config": args.config, "--preset": args.preset, "--scales": vars(args).pop("model.scales"),
                 "--backbone": vars(args).pop("model.backbone"),
                 "--out": None if args.out is None or Path(args.out).resolve() == Path(args.resume).resolve() else args.out}
        given = [f"{flag} {value}" for flag, value in fixed.items() if value is not None]
        if given:
            raise UnusedSetting(f"train --resume {args.resume}", "the run keeps the settings it was started with "
                                "(its last.pth)", ", ".join(given))
        base = read_train_config(Path(args.resume) / "last.pth")
        if args.seed is not None and args.seed != base.get("seed"):  # the random state is last.pth's: it never ran
            raise UnusedSetting(f"train --resume {args.resume}", f"the run continues the random state of its last.pth "
                                f"(seed {base.get('seed')})", f"--seed {args.seed}")
        conf = conf_from_args(TrainConfig, args, base=base)
        done = read_epoch(Path(args.resume) / "last.pth")
        if done is not None and conf.epochs < done:  # it exited 0 and recorded the smaller count
            raise MRNetVLADError(f"epochs: run {args.resume} has already trained {done} epochs; give --epochs >= {done} "
                                 "(the total to reach)")
        if done is not None and conf.epochs == done and (Path(args.resume) / "results.json").is_file():
            # it trained nothing, then fitted best.pth's PCA again and replaced results.json (in another precision)
            raise MRNetVLADError(f"epochs: run {args.resume} has finished its {done} epochs and written its results; "
                                 f"give --epochs > {done} to train on, or test it with `mrnetvlad evaluate --checkpoint "
                                 f"{Path(args.resume) / 'best.pth'}`")
        out = Path(args.resume)
    else:
        if args.out is None:
            raise MRNetVLADError("train: --out DIR is required (or --resume DIR)")
        if (args.config is None) == (args.preset is None):
            raise MRNetVLADError("train: give exactly one of --config FILE or --preset NAME")
        base = load_yaml(args.config) if args.config is not None else load_preset(args.preset)
        conf = conf_from_args(TrainConfig, args, base=base, source=str(args.config or f"preset {args.preset}"))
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
