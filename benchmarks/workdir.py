"""A scratch folder for timing the real ``extract`` command: the images copied in, a checkpoint
of the timing model, and a function that runs one extraction into a fresh output file."""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

from benchmarks.timing import Sizes
from mrnetvlad.models.checkpoint import save_checkpoint
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.pipelines import extract


@contextlib.contextmanager
def extract_setup(model: MRNetVLAD, paths: list[Path], sizes: Sizes, precision: str = "fp32",
                  variant: str = "BR") -> Iterator[tuple[Callable[[extract.ExtractConfig], None], extract.ExtractConfig]]:
    """Yield ``(run_extract, conf)``: ``run_extract(conf)`` runs ``extract`` over the images."""
    tmp = Path(tempfile.mkdtemp(prefix="mrnetvlad-bench-"))
    try:
        img_dir = tmp / "images"
        img_dir.mkdir()
        for i, p in enumerate(paths):
            shutil.copy(p, img_dir / f"{i:05d}{p.suffix}")
        ckpt = save_checkpoint(model, tmp / "model.pt")
        conf = extract.ExtractConfig(variant=variant, checkpoint=str(ckpt), resize="{}x{}".format(*sizes.p3_resize),
                                     batch_size=sizes.batch_size * 2, precision=precision)
        run_no = [0]

        def run_extract(c: extract.ExtractConfig) -> None:
            run_no[0] += 1
            extract.main(c, img_dir, tmp / f"out{run_no[0]}.h5", progress=False)

        yield run_extract, conf
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
