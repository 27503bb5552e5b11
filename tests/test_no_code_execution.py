"""Files cannot run code: crafted pickles in a checkpoint or a ground-truth ``.npy`` are refused
(one-line error, exit 2) and the file their ``__reduce__`` would create is never written."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from test_bad_inputs import SIZE, error_line, run_cli, save_png


class Touch:
    """Unpickling this creates ``path`` (with os.system, like a real attack)."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


class TouchPathlib:
    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def __reduce__(self):
        return (Path.touch, (self.path,))


@pytest.fixture()
def images(tmp_path: Path) -> Path:
    for i in range(2):
        save_png(tmp_path / "images" / f"{i}.png", i, SIZE)
    return tmp_path / "images"


def _crafted_checkpoint(path: Path, marker: Path, kind: str) -> Path:
    payload = Touch(marker) if kind == "os.system" else TouchPathlib(marker)
    torch.save({"format": "mrnetvlad-checkpoint", "state_dict": {}, "config": payload}, path)
    return path


@pytest.mark.parametrize("kind", ["os.system", "pathlib"])
@pytest.mark.parametrize("flag", ["--checkpoint", "--weights"])
def test_crafted_checkpoint_refused(tmp_path: Path, images: Path, flag: str, kind: str) -> None:
    marker = tmp_path / "pwned"
    ck = _crafted_checkpoint(tmp_path / "evil.pth", marker, kind)
    code, _, err = run_cli(["extract", str(images), "--out", str(tmp_path / "out" / "f.h5"), flag, str(ck),
                            "--scales", "1", "--resize", "64x48", "--vocabulary", str(tmp_path / "v.npz")])
    line = error_line(err)
    assert code == 2, err
    assert "Traceback" not in err
    assert "evil.pth" in line and ("weights-only" in line or "loaded safely" in line), line
    assert not marker.exists()
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def test_convert_refuses_pickle_without_trust(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    src = tmp_path / "checkpoint.pth.tar"
    torch.save({"state_dict": {}, "optimizer": Touch(marker)}, src)
    code, _, err = run_cli(["convert", str(src), "--out", str(tmp_path / "conv.pth")])
    line = error_line(err)
    assert code == 2, err
    assert "checkpoint.pth.tar" in line and "--trust-checkpoint" in line, line
    assert not marker.exists()
    assert not (tmp_path / "conv.pth").exists()


@pytest.mark.parametrize("kind", ["os.system", "pathlib"])
def test_crafted_vprbench_gt_refused(tmp_path: Path, kind: str) -> None:
    marker = tmp_path / "pwned"
    folder = tmp_path / "vpr"
    save_png(folder / "query" / "0.png", 0, SIZE)
    save_png(folder / "ref" / "0.png", 1, SIZE)
    gt = np.empty((1, 2), dtype=object)
    gt[0, 0] = 0
    gt[0, 1] = Touch(marker) if kind == "os.system" else TouchPathlib(marker)
    np.save(folder / "ground_truth_new.npy", gt, allow_pickle=True)
    assert not marker.exists()
    code, _, err = run_cli(["evaluate", "--dataset", f"vprbench:{folder}", "--json", str(tmp_path / "r.json"),
                            "--weights", "random", "--scales", "1", "--resize", "64x48"])
    line = error_line(err)
    assert code == 2, err
    assert "ground_truth_new.npy" in line and "refused to unpickle" in line, line
    assert not marker.exists()
    assert not (tmp_path / "r.json").exists()
    # the bare pickle (not a .npy) is refused by the same reader
    raw = tmp_path / "raw.npy"
    raw.write_bytes(pickle.dumps(Touch(marker)))
    from mrnetvlad.data.safe_pickle import load_object_npy
    from mrnetvlad.errors import MRNetVLADError

    with pytest.raises(MRNetVLADError):
        load_object_npy(raw)
    assert not marker.exists()
