"""Retrieval pairs as the text files other tools read: hloc, Patch-NetVLAD, Kapture.

A pair is ``(query name, database name, similarity)``; rows are written in the order given
(each query's matches best first). The formats (each checked against the tool's own writer
and reader):

* ``hloc``: ``QUERY DB`` per line, one space between (hloc's ``pairs_from_retrieval`` writes
  it, ``utils.parsers.parse_retrieval`` splits each line on whitespace): names may not hold
  whitespace.
* ``patchnetvlad``: Patch-NetVLAD's ``NetVLAD_predictions.txt`` / ``PatchNetVLAD_predictions.txt``
  (``feature_match.write_kapture_output``): the lines ``# kapture format: 1.0`` and
  ``# query_image, map_image``, then ``QUERY, DB`` per line.
* ``kapture``: Kapture's pairs file (``kapture.io.csv.table_to_file`` with the header
  ``# query_image, map_image, score``): ``# kapture format: 1.1``, that header, then
  ``QUERY, DB, SCORE`` per line. Kapture's reader splits on commas, so names may not hold one.

Names that a format cannot hold are refused with one line naming the first of them.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import atomic_write_text

PairRow = tuple[str, str, float]


@dataclass(frozen=True)
class PairFormat:
    """One text format: header lines, the column separator, whether the score is a column, and
    what a name may not contain (described for the error)."""

    name: str
    header: tuple[str, ...]
    separator: str
    with_score: bool
    refuses: str  # "whitespace" or "comma"

    def bad_name(self, name: str) -> bool:
        if "\n" in name or "\r" in name or not name:
            return True
        return any(c.isspace() for c in name) if self.refuses == "whitespace" else "," in name

    def line(self, row: PairRow) -> str:
        cols = [row[0], row[1]] + ([f"{float(row[2]):.6f}"] if self.with_score else [])
        return self.separator.join(cols)


PAIR_FORMATS: dict[str, PairFormat] = {
    f.name: f for f in (
        PairFormat("hloc", (), " ", False, "whitespace"),
        PairFormat("patchnetvlad", ("# kapture format: 1.0", "# query_image, map_image"), ", ", False, "comma"),
        PairFormat("kapture", ("# kapture format: 1.1", "# query_image, map_image, score"), ", ", True, "comma"),
    )
}


def pair_format(name: str) -> PairFormat:
    """The registered format ``name`` (one error line listing the formats otherwise)."""
    if name not in PAIR_FORMATS:
        raise MRNetVLADError(f"pairs format {name!r}: expected one of {', '.join(PAIR_FORMATS)}")
    return PAIR_FORMATS[name]


def check_pair_names(names: Iterable[str], fmt: str = "hloc") -> None:
    """Refuse a name a ``fmt`` pairs file cannot hold (before the work whose pairs it would be)."""
    f = pair_format(fmt)
    for name in names:
        if f.bad_name(name):
            holds = [g.name for g in PAIR_FORMATS.values() if not g.bad_name(name)]
            raise MRNetVLADError(
                f"image name {name!r}: a {f.name} pairs file cannot hold it (no {f.refuses} or line breaks in "
                "names); rename the image" + (f" (formats that hold it: {', '.join(holds)})" if holds else "")
            )


def format_pairs(rows: Iterable[PairRow], fmt: str = "hloc") -> str:
    """The text of ``rows`` in format ``fmt`` (every line ends with a newline)."""
    f = pair_format(fmt)
    lines = list(f.header)
    for row in rows:
        check_pair_names(row[:2], fmt)
        lines.append(f.line(row))
    return "".join(line + "\n" for line in lines)


def write_pairs(path: str | Path, rows: Sequence[PairRow], fmt: str = "hloc") -> Path:
    """Write ``rows`` to ``path`` in format ``fmt``, atomically."""
    return atomic_write_text(path, format_pairs(rows, fmt))


def read_pairs(path: str | Path, fmt: str = "hloc") -> list[tuple[str, ...]]:
    """The rows of a pairs file as strings (comment and empty lines skipped), as the tool that
    reads the format splits them."""
    f = pair_format(fmt)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as err:
        raise MRNetVLADError(f"pairs file {path}: cannot read ({err.strerror or err})") from None
    rows = []
    for line in text.splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        rows.append(tuple(line.split()) if f.separator == " " else tuple(c.strip() for c in line.split(",")))
    return rows
