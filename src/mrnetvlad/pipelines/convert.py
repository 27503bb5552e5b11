"""``mrnetvlad convert``: released checkpoints of other implementations -> mrnetvlad checkpoint.
See :mod:`mrnetvlad.weights.released` for the layouts and the ``--trust-checkpoint`` rule."""

from __future__ import annotations

from pathlib import Path

from mrnetvlad.io import check_not_input
from mrnetvlad.weights.released import convert


def main(src: str | Path, out: str | Path, wpca: str | Path | None = None, flags: str | Path | None = None,
         trust: bool = False, scales: str | None = None, resize: list[int] | None = None) -> dict:
    """Convert and write ``out``; returns a summary."""
    check_not_input(Path(out), [src, wpca, flags], "--out")  # --out SRC replaced the released checkpoint
    model = convert(src, out, wpca, flags, trust, scales, resize)
    return {"checkpoint": str(out), "num_clusters": model.config.num_clusters, "scales": model.config.scales,
            "pca": model.whitening_shapes()}
