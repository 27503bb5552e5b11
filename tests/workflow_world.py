"""The two-command workflows' world: eight database places and their noisy queries, described
apart (the database fits the vocabulary, the queries read it). Each workflow test module makes
it once, in its own module-scoped fixtures."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
from PIL import Image

from mrnetvlad.cli.main import main as cli

MODEL = ["--weights", "random", "--scales", "1,2", "--resize", "64x48", "--batch-size", "4"]
N = 8  # 8 images x 14 conv5_3 features >= the 64 k-means centres


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli(argv)
    return code, out.getvalue(), err.getvalue()


def make_places(root: Path) -> Path:
    """``db/00.png ...`` and ``query/00.png ...`` in ``root``: each query is its database image plus noise."""
    rng = np.random.default_rng(0)
    for folder in ("db", "query"):
        (root / folder).mkdir()
    for i in range(N):
        img = rng.integers(0, 256, (48, 64, 3)).astype(np.int16)
        Image.fromarray(img.astype(np.uint8)).save(root / "db" / f"{i:02d}.png")
        noisy = np.clip(img + rng.integers(-12, 13, img.shape), 0, 255).astype(np.uint8)
        Image.fromarray(noisy).save(root / "query" / f"{i:02d}.png")
    return root


def make_two_files(places: Path, out: Path) -> dict:
    """The database extracted into ``out`` (vocabulary fitted on it), then the queries with its vocabulary."""
    db, q = out / "db.h5", out / "q.h5"
    assert run_cli(["extract", str(places / "db"), "--out", str(db), "--prefix", "db/", *MODEL])[0] == 0
    vocab = out / "db.h5.vocabulary.npz"
    before = vocab.read_bytes()
    code, _, err = run_cli(["extract", str(places / "query"), "--out", str(q), "--prefix", "query/",
                            "--vocabulary", str(vocab), *MODEL])
    assert code == 0, err
    return {"db": db, "q": q, "vocab": vocab, "vocab_before": before, "dir": out}
