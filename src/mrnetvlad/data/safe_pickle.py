"""Reading pickled ``.npy`` files (VPR-Bench ``ground_truth_new.npy``) without running code.

VPR-Bench stores its ground truth as an object array saved with :func:`numpy.save`, so the
``.npy`` payload is a *pickle*. ``np.load(path, allow_pickle=True)`` on a downloaded file would
execute whatever the pickle asks for (``os.system``, ``builtins.eval``, ...). This module parses
the ``.npy`` header itself and feeds the payload to a restricted :class:`pickle.Unpickler` whose
``find_class`` admits only what such a ground-truth file needs:

* ``numpy.core.multiarray._reconstruct`` (also ``numpy._core``), called only with
  ``numpy.ndarray`` itself as the class;
* ``numpy.ndarray`` and ``numpy.dtype`` (the latter only from a type string such as ``"O8"``);
* ``numpy.core.multiarray.scalar`` for plain numeric dtypes (numpy integer scalars in the lists).

Lists, tuples, ints, floats, strings, ``None`` and booleans are pickle primitives and need no
global. Anything else is refused with :class:`~mrnetvlad.errors.MRNetVLADError` naming the file
and the rejected global, before any of it is called.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import numpy as np
from numpy.lib import format as npy_format

from mrnetvlad.errors import MRNetVLADError

_RECONSTRUCT_MODULES = ("numpy.core.multiarray", "numpy._core.multiarray")
_MAX_HEADER_VERSION = (3, 0)


def _safe_reconstruct(cls, shape, dtype):  # noqa: ANN001 - mirrors numpy's private signature
    """``numpy.core.multiarray._reconstruct`` restricted to plain ``numpy.ndarray``."""
    if cls is not np.ndarray:
        raise pickle.UnpicklingError(f"_reconstruct of class {cls!r} is not allowed")
    return np.ndarray.__new__(np.ndarray, shape, dtype)


def _safe_dtype(spec, align=False, copy=False):  # noqa: ANN001
    """``numpy.dtype`` restricted to a type string (``'O8'``, ``'<i8'``, ...)."""
    if not isinstance(spec, str | bytes):
        raise pickle.UnpicklingError(f"dtype from {type(spec).__name__} is not allowed")
    if isinstance(spec, bytes):
        spec = spec.decode("latin1")
    return np.dtype(spec, align=bool(align), copy=bool(copy))


def _safe_scalar(dtype, data=None):  # noqa: ANN001
    """``numpy.core.multiarray.scalar`` restricted to numeric (non-object) dtypes."""
    if not isinstance(dtype, np.dtype) or dtype.kind not in "biuf":
        raise pickle.UnpicklingError(f"numpy scalar of dtype {dtype!r} is not allowed")
    if not isinstance(data, bytes) or len(data) != dtype.itemsize:
        raise pickle.UnpicklingError("malformed numpy scalar payload")
    return np.frombuffer(data, dtype=dtype)[0]


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that only builds numpy arrays, dtypes, numeric scalars and primitives."""

    def find_class(self, module: str, name: str):  # noqa: ANN201
        if module in _RECONSTRUCT_MODULES and name == "_reconstruct":
            return _safe_reconstruct
        if module in _RECONSTRUCT_MODULES and name == "scalar":
            return _safe_scalar
        if module == "numpy" and name == "ndarray":
            return np.ndarray
        if module == "numpy" and name == "dtype":
            return _safe_dtype
        raise pickle.UnpicklingError(f"global '{module}.{name}' is not allowed")

    def persistent_load(self, pid):  # noqa: ANN001, ANN201
        raise pickle.UnpicklingError("persistent ids are not allowed")


def load_object_npy(path: str | Path) -> np.ndarray:
    """Load a ``.npy`` file that may hold an object array, without executing code from it.

    Args:
        path: the ``.npy`` file (e.g. VPR-Bench ``ground_truth_new.npy``).

    Returns:
        The array. Non-object arrays are read with ``allow_pickle=False``; object arrays are
        rebuilt by :class:`RestrictedUnpickler`.

    Raises:
        MRNetVLADError: the file is missing, is not a ``.npy`` file, or its pickle asks for
            anything but numpy arrays, dtypes, lists and numbers.
    """
    path = Path(path)
    try:
        fh = open(path, "rb")  # noqa: SIM115
    except OSError as err:
        raise MRNetVLADError(f"{path}: cannot open ({err.strerror or err})") from err
    with fh:
        try:
            version = npy_format.read_magic(fh)
            if version > _MAX_HEADER_VERSION:
                raise ValueError(f"unsupported .npy format version {version}")
            if version == (1, 0):
                shape, fortran_order, dtype = npy_format.read_array_header_1_0(fh)
            else:
                shape, fortran_order, dtype = npy_format.read_array_header_2_0(fh)
        except Exception as err:  # ValueError, SyntaxError, tokenize.TokenError of a garbled header
            raise MRNetVLADError(f"{path}: not a valid .npy file ({err})") from err
        if not dtype.hasobject:
            fh.seek(0)
            try:
                return np.load(fh, allow_pickle=False)
            except ValueError as err:
                raise MRNetVLADError(f"{path}: cannot read .npy array ({err})") from err
        payload = fh.read()
    try:
        arr = RestrictedUnpickler(io.BytesIO(payload)).load()
    except pickle.UnpicklingError as err:
        raise MRNetVLADError(
            f"{path}: refused to unpickle: {err} (only numpy arrays, lists and integers are "
            "accepted in a ground-truth file)"
        ) from err
    except Exception as err:  # malformed payload: truncated, wrong opcodes, bad state
        raise MRNetVLADError(f"{path}: malformed pickled .npy payload ({err})") from err
    if not isinstance(arr, np.ndarray):
        raise MRNetVLADError(
            f"{path}: pickle holds a {type(arr).__name__}, expected a numpy array"
        )
    if tuple(arr.shape) != tuple(shape):
        raise MRNetVLADError(
            f"{path}: pickled array has shape {arr.shape} but the header says {shape}"
        )
    if fortran_order and arr.ndim > 1:
        arr = np.asfortranarray(arr)
    return arr
