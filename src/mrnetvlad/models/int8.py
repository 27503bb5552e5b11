"""Running the int8 descriptor graphs that ``mrnetvlad export --int8-calibration`` writes.

An int8 graph is one variant of one checkpoint at one input size (OpenVINO IR). It is found
beside the checkpoint by name: ``MODEL.pth`` -> ``MODEL.BR.640x480.int8.xml``; ``--precision
int8`` uses it wherever such a file is present, and says how to make it where it is not.
"""

from __future__ import annotations

from pathlib import Path

import torch

from mrnetvlad.errors import MRNetVLADError


def int8_graph_path(checkpoint: str | Path, variant: str, width: int, height: int) -> Path:
    """The int8 graph of ``checkpoint``'s ``variant`` at ``width`` x ``height``."""
    checkpoint = Path(checkpoint)
    stem = checkpoint.name.removesuffix(checkpoint.suffix)
    return checkpoint.with_name(f"{stem}.{variant}.{width}x{height}.int8.xml")


class Int8Graphs:
    """The compiled int8 graphs of one checkpoint, loaded on first use."""

    def __init__(self, checkpoint: str | Path) -> None:
        self.checkpoint = Path(checkpoint)
        self.compiled: dict[Path, object] = {}

    def descriptors(self, images: torch.Tensor, variant: str) -> torch.Tensor:
        """Descriptors (B, dim) of a (B, 3, H, W) RGB batch in [0, 1]."""
        h, w = images.shape[-2:]
        path = int8_graph_path(self.checkpoint, variant, w, h)
        if path not in self.compiled:
            if not path.is_file():
                raise MRNetVLADError(
                    f"precision int8: no int8 graph {path}; make it with `mrnetvlad export --checkpoint {self.checkpoint} "
                    f"--variant {variant} --resize {w}x{h} --int8-calibration DATABASE_DIR`"
                )
            try:
                import openvino as ov
            except ImportError:
                raise MRNetVLADError("precision int8: needs OpenVINO: pip install 'mrnetvlad[int8]'") from None
            self.compiled[path] = ov.Core().compile_model(str(path), "CPU", {"PERFORMANCE_HINT": "LATENCY"})
        out = self.compiled[path](images.detach().cpu().float().numpy())[0]
        return torch.from_numpy(out.copy())
