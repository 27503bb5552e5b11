"""Helpers shared by the dataset readers: image listing, path checks, positives by radius."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mrnetvlad.data.images import list_images
from mrnetvlad.errors import MRNetVLADError

__all__ = ["list_images", "check_exist", "positives_within_radius", "read_lines", "dataset_from_positions"]

#: Localisation radius (metres) per dataset family, as used in the paper.
DEFAULT_RADII: dict[str, float] = {
    "pittsburgh": 25.0,
    "tokyo": 25.0,
    "oxford": 40.0,
    "kudamm": 50.0,
}

#: Radius used when a reader has positions but nothing says which dataset family it is.
FALLBACK_RADIUS = 25.0


def check_exist(paths: Sequence[Path], what: str, limit: int = 3) -> None:
    """Raise :class:`MRNetVLADError` naming the first missing files of ``paths``."""
    missing = [p for p in paths if not Path(p).is_file()]
    if missing:
        shown = ", ".join(str(p) for p in missing[:limit])
        more = f" and {len(missing) - limit} more" if len(missing) > limit else ""
        raise MRNetVLADError(f"{what}: {len(missing)} image(s) missing: {shown}{more}")


def positives_within_radius(
    query_positions: np.ndarray, db_positions: np.ndarray, radius: float
) -> list[np.ndarray]:
    """Database indices within ``radius`` (inclusive, Euclidean) of each query position.

    Uses a KD tree over the database, so it scales to Pittsburgh 250k / Tokyo 24/7 sizes.
    Each returned array is sorted ascending.
    """
    q = np.asarray(query_positions, dtype=np.float64)
    d = np.asarray(db_positions, dtype=np.float64)
    if q.ndim != 2 or d.ndim != 2 or q.shape[1] != d.shape[1]:
        raise MRNetVLADError(
            f"positions: query {q.shape} and database {d.shape} must be (N, D) with equal D"
        )
    if not np.isfinite(q).all() or not np.isfinite(d).all():
        raise MRNetVLADError("positions: non-finite coordinates (NaN or inf)")
    if radius is None or not radius > 0:
        raise MRNetVLADError(f"radius: expected > 0 metres between positions, got {radius} (a radius of 0 is for "
                             "traverse datasets: the same frame)")
    from scipy.spatial import cKDTree  # imported on use: 0.3 s of every command's start

    tree = cKDTree(d)
    # inclusive: a distance of exactly `radius` (15-20-25 m) computed a last bit above it was left out
    hits = tree.query_ball_point(q, r=float(radius) * (1 + 1e-9))  # 25 nm at 25 m
    return [np.sort(np.asarray(h, dtype=np.int64)) for h in hits]


def read_lines(path: str | Path, what: str) -> list[str]:
    """Non-empty stripped lines of a text file (an image list)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise MRNetVLADError(f"{what} {path}: cannot read as UTF-8 text ({getattr(err, 'strerror', None) or err})") from err
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines:
        raise MRNetVLADError(f"{what} {path}: empty list")
    return lines


def dataset_from_positions(
    name: str,
    queries: Sequence[Path],
    database: Sequence[Path],
    query_positions: np.ndarray,
    db_positions: np.ndarray,
    radius: float,
    meta: dict,
    db_group_size: int = 1,
):
    """A :class:`~mrnetvlad.data.dataset.Dataset` whose positives are the database images within
    ``radius`` of each query (the one way every position-based reader builds its ground truth)."""
    from mrnetvlad.data.dataset import Dataset

    return Dataset(
        name=name,
        queries=list(queries),
        database=list(database),
        positives=positives_within_radius(query_positions, db_positions, radius),
        query_positions=query_positions,
        db_positions=db_positions,
        radius=float(radius),
        db_group_size=int(db_group_size),
        meta=meta,
    )

