"""Where the BR+SPC regions of a conv5 map are (SPE-NetVLAD's spatial pyramid).

Grids ``g`` of 1, 2 and 4 cells per side (whole image + 2x2 + 4x4 = 21 regions); how a side is
cut into cells is a registered rule (:data:`SPC_REGION_RULES`, ``ModelConfig.spc_regions``).
The layer (:meth:`mrnetvlad.models.netvlad.MultiResNetVLAD.spc_region_sums`) sums residuals
over *atoms*, the cells between every boundary of every grid, and each region adds up its atoms.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np

from mrnetvlad.errors import MRNetVLADError

SPC_GRIDS = (1, 2, 4)  # whole image + 2x2 + 4x4 = 21 regions (SPE-NetVLAD's 3 levels)


def spc_num_regions(grids: tuple[int, ...] = SPC_GRIDS) -> int:
    """How many regions the spatial pyramid has (21 for 1+4+16)."""
    return sum(g * g for g in grids)


def _cover_cells(size: int, g: int) -> list[tuple[int, int]]:
    # position i belongs to cell floor(i * g / size): cell r is [ceil(r * size / g), ceil((r + 1) * size / g))
    return [(-(-r * size // g), -(-(r + 1) * size // g)) for r in range(g)]


def _paper_cells(size: int, g: int) -> list[tuple[int, int]]:
    # the authors' spnetvlad: g cells of int(size / g) positions from 0, the rest dropped
    step = size // g
    return [(r * step, (r + 1) * step) for r in range(g)]


#: How a side of the map is cut into the cells of one SPC grid (``ModelConfig.spc_regions``).
#: ``"cover"``: cells of ``size / g`` positions rounded so that every position is in exactly one
#: cell. ``"paper"``: the authors' compiled ``spnetvlad``, ``int(size / g)`` positions per cell
#: from 0, the leftover rows/columns in no cell (a 40x30 conv5 map, 640x480: the 4x4 grid drops
#: rows 28-29; 20x15, 320x240: the 2x2 grid drops row 14, the 4x4 grid rows 12-14).
SPC_REGION_RULES: dict[str, Callable[[int, int], list[tuple[int, int]]]] = {
    "cover": _cover_cells,
    "paper": _paper_cells,
}


def spc_cells(size: int, g: int, regions: str = "cover") -> list[tuple[int, int]]:
    """``[start, stop)`` of the ``g`` cells of one side of ``size`` positions, by the rule ``regions``.

    ``"cover"`` cuts at ``ceil(r * size / g)`` (position ``i`` is in cell ``floor(i * g / size)``);
    ``"paper"`` at ``r * int(size / g)``.
    """
    if regions not in SPC_REGION_RULES:
        raise MRNetVLADError(f"spc_regions: unknown {regions!r}, expected one of {', '.join(SPC_REGION_RULES)}")
    if g < 1:
        raise MRNetVLADError(f"spc: grid sizes must be >= 1, got {g}")
    return SPC_REGION_RULES[regions](size, g)


def _side_atoms(size: int, grids: tuple[int, ...], regions: str) -> tuple[np.ndarray, list[list[list[int]]]]:
    """Atom index of each position of one side, and for each grid and cell the atoms it holds."""
    cells = [spc_cells(size, g, regions) for g in grids]
    edges = sorted({0, size, *(e for grid in cells for cell in grid for e in cell)})
    atom_of = np.searchsorted(edges, np.arange(size), side="right") - 1
    inside = [[[i for i in range(len(edges) - 1) if start <= edges[i] and edges[i + 1] <= stop] for start, stop in grid]
              for grid in cells]
    return atom_of, inside


@functools.lru_cache(maxsize=64)
def spc_atoms(h: int, w: int, grids: tuple[int, ...], regions: str) -> tuple[np.ndarray, np.ndarray]:
    """(N,) atom of each position of an ``h`` x ``w`` map (row-major) and the (R, A) 0/1 matrix of
    the atoms each region holds, regions grid by grid, each grid's cells row-major (cached: the
    arrays are shared, never modify them)."""
    row_of, row_in = _side_atoms(h, grids, regions)
    col_of, col_in = _side_atoms(w, grids, regions)
    n_cols = int(col_of.max()) + 1
    n_atoms = (int(row_of.max()) + 1) * n_cols
    member = np.zeros((spc_num_regions(grids), n_atoms), dtype=np.float32)
    r = 0
    for rows, cols in zip(row_in, col_in):
        for rc in rows:
            for cc in cols:
                member[r, [i * n_cols + j for i in rc for j in cc]] = 1.0
                r += 1
    atom_of = (row_of[:, None] * n_cols + col_of[None, :]).reshape(-1)
    return atom_of, member
