"""Readers for image folders: aligned traverses, UTM-named files, and CSV position lists."""

from __future__ import annotations

import csv
import logging
from pathlib import Path

import numpy as np

from mrnetvlad.data.common import (
    FALLBACK_RADIUS,
    check_exist,
    dataset_from_positions,
    list_images,
)
from mrnetvlad.data.dataset import Dataset
from mrnetvlad.errors import MRNetVLADError

log = logging.getLogger(__name__)


def read_traverses(
    query_dir: str | Path,
    db_dir: str | Path,
    tolerance: int = 1,
    name: str | None = None,
) -> Dataset:
    """Two aligned traverses: the ``i``-th image (sorted by name) of each folder is one place.

    Positives of query ``i`` are database frames ``i - tolerance .. i + tolerance``. Both folders
    must hold the same number of images; frame indices are recorded as 1-D positions, and
    ``meta["ordered_frames"]`` is True (both sides are traverses, frame ``i`` after ``i - 1``:
    what sequence matching needs).
    """
    if tolerance < 0:
        raise MRNetVLADError(f"traverses: tolerance must be >= 0 frames, got {tolerance}")
    queries = list_images(query_dir, "query traverse")
    database = list_images(db_dir, "database traverse")
    if len(queries) != len(database):
        raise MRNetVLADError(
            f"traverses: {query_dir} has {len(queries)} images but {db_dir} has "
            f"{len(database)}; aligned traverses need the same number of frames"
        )
    _say_misaligned(queries, database, Path(query_dir), Path(db_dir))
    n = len(database)
    idx = np.arange(n, dtype=np.int64)
    positives = [np.arange(max(0, i - tolerance), min(n, i + tolerance + 1)) for i in range(n)]
    frames = idx.astype(np.float64)[:, None]
    return Dataset(
        name=name or f"{Path(query_dir).name}-vs-{Path(db_dir).name}",
        queries=queries,
        database=database,
        positives=positives,
        query_positions=frames,
        db_positions=frames.copy(),
        radius=float(tolerance),
        meta={
            "format": "traverses",
            "query_dir": str(query_dir),
            "db_dir": str(db_dir),
            "tolerance_frames": int(tolerance),
            "ordered_frames": True,
        },
    )


def _say_misaligned(queries: list[Path], database: list[Path], query_dir: Path, db_dir: Path) -> None:
    """Warn where the traverses share file names but not positions: a frame missing on one side
    and one extra at the end paired every later frame with its neighbour's place, silently."""
    q = [p.relative_to(query_dir).as_posix() for p in queries]
    db = [p.relative_to(db_dir).as_posix() for p in database]
    where = {name: i for i, name in enumerate(db)}
    moved = [(i, name, where[name]) for i, name in enumerate(q) if where.get(name, i) != i]
    if moved:
        i, name, j = moved[0]
        log.warning("traverses: %d file name(s) of %s are at other positions in %s (%s is frame %d there, %d here); "
                    "frames are paired by sorted position, so a frame missing on one side shifts the rest",
                    len(moved), query_dir, db_dir, name, j, i)


def parse_utm_name(path: str | Path) -> tuple[float, float]:
    """(easting, northing) from a file name ``@UTM_east@UTM_north@...@.jpg``."""
    name = Path(path).name
    parts = name.split("@")
    if len(parts) < 4 or parts[0] != "":
        raise MRNetVLADError(
            f"{path}: file name does not follow '@UTM_east@UTM_north@...@.jpg'"
        )
    try:
        return float(parts[1]), float(parts[2])
    except ValueError as err:
        raise MRNetVLADError(
            f"{path}: cannot read UTM east/north from '{parts[1]}', '{parts[2]}'"
        ) from err


def read_utm_folders(
    query_dir: str | Path,
    db_dir: str | Path,
    radius: float | None = None,
    name: str | None = None,
) -> Dataset:
    """Folders (searched recursively) of images named ``@east@north@...@.jpg``.

    Positives are database images within ``radius`` metres (default 25 m).
    """
    radius = FALLBACK_RADIUS if radius is None else float(radius)
    queries = list_images(query_dir, "UTM query folder", recursive=True)
    database = list_images(db_dir, "UTM database folder", recursive=True)
    q_pos = np.array([parse_utm_name(p) for p in queries], dtype=np.float64)
    d_pos = np.array([parse_utm_name(p) for p in database], dtype=np.float64)
    return dataset_from_positions(name or Path(query_dir).parent.name or "utm", queries, database, q_pos, d_pos, radius,
                                  {"format": "utm", "query_dir": str(query_dir), "db_dir": str(db_dir)})


def read_position_csv(path: str | Path, check_images: bool = True) -> tuple[list[Path], np.ndarray]:
    """Rows ``path,easting,northing`` (an optional header row is skipped).

    Relative image paths are resolved against the CSV file's folder.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise MRNetVLADError(f"CSV {path}: cannot read as UTF-8 text ({getattr(err, 'strerror', None) or err})") from err
    images: list[Path] = []
    coords: list[tuple[float, float]] = []
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
            continue
        if len(row) < 3:
            raise MRNetVLADError(
                f"CSV {path}: line {lineno} has {len(row)} fields, expected path,easting,northing"
            )
        try:
            e, n = float(row[1]), float(row[2])
        except ValueError as err:
            if not images and lineno == 1:  # header row
                continue
            raise MRNetVLADError(
                f"CSV {path}: line {lineno}: easting/northing '{row[1]}', '{row[2]}' are not "
                "numbers"
            ) from err
        p = Path(row[0].strip())
        images.append(p if p.is_absolute() else path.parent / p)
        coords.append((e, n))
    if not images:
        raise MRNetVLADError(f"CSV {path}: no rows of path,easting,northing")
    if check_images:
        check_exist(images, f"CSV {path}")
    return images, np.asarray(coords, dtype=np.float64)


def read_csv_pair(
    query_csv: str | Path,
    db_csv: str | Path,
    radius: float | None = None,
    name: str | None = None,
    check_images: bool = True,
) -> Dataset:
    """Queries and database from two CSV files of ``path,easting,northing``."""
    radius = FALLBACK_RADIUS if radius is None else float(radius)
    queries, q_pos = read_position_csv(query_csv, check_images)
    database, d_pos = read_position_csv(db_csv, check_images)
    return dataset_from_positions(name or Path(query_csv).stem, queries, database, q_pos, d_pos, radius,
                                  {"format": "csv", "query_csv": str(query_csv), "db_csv": str(db_csv)})
