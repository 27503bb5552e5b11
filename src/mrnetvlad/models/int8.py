"""Running the int8 descriptor graphs that ``mrnetvlad export --int8-calibration`` writes.

An int8 graph is one variant of one checkpoint at one input size (OpenVINO IR). It is found
beside the checkpoint by name: ``MODEL.pth`` -> ``MODEL.BR.640x480.int8.xml``; ``--precision
int8`` uses it wherever such a file is present, and says how to make it where it is not. The
graph records the fingerprint of the model it was exported from; a checkpoint trained or
re-fitted since (or other ``--scales``) is refused rather than silently described by the old
graph. OpenVINO keeps the compiled graph in ``MODEL.BR.640x480.int8.cache/`` when that folder is
writable (``export`` makes it): compiling again takes 0.04 instead of 0.10-0.14 s here.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io.modes import current_umask


def int8_graph_path(checkpoint: str | Path, variant: str, width: int, height: int) -> Path:
    """The int8 graph of ``checkpoint``'s ``variant`` at ``width`` x ``height``."""
    checkpoint = Path(checkpoint)
    stem = checkpoint.name.removesuffix(checkpoint.suffix)
    return checkpoint.with_name(f"{stem}.{variant}.{width}x{height}.int8.xml")


#: Extra outputs a variant's graph carries: the BR+MLR graph also gives BR (its base level is
#: encoded anyway), so ``--precision int8`` describes both from one pass per image.
EXTRA_OUTPUTS = {"BR+MLR": ("BR",)}
#: The name of a graph's main output (its own variant's descriptor); extra outputs are named by variant.
MAIN_OUTPUT = "descriptor"


def fingerprint_key(variant: str) -> list[str]:
    """Where the fingerprint of the exported model's ``variant`` sits in the graph's run-time info."""
    return ["mrnetvlad", "fingerprint", variant]


def compile_cache_dir(graph: Path) -> Path:
    """OpenVINO's compiled-model cache of ``graph`` (``X.int8.xml`` -> ``X.int8.cache``)."""
    return graph.with_suffix(".cache")


def compile_graph(path: Path, fingerprints: dict[str, str]):
    """Compile the int8 graph ``path`` for the CPU, refusing one exported from another model:
    ``fingerprints`` is this model's ``{variant: fingerprint}`` of each output asked for."""
    try:
        import openvino as ov
    except ImportError:
        raise MRNetVLADError("precision int8: needs OpenVINO: pip install 'mrnetvlad[int8]'") from None
    core = ov.Core()
    graph = core.read_model(str(path))
    for variant, fingerprint in fingerprints.items():
        key = fingerprint_key(variant)
        have = graph.get_rt_info(key).astype(str) if graph.has_rt_info(key) else None
        if have != fingerprint:
            why = "records no model fingerprint (exported by an older mrnetvlad)" if have is None else (
                f"was exported from another model (fingerprint {have}, this model is {fingerprint})")
            raise MRNetVLADError(f"precision int8: the int8 graph {path} {why}; export it again with `mrnetvlad export "
                                 f"--checkpoint CHECKPOINT --int8-calibration DATABASE_DIR`")
    cache = compile_cache_dir(path)
    cached = cache.is_dir() and os.access(cache, os.W_OK)
    if cached:
        core.set_property({"CACHE_DIR": str(cache)})
    # OpenVINO runs what is not quantised in bf16 on CPUs with AMX unless told otherwise: the VLAD
    # products and normalisations in bf16 cost 0.9 points of Corridor BR+MLR R@1 (f32: no
    # measurable time, 0.161 vs 0.179 s for 8 images at 320x240)
    compiled = core.compile_model(str(path), "CPU", {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": "f32"})
    if cached:  # OpenVINO writes its blobs 0440 whatever the umask (under umask 077 the group could read them)
        for blob in cache.iterdir():
            with contextlib.suppress(OSError):  # another user's blob stays as it is
                if blob.is_file() and blob.stat().st_uid == os.geteuid():
                    os.chmod(blob, 0o444 & ~current_umask())
    return compiled


class Int8Graphs:
    """The compiled int8 graphs of one checkpoint, loaded on first use; ``fingerprint(variant)``
    is the model's, which each graph must have been exported from."""

    def __init__(self, checkpoint: str | Path, fingerprint: Callable[[str], str]) -> None:
        self.checkpoint = Path(checkpoint)
        self.fingerprint = fingerprint
        self.compiled: dict[Path, object] = {}

    def describe(self, images: torch.Tensor, variants: Sequence[str]) -> dict[str, torch.Tensor]:
        """Descriptors ``{variant: (B, dim)}`` of a (B, 3, H, W) RGB batch in [0, 1]; a graph
        whose extra outputs hold other asked variants gives them from the same pass."""
        out: dict[str, torch.Tensor] = {}
        x = images.detach().cpu().float().numpy()
        w, h = images.shape[-1], images.shape[-2]
        for variant in sorted(variants, key=lambda v: v not in EXTRA_OUTPUTS):  # graphs with extras first
            if variant in out:
                continue
            source = self._source(variant, w, h)
            graph = self._graph(source, w, h)
            result = graph(x)
            for port in graph.outputs:
                name = source if port.get_any_name() == MAIN_OUTPUT else port.get_any_name()
                if name in variants and name not in out:
                    out[name] = torch.from_numpy(result[port].copy())
        return out

    def _source(self, variant: str, w: int, h: int) -> str:
        """The variant whose graph gives ``variant``: its own, else one carrying it as an extra
        output (BR from the BR+MLR graph when only that one was exported)."""
        if int8_graph_path(self.checkpoint, variant, w, h).is_file():
            return variant
        for other, extras in EXTRA_OUTPUTS.items():
            if variant in extras and int8_graph_path(self.checkpoint, other, w, h).is_file():
                return other
        return variant  # missing: _graph names the export command

    def _graph(self, variant: str, w: int, h: int):
        path = int8_graph_path(self.checkpoint, variant, w, h)
        if path not in self.compiled:
            if not path.is_file():
                raise MRNetVLADError(
                    f"precision int8: no int8 graph {path}; make it with `mrnetvlad export --checkpoint {self.checkpoint} "
                    f"--variant {variant} --resize {w}x{h} --int8-calibration DATABASE_DIR`"
                )
            self.compiled[path] = compile_graph(path, {v: self.fingerprint(v) for v in (variant, *EXTRA_OUTPUTS.get(variant, ()))})
        return self.compiled[path]
