"""Image names: paths relative to a folder, in ``/`` form, as feature files, predictions and
pairs files store them (never absolute paths, which break when data moves)."""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path


def common_folder(paths: Sequence[str | Path]) -> Path:
    """The deepest folder holding every one of ``paths`` (files)."""
    if not paths:
        raise ValueError("common_folder: no paths")
    parents = [os.path.abspath(Path(p).parent) for p in paths]
    return Path(os.path.commonpath(parents))


def relative_names(paths: Sequence[str | Path], root: str | Path | None = None) -> list[str]:
    """``paths`` relative to ``root`` (default: their :func:`common_folder`), ``/``-separated."""
    if not paths:
        return []
    base = os.path.abspath(root if root is not None else common_folder(paths))
    return [Path(os.path.relpath(os.path.abspath(p), base)).as_posix() for p in paths]


def natural_key(name: str) -> list:
    """Sort key comparing digit runs as numbers (``f2`` before ``f10``), the rest as text."""
    return [int(t) if t.isdecimal() else t for t in re.split(r"(\d+)", name)]


def first_out_of_name_order(names: Sequence[str]) -> tuple[str, str] | None:
    """The first two neighbours of ``names`` that :func:`natural_key` would swap (None when
    the names are in that order)."""
    return next(((a, b) for a, b in zip(names, names[1:]) if natural_key(b) < natural_key(a)), None)


def numbered(names: Sequence[str]) -> list[str]:
    """``names`` with a repeat numbered ``NAME#2``, ``NAME#3``... (one image given twice), so that
    each result of a query is told apart, in the JSON and in a pairs file."""
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n}#{seen[n]}")
    return out
