"""Fuzzing every reader with random and mutated bytes: only MRNetVLADError (or success) comes out.

Mutations start from a valid file the test builds. CI runs a bounded, derandomised fuzz; run a
longer one locally with ``MRNETVLAD_FUZZ_EXAMPLES=2000 pytest tests/test_fuzz_readers.py``.
"""

from __future__ import annotations

import io
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.io
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from mrnetvlad.errors import MRNetVLADError

EXAMPLES = int(os.environ.get("MRNETVLAD_FUZZ_EXAMPLES", "60"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=EXAMPLES <= 200, database=None,
                suppress_health_check=list(HealthCheck))


# -- valid seed files ------------------------------------------------------------------------------
def _npy_gt() -> bytes:
    gt = np.empty((2, 2), dtype=object)
    gt[0, 0], gt[0, 1] = 0, [0, 1]
    gt[1, 0], gt[1, 1] = 1, np.array([2], dtype=np.int64)
    buf = io.BytesIO()
    np.save(buf, gt, allow_pickle=True)
    return buf.getvalue()


def _npz_gt() -> bytes:
    buf = io.BytesIO()
    np.savez(buf, utmQ=np.zeros((2, 2)), utmDb=np.ones((3, 2)), posDistThr=np.array(25.0))
    return buf.getvalue()


def _mat() -> bytes:
    cell = np.empty((2, 1), dtype=object)
    cell[0, 0], cell[1, 0] = "a.jpg", "b.jpg"
    st_ = {"whichSet": "test", "dbImageFns": cell, "utmDb": np.zeros((2, 2)), "qImageFns": cell,
           "utmQ": np.zeros((2, 2)), "numImages": 2.0, "numQueries": 2.0, "posDistThr": 25.0,
           "posDistSqThr": 625.0, "nonTrivPosDistSqThr": 100.0}
    buf = io.BytesIO()
    scipy.io.savemat(buf, {"dbStruct": st_})
    return buf.getvalue()


def _csv() -> bytes:
    return b"path,easting,northing\na.png,1.5,2.5\nb.png,3,4\n"


def _list() -> bytes:
    return b"a.png\nsub/b.png\n"


def _png() -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.arange(48 * 64 * 3, dtype=np.uint8).reshape(48, 64, 3)).save(buf, format="PNG")
    return buf.getvalue()


def _jpeg() -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.arange(48 * 64 * 3, dtype=np.uint8).reshape(48, 64, 3)).save(buf, format="JPEG")
    return buf.getvalue()


def _h5() -> bytes:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "f.h5"
        with h5py.File(path, "w") as fh:
            fh.attrs["mrnetvlad_config"] = '{"variant": "BR"}'
            for n in ("a.png", "sub/b.png"):
                fh.create_group(n).create_dataset("global_descriptor", data=np.ones(8, np.float32))
        return path.read_bytes()


# -- readers under test ------------------------------------------------------------------------------
def _read_npy(path: Path) -> None:
    from mrnetvlad.data.vprbench import read_vprbench_gt

    read_vprbench_gt(path)


def _read_npz(path: Path) -> None:
    from mrnetvlad.data.patchnetvlad import read_patchnetvlad_npz

    read_patchnetvlad_npz(path)


def _read_mat(path: Path) -> None:
    from mrnetvlad.data.netvlad_mat import parse_dbstruct

    parse_dbstruct(path)


def _read_csv(path: Path) -> None:
    from mrnetvlad.data.folders import read_position_csv

    read_position_csv(path, check_images=False)


def _read_list(path: Path) -> None:
    from mrnetvlad.data.common import read_lines

    read_lines(path, "image list")


def _read_image(path: Path) -> None:
    from mrnetvlad.data.images import load_image

    load_image(path)


def _read_h5(path: Path) -> None:
    from mrnetvlad.io.features import list_names, read_config, read_descriptors

    read_config(path)
    names = list_names(path)
    read_descriptors(path, names)
    read_descriptors(path, ["a.png"])


READERS: dict[str, tuple[Callable[[], bytes], Callable[[Path], None], str]] = {
    "npy-gt": (_npy_gt, _read_npy, ".npy"),
    "npz-gt": (_npz_gt, _read_npz, ".npz"),
    "mat-dbstruct": (_mat, _read_mat, ".mat"),
    "csv-positions": (_csv, _read_csv, ".csv"),
    "image-list": (_list, _read_list, ".txt"),
    "png": (_png, _read_image, ".png"),
    "jpeg": (_jpeg, _read_image, ".jpg"),
    "h5-features": (_h5, _read_h5, ".h5"),
}


def _check(reader: Callable[[Path], None], data: bytes, suffix: str) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"input{suffix}"
        path.write_bytes(data)
        try:
            reader(path)
        except MRNetVLADError as err:
            assert "\n" not in str(err)


@st.composite
def mutated(draw, seed: bytes) -> bytes:
    """The valid file with byte flips, insertions, deletions and truncation."""
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, 8))):
        op = draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate"]))
        if not data:
            break
        pos = draw(st.integers(0, len(data) - 1))
        if op == "flip":
            data[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "set":
            data[pos] = draw(st.integers(0, 255))
        elif op == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del data[pos : pos + draw(st.integers(1, 64))]
        else:
            del data[pos:]
    return bytes(data)


@pytest.mark.parametrize("name", list(READERS))
def test_seed_file_is_valid(name: str) -> None:
    make, reader, suffix = READERS[name]
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"input{suffix}"
        path.write_bytes(make())
        reader(path)  # the starting point of the mutations reads without error


@pytest.mark.parametrize("name", list(READERS))
def test_fuzz_mutated(name: str) -> None:
    make, reader, suffix = READERS[name]
    seed = make()
    # scipy 1.17.1 loadmat segfaults (in _mio5 read_var_array) on some mutated .mat files found by
    # long runs: that cannot be caught in-process, so the .mat fuzz stays at the bounded CI size.
    n = min(EXAMPLES, 60) if name == "mat-dbstruct" else EXAMPLES

    @settings(FUZZ, max_examples=n)
    @given(mutated(seed))
    def run(data: bytes) -> None:
        _check(reader, data, suffix)

    run()


@pytest.mark.parametrize("name", list(READERS))
def test_fuzz_random_bytes(name: str) -> None:
    _, reader, suffix = READERS[name]

    @settings(FUZZ, max_examples=max(10, EXAMPLES // 3))
    @given(st.binary(max_size=512))
    def run(data: bytes) -> None:
        _check(reader, data, suffix)

    run()


@FUZZ
@given(st.text(max_size=80))
def test_fuzz_utm_file_names(name: str) -> None:
    from mrnetvlad.data.folders import parse_utm_name

    try:
        parse_utm_name(Path("/x") / name.replace("/", "_").replace("\x00", "")) if name.strip(". ") else None
    except MRNetVLADError:
        pass


@FUZZ
@given(st.lists(st.sampled_from(["@", "1.5", "-3", "nan", "inf", "x", "", "1e400", ".jpg", "@@"]), max_size=8))
def test_fuzz_utm_structured(parts: list[str]) -> None:
    from mrnetvlad.data.folders import parse_utm_name

    try:
        parse_utm_name("".join(parts) or "a")
    except MRNetVLADError:
        pass
