"""``mrnetvlad export``: the whole descriptor as an ONNX graph, optionally quantised to int8.

The graph takes float32 RGB ``(B, 3, H, W)`` in [0, 1] at the exported size (the batch axis is
dynamic) and returns the L2-normalised descriptor of one variant: input normalisation, the
pyramid, the backbone, MR-NetVLAD and a fitted PCA-whitening, exactly what ``extract`` computes.
The int8 graph (OpenVINO IR) has its convolutions quantised statically by NNCF, calibrated on
images the user gives (the database's); its descriptors are close to, not equal to, fp32.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import shutil
import sys
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from mrnetvlad.config import ScalesText, check_variant, from_dict, parse_resize
from mrnetvlad.data.images import iter_batches, list_images
from mrnetvlad.errors import MRNetVLADError, UnusedSetting
from mrnetvlad.io import atomic_path, check_not_input, check_writable_dir
from mrnetvlad.models.fingerprint import model_fingerprint
from mrnetvlad.models.int8 import (
    EXTRA_OUTPUTS,
    MAIN_OUTPUT,
    compile_cache_dir,
    compile_graph,
    fingerprint_key,
    int8_graph_path,
)
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.pipelines.common import make_model

log = logging.getLogger(__name__)

INPUT, OUTPUT = "images", MAIN_OUTPUT


@dataclass
class ExportConfig:
    """Settings of ``export``."""

    checkpoint: str | None = None  # required: the exported model (its encoder, vocabulary and PCA)
    variant: str = "BR"
    resize: str | None = "640x480"
    scales: ScalesText | None = None
    format: str = "onnx"
    opset: int = 17
    # int8: static quantisation calibrated on the images of this folder (e.g. the database)
    int8_calibration: str | None = None
    calibration_images: int = 64


class DescriptorGraph(nn.Module):
    """One variant of a model (and its :data:`EXTRA_OUTPUTS`) as a plain ``images -> descriptor``
    module (for tracing)."""

    def __init__(self, model: MRNetVLAD, variant: str) -> None:
        super().__init__()
        self.model = model
        self.variants = (variant, *EXTRA_OUTPUTS.get(variant, ()))

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.model.describe_batch(images, self.variants)
        return tuple(out[v] for v in self.variants)


def export_onnx(model: MRNetVLAD, variant: str, size: tuple[int, int], out: Path, opset: int = 17,
                source: str | None = None) -> Path:
    """Trace ``model``'s ``variant`` at ``size`` (width, height) into ``out`` (atomic), recording
    where it came from in the graph's metadata: ``mrnetvlad.fingerprint.VARIANT`` of each output,
    ``variant``, ``size``, ``scales`` and ``checkpoint`` (``source``; a graph beside a checkpoint
    refitted since could not be told from a fresh one)."""
    check_variant(variant)
    if variant == "BR+SPC":
        raise MRNetVLADError("variant: BR+SPC is not exported (688k-D descriptors); export BR or BR+MLR")
    if not bool(model.pool.initialised):
        raise MRNetVLADError("export: the model has no fitted vocabulary; export a checkpoint that has one "
                             "(e.g. from `mrnetvlad cluster --checkpoint-out`)")
    model = model.eval()
    model.set_precision("fp32")
    example = torch.rand(2, 3, size[1], size[0])
    graph = DescriptorGraph(model, variant).eval()
    outputs = [OUTPUT, *EXTRA_OUTPUTS.get(variant, ())]
    with atomic_path(out, ".onnx") as tmp, torch.no_grad(), warnings.catch_warnings():
        # the tracer warns at each shape check (input, levels, feature maps); at a fixed input
        # size they are constant by design, and the dynamic batch axis never enters them
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        torch.onnx.export(graph, (example,), str(tmp), input_names=[INPUT], output_names=outputs,
                          dynamic_axes={INPUT: {0: "batch"}, **{o: {0: "batch"} for o in outputs}}, opset_version=opset,
                          dynamo=False)
        import onnx

        graph_file = onnx.load(str(tmp))
        meta = {**{f"mrnetvlad.fingerprint.{o}": model_fingerprint(model, o) for o in (variant, *outputs[1:])},
                "mrnetvlad.variant": variant, "mrnetvlad.size": f"{size[0]}x{size[1]}",
                "mrnetvlad.scales": str(model.config.scales), "mrnetvlad.checkpoint": source or ""}
        for key, value in meta.items():
            graph_file.metadata_props.add(key=key, value=value)
        onnx.save(graph_file, str(tmp))
    return Path(out)


def quantise_int8(fp32_path: Path, images: list[Path], size: tuple[int, int], out: Path,
                  fingerprints: dict[str, str]) -> Path:
    """Static int8 quantisation of the convolutions but those of the image (NNCF, OpenVINO IR
    ``out``: .xml + .bin), calibrated on ``images``; the VLAD products, softmax and
    normalisations stay fp32 (stored as float32: OpenVINO would otherwise halve them to float16
    on disk; run in fp32, see :func:`mrnetvlad.models.int8.compile_graph`). The graph records the
    model's fingerprint of each variant it outputs (``fingerprints``; checked by ``--precision
    int8``) and is compiled once into its cache folder, so that the first extraction does not pay.

    OpenVINO runs int8 convolutions on AMX/VNNI; ONNX Runtime's int8 graph was slower than
    torch's bf16 here and quantising the VLAD products cost accuracy (docs/performance.md).
    """
    try:
        import nncf
        import openvino as ov
    except ImportError:
        raise MRNetVLADError("export int8: needs OpenVINO and NNCF: pip install 'mrnetvlad[int8]'") from None
    if not images:
        raise MRNetVLADError("int8_calibration: the calibration folder holds no images")
    core = ov.Core()
    model = core.read_model(str(fp32_path))
    keep_fp32 = sorted({op.get_type_name() for op in model.get_ops()} - {"Convolution"})
    # the convolutions of the image itself (3 input channels; one per pyramid level) stay fp32:
    # quantising them was most of int8's error (Corridor BR+MLR R@1 -1.8 -> -0.9 points)
    on_image = [op.get_friendly_name() for op in model.get_ops()
                if op.get_type_name() == "Convolution" and op.input(1).get_partial_shape()[1].get_length() <= 4]
    batches = [b.numpy() for _, b in iter_batches(images, size, 1, prefetch=False)]
    # NNCF logs each op it leaves unquantised at INFO, to stdout: ~190 lines for the
    # 10-level graph; its warnings and its progress bar stay
    nncf_log = logging.getLogger("nncf")
    level = nncf_log.level
    nncf_log.setLevel(max(level, logging.WARNING))
    # NNCF draws its progress bars (rich) on stdout: in a log or a pipe they were text lines
    quiet = contextlib.nullcontext() if sys.stdout.isatty() else contextlib.redirect_stdout(io.StringIO())
    try:
        with quiet:
            quantised = nncf.quantize(model, nncf.Dataset(batches), subset_size=len(batches),
                                      ignored_scope=nncf.IgnoredScope(types=keep_fp32, names=on_image))
    finally:
        nncf_log.setLevel(level)
    for variant, fingerprint in fingerprints.items():
        quantised.set_rt_info(fingerprint, fingerprint_key(variant))
    out = Path(out)
    tmp_dir = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}."))
    try:
        ov.save_model(quantised, str(tmp_dir / out.name), compress_to_fp16=False)
        for suffix in (".bin", ".xml"):  # the .xml names its .bin: it lands last
            os.replace(tmp_dir / out.with_suffix(suffix).name, out.with_suffix(suffix))
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    cache = compile_cache_dir(out)
    shutil.rmtree(cache, ignore_errors=True)  # blobs of a graph this export replaced
    cache.mkdir(exist_ok=True)
    compile_graph(out, fingerprints)
    return out


def int8_path(onnx_path: Path) -> Path:
    """Where ``export`` puts the int8 graph of ``onnx_path``: ``NAME.int8.xml``."""
    return onnx_path.with_name(onnx_path.name.removesuffix(".onnx") + ".int8.xml")


def default_out(checkpoint: str | Path, variant: str, size: tuple[int, int]) -> Path:
    """``MODEL.pth`` -> ``MODEL.BR.640x480.onnx``: where ``--precision int8`` finds the int8 graph."""
    return int8_graph_path(checkpoint, variant, *size).with_name(
        int8_graph_path(checkpoint, variant, *size).name.removesuffix(".int8.xml") + ".onnx")


def check_graph_replaceable(out: Path, source: str, fingerprint: str, variant: str) -> None:
    """Refuse to replace a graph of another model (``m.pt`` and ``m.pth`` have one default name:
    the second export replaced the first without a word). The graph of this model (its
    fingerprint; the checkpoint moved or linked), one exported from this checkpoint file before
    (a re-fit: that graph is stale) or one recording neither (an earlier release's) may go."""
    if not out.is_file():
        return
    import onnx

    try:
        props = {p.key: p.value for p in onnx.load(str(out), load_external_data=False).metadata_props}
    except Exception:  # not an ONNX file
        raise MRNetVLADError(f"--out {out}: holds something that is not an ONNX graph; give another --out or delete "
                             "it first") from None
    held, made_from = props.get(f"mrnetvlad.fingerprint.{variant}"), props.get("mrnetvlad.checkpoint")
    same_file = bool(made_from) and os.path.realpath(made_from) == os.path.realpath(source)
    if held and held != fingerprint and not same_file:
        raise MRNetVLADError(f"--out {out}: holds the graph of another model (fingerprint {held}, from {made_from or '?'}); "
                             "give another --out or delete it first")


def main(conf: ExportConfig | dict, out: str | Path | None = None) -> dict:
    """Export the descriptor graph to ``out`` (and the int8 graph beside it when calibrating)."""
    conf = from_dict(ExportConfig, conf)
    if conf.format != "onnx":
        raise MRNetVLADError(f"format: unknown {conf.format!r}, expected onnx")
    check_variant(conf.variant)
    if conf.calibration_images < 1:  # -5 calibrated on all but the last five
        raise MRNetVLADError(f"calibration_images: expected >= 1, got {conf.calibration_images}")
    if conf.int8_calibration is None and conf.calibration_images != ExportConfig.calibration_images:
        raise UnusedSetting("calibration_images", "no int8 graph is calibrated without --int8-calibration DIR",
                            f"--calibration-images {conf.calibration_images}")
    if conf.scales is not None and conf.variant != "BR+MLR":  # BR's graph has no pyramid
        raise UnusedSetting("scales", f"the {conf.variant} graph describes one resolution", f"--scales {conf.scales}")
    size = parse_resize(conf.resize)
    if size is None:
        raise MRNetVLADError("resize: an exported graph has a fixed input size; give --resize WxH")
    if conf.checkpoint is None:
        raise MRNetVLADError("checkpoint: export needs a fitted model; give --checkpoint M.pth (`mrnetvlad cluster "
                             "--checkpoint-out M.pth` makes one of ImageNet weights and a k-means vocabulary)")
    out = Path(out) if out is not None else default_out(conf.checkpoint, conf.variant, size)
    if out.suffix.lower() != ".onnx":  # --out mm.pth replaced the trained checkpoint with the graph
        raise MRNetVLADError(f"--out {out}: expected an .onnx file name")
    check_writable_dir(out, "export")
    check_not_input(out, [conf.checkpoint], "--out")
    images = None  # the calibration images, listed before anything is exported (a bad folder left the .onnx)
    if conf.int8_calibration is not None:
        images = list_images(Path(conf.int8_calibration), "calibration folder", recursive=True)[: conf.calibration_images]
    model = make_model("auto", conf.checkpoint, conf.scales, conf.resize)
    check_graph_replaceable(out, os.path.abspath(conf.checkpoint), model_fingerprint(model, conf.variant), conf.variant)
    export_onnx(model, conf.variant, size, out, conf.opset, source=os.path.abspath(conf.checkpoint))
    result = {"onnx": str(out), "variant": conf.variant, "size": list(size), "dim": model.descriptor_dim(conf.variant)}
    if images is not None:
        variants = (conf.variant, *EXTRA_OUTPUTS.get(conf.variant, ()))
        int8 = quantise_int8(out, images, size, int8_path(out), {v: model_fingerprint(model, v) for v in variants})
        result["int8"] = str(int8)
    log.info("export: %s", result)
    return result
