"""``mrnetvlad export --checkpoint MODEL.pth --format onnx --variant BR --resize WxH --out model.onnx``."""

from __future__ import annotations

from mrnetvlad.cli.common import add_config_args, add_variant_arg, conf_from_args, output_file
from mrnetvlad.pipelines.export import ExportConfig


def register(sub) -> None:
    p = sub.add_parser("export", help="the whole descriptor as an ONNX graph (optionally int8)",
                       description="Exports normalisation, pyramid, encoder, MR-NetVLAD and PCA of one variant as "
                       "an ONNX graph: float32 RGB (B, 3, H, W) in [0, 1] at the exported size -> L2-normalised "
                       "descriptor, dynamic batch. --int8-calibration DIR also writes NAME.int8.xml "
                       "(OpenVINO IR, convolutions quantised by NNCF on those images).")
    p.add_argument("--checkpoint", help="mrnetvlad checkpoint (encoder, vocabulary and PCA; a vocabulary of "
                   "ImageNet weights becomes one with `mrnetvlad cluster --checkpoint-out`)")
    p.add_argument("--format", choices=["onnx"], help="graph format")
    add_variant_arg(p)
    p.add_argument("--resize", help="the graph's input size WxH (default: the size the checkpoint was made at, "
                   "else %(default)s)")
    p.add_argument("--scales", help="pyramid for BR+MLR (default: the checkpoint's)")
    p.add_argument("--int8-calibration", metavar="DIR", help="also write an int8 graph calibrated on these images")
    p.add_argument("--calibration-images", type=int, help="how many calibration images to use")
    p.add_argument("--out", type=output_file, default=None,
                   help="output .onnx file (default: beside the checkpoint, MODEL.VARIANT.WxH.onnx, where "
                   "--precision int8 finds the int8 graph)")
    add_config_args(p, ExportConfig, "export", required=("checkpoint",))
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.pipelines.export import main

    res = main(conf_from_args(ExportConfig, args), args.out)
    print(f"wrote {res['onnx']}" + (f" and {res['int8']}" if "int8" in res else ""))
    return 0
