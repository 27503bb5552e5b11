"""``mrnetvlad convert SRC --out FILE [--wpca FILE] [--flags flags.json] [--trust-checkpoint]``."""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.cli.common import output_file


def register(sub) -> None:
    p = sub.add_parser("convert", help="convert a released NetVLAD / Patch-NetVLAD / MultiRes-NetVLAD checkpoint",
                       description="Read checkpoint.pth.tar-style files (encoder.N.*, pool.centroids, pool.conv.weight, "
                       "WPCA.0.*; 'module.' prefixes stripped, K inferred) with torch.load(weights_only=True) and "
                       "write a mrnetvlad checkpoint giving the same descriptors.")
    p.add_argument("src", type=Path, help="released checkpoint (e.g. checkpoint.pth.tar)")
    p.add_argument("--out", type=output_file, required=True, help="mrnetvlad checkpoint to write")
    p.add_argument("--wpca", type=Path, default=None, help="PCA file (e.g. checkpoint_WPCA_4096.pth.tar)")
    p.add_argument("--flags", type=Path, default=None, help="the release's flags.json (density_L gives the scales)")
    p.add_argument("--scales", default=None, help="pyramid, overriding flags.json")
    p.add_argument("--resize", default="640x480", help="input size stored in the checkpoint")
    p.add_argument("--trust-checkpoint", action="store_true",
                   help="allow torch.load(weights_only=False) when the safe load fails: this can run code from the "
                   "file; only for files from a source you trust")
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.config import parse_resize
    from mrnetvlad.pipelines.convert import main

    size = parse_resize(args.resize)
    res = main(args.src, args.out, args.wpca, args.flags, args.trust_checkpoint, args.scales, list(size) if size else None)
    print(f"wrote {res['checkpoint']} (K={res['num_clusters']}, scales {res['scales']}, PCA {res['pca'] or 'none'})")
    return 0
