"""Patch-NetVLAD ground truth: image-name lists plus an ``.npz`` (``utmQ``, ``utmDb``,
``posDistThr``), one list line per array row, in the same order."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mrnetvlad.data.common import (
    check_exist,
    dataset_from_positions,
    read_lines,
)
from mrnetvlad.data.dataset import Dataset
from mrnetvlad.data.netvlad_mat import TOKYO247_GROUP, _check_groups
from mrnetvlad.errors import MRNetVLADError


def read_patchnetvlad_npz(path: str | Path) -> tuple[np.ndarray, np.ndarray, float]:
    """``(utmQ, utmDb, posDistThr)`` from a Patch-NetVLAD ground-truth ``.npz``."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("utmQ", "utmDb", "posDistThr") if k not in z.files]
            if missing:
                raise MRNetVLADError(f"{path}: missing array(s) {', '.join(missing)} (expected utmQ, utmDb, posDistThr)")
            utm_q = np.asarray(z["utmQ"], dtype=np.float64)
            utm_db = np.asarray(z["utmDb"], dtype=np.float64)
            thr = np.asarray(z["posDistThr"]).reshape(-1)
    except (OSError, EOFError) as err:
        raise MRNetVLADError(f"{path}: cannot read .npz ({err or type(err).__name__})") from err
    except ValueError as err:
        raise MRNetVLADError(f"{path}: not a plain .npz ground-truth file ({err})") from err
    except MRNetVLADError:
        raise
    except Exception as err:  # corrupt zip members: BadZipFile, zlib.error, CRC errors, ...
        raise MRNetVLADError(f"{path}: corrupt .npz ({type(err).__name__}: {err})") from err
    for label, arr in (("utmQ", utm_q), ("utmDb", utm_db)):
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise MRNetVLADError(f"{path}: {label} has shape {arr.shape}, expected (N, 2)")
    if thr.size != 1:
        raise MRNetVLADError(f"{path}: posDistThr must be a scalar")
    return utm_q, utm_db, float(thr[0])


def read_patchnetvlad(
    query_list: str | Path,
    db_list: str | Path,
    gt_npz: str | Path,
    image_root: str | Path | None = None,
    radius: float | None = None,
    check_images: bool = True,
    db_group_size: int | None = None,
    name: str | None = None,
) -> Dataset:
    """Read Patch-NetVLAD image lists and ground truth.

    Args:
        query_list, db_list: text files with one image path (relative to ``image_root``) a line.
        gt_npz: the ground-truth ``.npz``; ``utmQ``/``utmDb`` rows must match the lists.
        image_root: folder the list entries are relative to (default: the query list's folder).
        radius: positive radius; default the file's ``posDistThr``.
        db_group_size: default 12 when the ``.npz`` name contains ``tokyo247``, else 1.
    """
    q_names = read_lines(query_list, "query image list")
    db_names = read_lines(db_list, "database image list")
    utm_q, utm_db, thr = read_patchnetvlad_npz(gt_npz)
    if len(q_names) != len(utm_q):
        raise MRNetVLADError(
            f"{query_list}: {len(q_names)} query names but {gt_npz} utmQ has {len(utm_q)} rows"
        )
    if len(db_names) != len(utm_db):
        raise MRNetVLADError(
            f"{db_list}: {len(db_names)} database names but {gt_npz} utmDb has {len(utm_db)} rows"
        )
    root = Path(image_root) if image_root is not None else Path(query_list).parent
    queries = [root / n for n in q_names]
    database = [root / n for n in db_names]
    if check_images:
        check_exist(queries, f"{query_list} (under {root})")
        check_exist(database, f"{db_list} (under {root})")
    if db_group_size is None:
        db_group_size = TOKYO247_GROUP if "tokyo247" in Path(gt_npz).stem.lower() else 1
    if db_group_size > 1:
        _check_groups(utm_db, db_group_size, str(gt_npz))
    radius = thr if radius is None else float(radius)
    return dataset_from_positions(name or Path(gt_npz).stem, queries, database, utm_q, utm_db, radius,
                                  {"format": "patchnetvlad", "query_list": str(query_list), "db_list": str(db_list),
              "gt": str(gt_npz), "image_root": str(root)}, db_group_size=int(db_group_size))
