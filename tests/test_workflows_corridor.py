"""The two-file workflow on real Corridor images (frames 0-11 of both traverses at 128x96,
random weights, so that it is fast): the database extracted, the queries extracted with the
database's vocabulary, paired, and checked against ``evaluate`` with the same settings."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest

from mrnetvlad.data.registry import load_dataset
from mrnetvlad.io.features import list_names, read_descriptors, read_fingerprint
from mrnetvlad.io.pairs import read_pairs
from mrnetvlad.pipelines import extract, pairs
from mrnetvlad.pipelines.evaluate import (
    EvaluateConfig,
    feature_file_descriptors,
    method_descriptors,
    score_and_write,
)

FRAMES = 12
SETTINGS = {"weights": "random", "scales": "1,2", "resize": "128x96", "variant": "BR", "batch_size": 8, "seed": 0}


@pytest.fixture(scope="module")
def corridor(data_dir: Path, tmp_path_factory) -> Path:
    """``query/`` and ``ref/`` with the first FRAMES real frames of each (same names = same place)."""
    root = tmp_path_factory.mktemp("corridor")
    for side in ("query", "ref"):
        (root / side).mkdir()
        for i in range(FRAMES):
            shutil.copy(data_dir / "corridor" / side / f"{i:07d}.jpg", root / side)
    return root


def _md5(path: Path) -> str:
    return hashlib.md5(path.read_bytes()).hexdigest()


def test_two_files_pairs_and_evaluate_agree(corridor: Path, tmp_path: Path) -> None:
    db, q = tmp_path / "db.h5", tmp_path / "q.h5"
    extract.main({**SETTINGS, "prefix": "ref/"}, corridor / "ref", db, progress=False)
    vocab = tmp_path / "db.h5.vocabulary.npz"
    md5 = _md5(vocab)
    extract.main({**SETTINGS, "prefix": "query/", "vocabulary": str(vocab)}, corridor / "query", q, progress=False)
    assert _md5(vocab) == md5  # read only: byte-identical
    fingerprint = read_fingerprint(db)
    assert fingerprint is not None and read_fingerprint(q) == fingerprint

    pairs.main({"top_k": 1}, q, db, tmp_path / "pairs.txt")
    rows = read_pairs(tmp_path / "pairs.txt")
    assert len(rows) == FRAMES and all(a.startswith("query/") and b.startswith("ref/") for a, b in rows)
    within = sum(abs(int(Path(a).stem) - int(Path(b).stem)) <= 2 for a, b in rows)

    # evaluate with the same settings (ground truth: +-2 frames, as Corridor's)
    spec = f"traverses:{corridor / 'query'},{corridor / 'ref'},2"
    dataset = load_dataset(spec)
    conf = EvaluateConfig(dataset=spec, variants=["BR"], resize="128x96", scales="1,2", weights="random",
                          batch_size=8, seed=0, bootstrap=0)
    outputs = method_descriptors(dataset, conf, progress=False)
    res = score_and_write(dataset, outputs, conf, tmp_path / "r.json")
    assert res["fingerprint"] == fingerprint  # evaluate built the same model (its own k-means on the database)
    assert within == round(res["recalls"]["1"] * FRAMES)
    assert within >= FRAMES // 2  # the true matches are kept (nothing masks query/x against ref/x)

    feats = score_and_write(dataset, feature_file_descriptors(dataset, EvaluateConfig(dataset=spec, features=f"{q},{db}",
                                                                               bootstrap=0)), conf)
    assert feats["fingerprint"] == fingerprint and feats["recalls"]["1"] == res["recalls"]["1"]

    # one query described alone (its own folder, with the database's vocabulary) equals evaluate's
    alone_dir = tmp_path / "alone"
    alone_dir.mkdir()
    shutil.copy(corridor / "query" / "0000007.jpg", alone_dir)
    alone = tmp_path / "alone.h5"
    extract.main({**SETTINGS, "vocabulary": str(vocab)}, alone_dir, alone, progress=False)
    assert list_names(alone) == ["0000007.jpg"] and read_fingerprint(alone) == fingerprint
    mine = read_descriptors(alone, ["0000007.jpg"])[0]
    theirs = outputs["BR"].queries[7]
    assert np.abs(mine - theirs).max() <= 1e-6
    assert np.abs(read_descriptors(q, ["query/0000007.jpg"])[0] - theirs).max() <= 1e-6
    assert _md5(vocab) == md5
