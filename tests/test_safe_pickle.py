"""The restricted unpickler for VPR-Bench ground_truth_new.npy files."""

from __future__ import annotations

import io
import os
import pickle

import numpy as np
import pytest
from numpy.lib import format as npy_format

from mrnetvlad.data.safe_pickle import load_object_npy
from mrnetvlad.errors import MRNetVLADError


def _gt_array(rows: list[tuple[int, list[int]]]) -> np.ndarray:
    arr = np.empty((len(rows), 2), dtype=object)
    for i, (q, refs) in enumerate(rows):
        arr[i, 0] = q
        arr[i, 1] = refs
    return arr


def _write_npy_with_payload(path, payload: bytes, shape=(1, 2)) -> None:
    """A valid object-array .npy header followed by an arbitrary pickle payload."""
    with open(path, "wb") as fh:
        npy_format.write_array_header_1_0(fh, {"descr": "|O", "fortran_order": False, "shape": shape})
        fh.write(payload)


class _CreatesFile:
    """Unpickling this calls builtins.open(path, 'w'): creates the file."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


class _CallsSystem:
    def __init__(self, cmd: str) -> None:
        self.cmd = cmd

    def __reduce__(self):
        return (os.system, (self.cmd,))


class _CallsEval:
    def __reduce__(self):
        return (eval, ("__import__('os').getcwd()",))


def test_roundtrip_object_array(tmp_path):
    arr = _gt_array([(0, [0, 1]), (1, [1, 2, 3]), (2, [])])
    path = tmp_path / "ground_truth_new.npy"
    np.save(path, arr, allow_pickle=True)
    out = load_object_npy(path)
    assert out.shape == (3, 2) and out.dtype == object
    assert [int(r[0]) for r in out] == [0, 1, 2]
    assert [list(r[1]) for r in out] == [[0, 1], [1, 2, 3], []]


def test_roundtrip_with_numpy_int_and_array_elements(tmp_path):
    arr = np.empty((2, 2), dtype=object)
    arr[0, 0], arr[0, 1] = np.int64(0), np.array([4, 5], dtype=np.int64)
    arr[1, 0], arr[1, 1] = np.int32(1), [np.int64(7)]
    path = tmp_path / "gt.npy"
    np.save(path, arr, allow_pickle=True)
    out = load_object_npy(path)
    assert int(out[0, 0]) == 0 and list(out[0, 1]) == [4, 5]
    assert int(out[1, 0]) == 1 and [int(v) for v in out[1, 1]] == [7]


def test_plain_numeric_npy_needs_no_pickle(tmp_path):
    path = tmp_path / "plain.npy"
    np.save(path, np.arange(6).reshape(2, 3))
    np.testing.assert_array_equal(load_object_npy(path), np.arange(6).reshape(2, 3))


def test_crafted_file_would_create_a_file_but_is_refused(tmp_path):
    marker = tmp_path / "pwned.txt"
    evil = tmp_path / "ground_truth_new.npy"
    _write_npy_with_payload(evil, pickle.dumps(_CreatesFile(str(marker)), protocol=2))
    # The payload is real: numpy's own loader with allow_pickle=True runs it and creates the file.
    try:
        np.load(evil, allow_pickle=True)
    except Exception:
        pass
    assert marker.exists(), "test payload is not effective"
    marker.unlink()
    with pytest.raises(MRNetVLADError) as exc:
        load_object_npy(evil)
    assert str(evil) in str(exc.value)
    assert "builtins.open" in str(exc.value) or "io.open" in str(exc.value)
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_crafted_os_system_is_refused(tmp_path, protocol):
    marker = tmp_path / "system_ran"
    evil = tmp_path / "gt.npy"
    _write_npy_with_payload(evil, pickle.dumps(_CallsSystem(f"touch {marker}"), protocol=protocol))
    with pytest.raises(MRNetVLADError, match="not allowed"):
        load_object_npy(evil)
    assert not marker.exists()


def test_crafted_eval_inside_array_is_refused(tmp_path):
    arr = _gt_array([(0, [0])])
    arr[0, 1] = _CallsEval()  # the malicious object nested inside a legitimate array
    buf = io.BytesIO()
    pickle.dump(arr, buf, protocol=3)
    evil = tmp_path / "gt.npy"
    _write_npy_with_payload(evil, buf.getvalue(), shape=(1, 2))
    with pytest.raises(MRNetVLADError, match="eval"):
        load_object_npy(evil)


def test_reconstruct_of_other_class_is_refused(tmp_path):
    payload = pickle.dumps(np.ma.masked_array([1, 2, 3], dtype=object), protocol=2)
    evil = tmp_path / "gt.npy"
    _write_npy_with_payload(evil, payload, shape=(3,))
    with pytest.raises(MRNetVLADError):
        load_object_npy(evil)


def test_truncated_and_non_npy_files(tmp_path):
    arr = _gt_array([(0, [0, 1]), (1, [1])])
    good = tmp_path / "good.npy"
    np.save(good, arr, allow_pickle=True)
    data = good.read_bytes()
    bad = tmp_path / "truncated.npy"
    bad.write_bytes(data[: len(data) - 10])
    with pytest.raises(MRNetVLADError, match="truncated.npy"):
        load_object_npy(bad)
    notnpy = tmp_path / "text.npy"
    notnpy.write_text("hello")
    with pytest.raises(MRNetVLADError, match="not a valid .npy"):
        load_object_npy(notnpy)
    with pytest.raises(MRNetVLADError, match="cannot open"):
        load_object_npy(tmp_path / "missing.npy")


def test_shape_mismatch_between_header_and_pickle(tmp_path):
    payload = pickle.dumps(_gt_array([(0, [0]), (1, [1])]), protocol=3)
    path = tmp_path / "gt.npy"
    _write_npy_with_payload(path, payload, shape=(5, 2))
    with pytest.raises(MRNetVLADError, match="header says"):
        load_object_npy(path)


@pytest.mark.realdata
def test_real_vprbench_files_match_numpy(reference_dir, data_dir):
    files = sorted((reference_dir / "vprbench-gt").glob("*/ground_truth_new.npy"))
    files.append(data_dir / "corridor" / "ground_truth_new.npy")
    assert len(files) == 12
    for f in files:
        ours = load_object_npy(f)
        trusted = np.load(f, allow_pickle=True)  # local, trusted reference copy
        assert ours.shape == trusted.shape, f
        for a, b in zip(ours, trusted, strict=True):
            assert int(a[0]) == int(b[0])
            assert [int(x) for x in a[1]] == [int(x) for x in b[1]]
