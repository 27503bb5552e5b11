"""NetVLAD ``dbStruct`` ``.mat`` specs (Pittsburgh 30k/250k, TokyoTM, Tokyo 24/7).

The MATLAB struct is read *by position*, as the NetVLAD release's own loaders do. Two orders of
fields exist:

* Pittsburgh: ``whichSet, dbImageFns, utmDb, qImageFns, utmQ, numImages, numQueries,
  posDistThr, posDistSqThr, nonTrivPosDistSqThr``;
* TokyoTM / Tokyo 24/7: ``whichSet, dbImageFns, utmDb, dbTimeStamp, qImageFns, utmQ,
  qTimeStamp, numImages, numQueries, posDistThr, posDistSqThr, nonTrivPosDistSqThr``.

The order is told apart by the type of field 3 (a cell of file names in Pittsburgh, numeric time
stamps in Tokyo). Images: database names are relative to the image root; query names relative
to ``<root>/queries_real`` (Pittsburgh) or ``<root>/247query_v3`` (Tokyo 24/7), or the root
itself, whichever holds the first query.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mrnetvlad.data.common import (
    DEFAULT_RADII,
    check_exist,
    dataset_from_positions,
)
from mrnetvlad.data.dataset import Dataset
from mrnetvlad.errors import MRNetVLADError

PITTSBURGH_FIELDS = (
    "whichSet", "dbImageFns", "utmDb", "qImageFns", "utmQ", "numImages", "numQueries",
    "posDistThr", "posDistSqThr", "nonTrivPosDistSqThr",
)  # fmt: skip
TOKYO_FIELDS = (
    "whichSet", "dbImageFns", "utmDb", "dbTimeStamp", "qImageFns", "utmQ", "qTimeStamp",
    "numImages", "numQueries", "posDistThr", "posDistSqThr", "nonTrivPosDistSqThr",
)  # fmt: skip
TOKYO247_GROUP = 12
_QUERY_SUBDIRS = ("queries_real", "247query_v3", "query", "queries", "")


def _names(field: np.ndarray, path: Path, label: str) -> list[str]:
    """File names from a MATLAB cell array (object array) or a padded char matrix."""
    arr = np.asarray(field)
    if arr.dtype == object:
        out = []
        for item in arr.reshape(-1):
            v = np.asarray(item).reshape(-1)
            if v.size != 1 or not isinstance(v[0], str):
                raise MRNetVLADError(f"{path}: dbStruct.{label} must be a cell array of file names")
            out.append(str(v[0]).strip())
        return out
    if arr.dtype.kind == "U":
        if arr.ndim == 2 and arr.shape[0] > 1 and arr.dtype.itemsize // 4 == 1:
            return ["".join(r).strip() for r in arr]  # char matrix, one row per name
        return [str(s).strip() for s in arr.reshape(-1)]
    raise MRNetVLADError(f"{path}: dbStruct.{label} must hold file names, got {arr.dtype}")


def _utm(field: np.ndarray, n: int, path: Path, label: str) -> np.ndarray:
    arr = np.asarray(field, dtype=np.float64)
    if arr.shape == (2, n):
        return arr.T.copy()
    if arr.shape == (n, 2):
        return arr.copy()
    raise MRNetVLADError(f"{path}: dbStruct.{label} has shape {arr.shape}, expected (2, {n})")


def _scalar(field: np.ndarray, path: Path, label: str) -> float:
    arr = np.asarray(field).reshape(-1)
    if arr.size != 1:
        raise MRNetVLADError(f"{path}: dbStruct.{label} must be a scalar, got {arr.size} values")
    return float(arr[0])


def _is_names(field: object) -> bool:
    arr = np.asarray(field)
    return arr.dtype == object or arr.dtype.kind == "U"


def parse_dbstruct(path: str | Path) -> dict:
    """Fields of a NetVLAD ``dbStruct`` as a dict (keys of :data:`PITTSBURGH_FIELDS` /
    :data:`TOKYO_FIELDS`), plus ``layout`` = ``"pittsburgh"`` or ``"tokyo"``."""
    try:
        return _parse_dbstruct(Path(path))
    except MRNetVLADError:
        raise
    except (ValueError, TypeError, IndexError, AttributeError, OverflowError) as err:  # fields of the wrong kind
        raise MRNetVLADError(f"{path}: malformed dbStruct ({type(err).__name__}: {err})") from None


def _parse_dbstruct(path: Path) -> dict:
    try:
        import scipy.io  # imported on use: half a second of every command's start

        mat = scipy.io.loadmat(str(path))
    except FileNotFoundError as err:
        raise MRNetVLADError(f"{path}: no such .mat file") from err
    except NotImplementedError as err:  # MATLAB v7.3 (HDF5) files
        raise MRNetVLADError(f"{path}: MATLAB v7.3 .mat files are not supported; re-save with -v7") from err
    except Exception as err:
        raise MRNetVLADError(f"{path}: cannot read .mat file ({err})") from err
    if "dbStruct" not in mat:
        raise MRNetVLADError(f"{path}: no 'dbStruct' variable (found {sorted(k for k in mat if not k.startswith('__'))})")
    try:
        fields = mat["dbStruct"].item()
    except ValueError as err:
        raise MRNetVLADError(f"{path}: dbStruct must be a 1x1 struct") from err
    if not isinstance(fields, tuple):
        raise MRNetVLADError(f"{path}: dbStruct is not a struct")
    if len(fields) >= 5 and _is_names(fields[3]):
        layout, order = "pittsburgh", PITTSBURGH_FIELDS
    elif len(fields) >= 6 and _is_names(fields[4]):
        layout, order = "tokyo", TOKYO_FIELDS
    else:
        raise MRNetVLADError(
            f"{path}: dbStruct has {len(fields)} fields in neither the Pittsburgh order "
            f"({', '.join(PITTSBURGH_FIELDS[:5])}, ...) nor the Tokyo order "
            f"({', '.join(TOKYO_FIELDS[:6])}, ...)"
        )
    out = {"layout": layout}
    for i, key in enumerate(order[: len(fields)]):
        out[key] = fields[i]
    db_names = _names(out["dbImageFns"], path, "dbImageFns")
    q_names = _names(out["qImageFns"], path, "qImageFns")
    out["dbImageFns"], out["qImageFns"] = db_names, q_names
    out["utmDb"] = _utm(out["utmDb"], len(db_names), path, "utmDb")
    out["utmQ"] = _utm(out["utmQ"], len(q_names), path, "utmQ")
    out["whichSet"] = "".join(np.asarray(out["whichSet"]).reshape(-1).astype(str)).strip()
    for key, n in (("numImages", len(db_names)), ("numQueries", len(q_names))):
        if key in out:
            declared = int(_scalar(out[key], path, key))
            if declared != n:
                raise MRNetVLADError(f"{path}: dbStruct.{key} is {declared} but the list has {n} names")
    if "posDistThr" in out:
        out["posDistThr"] = _scalar(out["posDistThr"], path, "posDistThr")
    return out


def _resolve_query_root(root: Path, names: list[str], layout: str) -> Path:
    for sub in _QUERY_SUBDIRS:
        cand = root / sub if sub else root
        if (cand / names[0]).is_file():
            return cand
    return root / ("queries_real" if layout == "pittsburgh" else "247query_v3")


def read_netvlad_mat(
    path: str | Path,
    image_root: str | Path | None = None,
    radius: float | None = None,
    query_root: str | Path | None = None,
    check_images: bool = True,
    db_group_size: int | None = None,
    name: str | None = None,
) -> Dataset:
    """Read a NetVLAD ``dbStruct`` ``.mat`` spec into a :class:`Dataset`.

    Args:
        path: the ``.mat`` file (e.g. ``pitts30k_test.mat``, ``tokyo247.mat``).
        image_root: folder the database names are relative to (default: the ``.mat``'s folder,
            or its parent when the file sits in a ``datasets/`` folder, as in the release).
        radius: positive radius in metres; default the file's ``posDistThr`` (25 m).
        query_root: folder the query names are relative to (default: detected, see module doc).
        check_images: raise if any image file is missing.
        db_group_size: database images per place; default 12 for Tokyo 24/7 (detected from the
            file name), else 1.
    """
    path = Path(path)
    s = parse_dbstruct(path)
    if image_root is None:
        image_root = path.parent.parent if path.parent.name == "datasets" else path.parent
    root = Path(image_root)
    qroot = Path(query_root) if query_root is not None else _resolve_query_root(root, s["qImageFns"], s["layout"])
    if radius is None:
        radius = float(s.get("posDistThr") or DEFAULT_RADII["pittsburgh"])
    is_247 = s["layout"] == "tokyo" and "247" in path.stem
    if db_group_size is None:
        db_group_size = TOKYO247_GROUP if is_247 else 1
    if db_group_size > 1:
        _check_groups(s["utmDb"], db_group_size, str(path))
    queries = [qroot / n for n in s["qImageFns"]]
    database = [root / n for n in s["dbImageFns"]]
    if check_images:
        check_exist(queries, f"{path}: queries under {qroot}")
        check_exist(database, f"{path}: database under {root}")
    return dataset_from_positions(name or path.stem, queries, database, s["utmQ"], s["utmDb"], radius,
                                  {"format": "netvlad-mat", "layout": s["layout"], "whichSet": s["whichSet"],
              "source": str(path), "image_root": str(root), "query_root": str(qroot)}, db_group_size=int(db_group_size))


def _check_groups(db_positions: np.ndarray, group: int, source: str) -> None:
    """Panorama crops must come in contiguous runs of ``group`` with one position each."""
    n = len(db_positions)
    if n % group:
        raise MRNetVLADError(
            f"{source}: {n} database images is not a multiple of the panorama group size {group}"
        )
    g = db_positions.reshape(n // group, group, -1)
    if not np.allclose(g, g[:, :1]):
        raise MRNetVLADError(
            f"{source}: database images are not in runs of {group} crops sharing one position "
            "(panorama grouping index // group would be wrong)"
        )
