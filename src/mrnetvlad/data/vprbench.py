"""VPR-Bench folder reader: ``query/``, ``ref/`` and ``ground_truth_new.npy``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mrnetvlad.data.common import list_images
from mrnetvlad.data.dataset import Dataset
from mrnetvlad.data.safe_pickle import load_object_npy
from mrnetvlad.errors import MRNetVLADError

GT_FILE = "ground_truth_new.npy"


def _as_index_list(value: object, gt_path: Path, row: int) -> np.ndarray:
    arr = np.asarray(value if not isinstance(value, int | np.integer) else [value])
    if arr.dtype == object:
        try:
            arr = np.asarray([int(v) for v in arr.reshape(-1)], dtype=np.int64)
        except (TypeError, ValueError) as err:
            raise MRNetVLADError(
                f"{gt_path}: row {row} positives must be integers ({err})"
            ) from err
    if arr.size and arr.dtype.kind not in "iu":
        if arr.dtype.kind == "f" and np.all(arr == np.round(arr)):
            arr = arr.astype(np.int64)
        else:
            raise MRNetVLADError(
                f"{gt_path}: row {row} positives have dtype {arr.dtype}, expected integers"
            )
    return arr.astype(np.int64).reshape(-1)


def read_vprbench_gt(gt_path: str | Path) -> list[np.ndarray]:
    """Positives per query from a VPR-Bench ``ground_truth_new.npy`` (read safely).

    Rows are ``[query_index, [ref indices]]`` and row ``i`` must carry query index ``i``.
    """
    gt_path = Path(gt_path)
    gt = load_object_npy(gt_path)
    if gt.ndim != 2 or gt.shape[1] != 2:
        raise MRNetVLADError(
            f"{gt_path}: ground truth has shape {gt.shape}, expected (num_queries, 2) rows "
            "of [query_index, [ref indices]]"
        )
    positives = []
    for i in range(gt.shape[0]):
        qidx, refs = gt[i, 0], gt[i, 1]
        try:
            qidx_int = int(qidx)
        except (TypeError, ValueError) as err:
            raise MRNetVLADError(f"{gt_path}: row {i} query index {qidx!r} is not an integer") from err
        if qidx_int != i:
            raise MRNetVLADError(
                f"{gt_path}: row {i} has query index {qidx_int}, expected {i} (rows must be in "
                "query order)"
            )
        positives.append(_as_index_list(refs, gt_path, i))
    return positives


def read_vprbench(folder: str | Path, name: str | None = None) -> Dataset:
    """Read a VPR-Bench dataset folder.

    Layout: ``folder/query/*`` and ``folder/ref/*`` (images, sorted by file name give the
    indices) and ``folder/ground_truth_new.npy``. Checks that there is one ground-truth row per
    query, that row ``i`` names query ``i`` and that every reference index is inside ``ref/``.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise MRNetVLADError(f"VPR-Bench folder {folder}: no such directory")
    gt_path = folder / GT_FILE
    if not gt_path.is_file():
        raise MRNetVLADError(f"VPR-Bench folder {folder}: missing {GT_FILE}")
    queries = list_images(folder / "query", "VPR-Bench query folder")
    database = list_images(folder / "ref", "VPR-Bench ref folder")
    positives = read_vprbench_gt(gt_path)
    if len(positives) != len(queries):
        raise MRNetVLADError(
            f"{gt_path}: {len(positives)} ground-truth rows but {len(queries)} images in "
            f"{folder / 'query'}"
        )
    for i, pos in enumerate(positives):
        if pos.size and (pos.min() < 0 or pos.max() >= len(database)):
            bad = int(pos.max() if pos.max() >= len(database) else pos.min())
            raise MRNetVLADError(
                f"{gt_path}: row {i} names ref index {bad} but {folder / 'ref'} has "
                f"{len(database)} images (expected 0..{len(database) - 1})"
            )
    return Dataset(
        name=name or folder.name,
        queries=queries,
        database=database,
        positives=positives,
        meta={"format": "vprbench", "source": str(folder), "files": [str(gt_path)]},  # files read besides the images
    )
