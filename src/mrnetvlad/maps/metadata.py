"""What a map knows about each image besides its descriptor: its name and optional metadata.

Names are POSIX paths relative to the image folder they came from (``seq1/0001.jpg``); they may
not be absolute, contain ``..``, a backslash or a NUL. Metadata fields (all optional, one
column each in the map's SQLite table):

=============== ====== ============================================================
field           type   meaning
=============== ====== ============================================================
timestamp       text   when the image was taken (ISO 8601 recommended)
utm_easting     real   UTM easting (m)
utm_northing    real   UTM northing (m)
utm_zone        text   UTM zone (``32N``)
latitude        real   GPS latitude (degrees)
longitude       real   GPS longitude (degrees)
pose            list   camera pose, numbers (CSV: separated by spaces; JSON: a list)
sequence        text   sequence (traverse) id
frame           int    frame index within the sequence
=============== ====== ============================================================

They come from a CSV file (``--metadata FILE.csv``: a ``name`` column and any of the fields) or,
in the service, from a JSON list with one object per uploaded image.
"""

from __future__ import annotations

import csv
import json
import math
import re
import unicodedata
from collections.abc import Sequence
from pathlib import Path, PurePosixPath
from typing import Any

from mrnetvlad.errors import MRNetVLADError

#: Metadata field -> SQL column type.
FIELDS: dict[str, str] = {
    "timestamp": "TEXT", "utm_easting": "REAL", "utm_northing": "REAL", "utm_zone": "TEXT",
    "latitude": "REAL", "longitude": "REAL", "pose": "TEXT", "sequence": "TEXT", "frame": "INTEGER",
}


#: Metadata fields with a range of their own (else an SQLite INTEGER's).
RANGES: dict[str, tuple[float, float]] = {"latitude": (-90.0, 90.0), "longitude": (-180.0, 180.0),
                                          "frame": (0, 2**63 - 1)}

#: The longest file name (one path part) file systems take, in bytes (Linux ``NAME_MAX``), and the
#: longest image name: its copy under ``MAP/uploads/`` must stay within ``PATH_MAX`` (4096).
NAME_MAX = 255
NAME_TOTAL_MAX = 1024


def check_name(name: object, what: str = "name") -> str:
    """``name`` as a safe relative POSIX path, or a one-line error naming ``what``."""
    if not isinstance(name, str) or not name.strip():
        raise MRNetVLADError(f"{what}: expected a non-empty relative image name, got {name!r}")
    if "\x00" in name or "\\" in name:
        raise MRNetVLADError(f"{what}: {name!r} contains a NUL or a backslash")
    path = PurePosixPath(name)
    if path.is_absolute() or re.match(r"[A-Za-z]:/", name):  # C:/x (a Windows path); a:b.jpg is a POSIX name
        raise MRNetVLADError(f"{what}: {name!r} is an absolute path, expected a name relative to the image folder")
    if any(part == ".." for part in path.parts):
        raise MRNetVLADError(f"{what}: {name!r} contains '..', expected a name inside the image folder")
    if path.as_posix() == "." or name.endswith("/"):  # a service upload named "." was copied over uploads/
        raise MRNetVLADError(f"{what}: {name!r} names a folder, expected an image's file name")
    if any(unicodedata.category(c) in ("Cc", "Zl", "Zp") for c in name):  # a newline split a pairs line in two
        raise MRNetVLADError(f"{what}: {name!r} contains a control character or line break (newline, tab, ...)")
    try:
        too_long = [p for p in path.parts if len(p.encode("utf-8")) > NAME_MAX]
    except UnicodeEncodeError:
        raise MRNetVLADError(f"{what}: {name!r} is not valid UTF-8") from None
    if too_long:
        raise MRNetVLADError(f"{what}: {too_long[0][:40]!r}... is longer than {NAME_MAX} bytes (a file system's "
                             "limit for one file name)")
    if len(name.encode("utf-8")) > NAME_TOTAL_MAX:
        raise MRNetVLADError(f"{what}: {name[:40]!r}... is longer than {NAME_TOTAL_MAX} bytes")
    return path.as_posix()


def _pose(value: Any, what: str) -> str:
    if isinstance(value, str) and value.strip().startswith("["):  # as stored (a JSON list): checked again as it is
        try:
            value = json.loads(value)
        except (ValueError, RecursionError):
            raise MRNetVLADError(f"{what}: expected numbers, got {value[:40]!r}") from None
    items = value.split() if isinstance(value, str) else value
    if not isinstance(items, (list, tuple)) or not items:
        raise MRNetVLADError(f"{what}: expected numbers (a list, or separated by spaces), got {value!r}")
    try:
        nums = [float(v) for v in items]
    except (TypeError, ValueError):
        raise MRNetVLADError(f"{what}: expected numbers, got {value!r}") from None
    if not all(math.isfinite(v) for v in nums):
        raise MRNetVLADError(f"{what}: numbers must be finite, got {value!r}")
    return json.dumps(nums)


def clean_fields(record: dict, what: str, typed: bool = False) -> dict:
    """Metadata ``record`` checked and converted to column values (empty strings are None).

    ``typed``: the record is JSON, whose values carry their type: a number field must be a JSON
    number (``{"frame": "7"}`` was stored as 7); a text field takes a string or a number (an epoch
    ``timestamp``, a ``utm_zone``), stored as its text. A CSV's cells are text, read as the
    field's type (``1_000`` is not an integer)."""
    if not isinstance(record, dict):
        raise MRNetVLADError(f"{what}: expected an object of metadata fields, got {type(record).__name__}")
    unknown = sorted(set(record) - set(FIELDS) - {"name"})
    if unknown:
        raise MRNetVLADError(f"{what}: unknown field {unknown[0]!r}, expected name or one of {', '.join(FIELDS)}")
    out: dict[str, Any] = {}
    for key, kind in FIELDS.items():
        value = record.get(key)
        if value is None or (isinstance(value, str) and not value.strip()):
            continue
        where = f"{what}.{key}"
        if key == "pose":
            out[key] = _pose(value, where)
        elif kind == "TEXT":
            if not isinstance(value, str | int | float) or isinstance(value, bool):  # 1609459200, zone 33: text
                raise MRNetVLADError(f"{where}: expected text, got {type(value).__name__} {value!r}")  # {"a": 1}: its repr
            out[key] = str(value).strip()
        else:
            try:
                if typed and (isinstance(value, str) or (kind == "INTEGER" and isinstance(value, float)
                                                         and not value.is_integer())):
                    raise TypeError
                if isinstance(value, str) and "_" in value:  # int() and float() read "1_000" as 1000
                    raise ValueError
                num = float(value) if kind == "REAL" else int(value if typed else str(value).strip())
            except (TypeError, ValueError):
                expected = "a number" if kind == "REAL" else "an integer"
                raise MRNetVLADError(f"{where}: expected {expected}, got {value!r}") from None
            if isinstance(value, bool) or (kind == "REAL" and not math.isfinite(num)):
                raise MRNetVLADError(f"{where}: expected {'a finite number' if kind == 'REAL' else 'an integer'}, "
                                     f"got {value!r}")
            low, high = RANGES.get(key, (-(2**63), 2**63 - 1))  # SQLite's INTEGER: a larger one was a traceback
            if not low <= num <= high:
                raise MRNetVLADError(f"{where}: {value!r} is out of range, expected {low:g} .. {high:g}")
            out[key] = num
    return out


def check_records(metadata: Sequence[dict] | None, count: int, what: str = "metadata") -> list[dict]:
    """The metadata of ``count`` images given through Python (``create_map``, ``Map.add``): one
    dict per image, checked and converted as the service's JSON (:func:`clean_fields`, typed), so
    ``{"latitude": 999}`` or an unknown field is refused here too, not stored and lost on reopening."""
    if metadata is None:
        return [{} for _ in range(count)]
    if isinstance(metadata, dict) or not isinstance(metadata, Sequence):
        raise MRNetVLADError(f"{what}: expected a list of {count} dict(s), one per image, got {type(metadata).__name__}")
    if len(metadata) != count:
        raise MRNetVLADError(f"{what}: {len(metadata)} record(s) for {count} image(s), expected one per image")
    out = []
    for i, record in enumerate(metadata):
        if isinstance(record, dict) and "name" in record:
            raise MRNetVLADError(f"{what}[{i}].name: an image's name is given in names, not in its metadata")
        out.append(clean_fields(record, f"{what}[{i}]", typed=True))
    return out


def _json(text: str, what: str) -> Any:
    try:
        return json.loads(text)
    except ValueError as err:
        raise MRNetVLADError(f"{what}: not valid JSON ({err})") from None
    except RecursionError:  # [[[[...]]]] 100000 deep: a 500
        raise MRNetVLADError(f"{what}: not valid JSON (nested too deeply)") from None


def public_fields(row: dict) -> dict:
    """A stored row's metadata as returned to users: non-null fields, pose as a list."""
    out = {k: row[k] for k in FIELDS if row.get(k) is not None}
    if "pose" in out:
        out["pose"] = json.loads(out["pose"])
    return out


def check_threshold(similarity: float | None) -> None:
    """An accept threshold is a cosine similarity in [-1, 1] (None: no threshold)."""
    if similarity is not None and not -1.0 <= float(similarity) <= 1.0:
        raise MRNetVLADError(f"threshold: expected a cosine similarity in [-1, 1], got {similarity}")


def read_metadata_csv(path: Path, names: list[str]) -> list[dict]:
    """Metadata of ``names`` (in that order) from a CSV with a ``name`` column.

    Images the CSV does not list get no metadata; a CSV row naming no image is an error (a
    misspelt name would otherwise be dropped silently).
    """
    by_name = read_metadata_table(path, names)[1]
    return [by_name.get(n, {}) for n in names]


def read_metadata_table(path: Path, names: Sequence[str], among: str = "the images given") -> tuple[list[str], dict[str, dict]]:
    """The metadata columns a CSV with a ``name`` column gives (its header's fields) and the
    checked fields of each image it lists, by name; a row naming none of ``names`` is an error."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:  # -sig: Excel's UTF-8 starts with a BOM
            reader = csv.DictReader(fh)
            if not reader.fieldnames or "name" not in reader.fieldnames:
                raise MRNetVLADError(f"metadata {path}: expected a header row with a 'name' column")
            twice = [c for i, c in enumerate(reader.fieldnames) if c in reader.fieldnames[:i]]
            if twice:  # the last one was stored
                raise MRNetVLADError(f"metadata {path}: column {twice[0]!r} appears twice in the header")
            rows = list(reader)
    except OSError as err:
        raise MRNetVLADError(f"metadata {path}: cannot read ({err.strerror})") from None
    except (UnicodeDecodeError, csv.Error) as err:
        raise MRNetVLADError(f"metadata {path}: not a readable UTF-8 CSV file ({err})") from None
    wanted = set(names)
    by_name: dict[str, dict] = {}
    for line, row in enumerate(rows, start=2):
        if None in row:
            raise MRNetVLADError(f"metadata {path}: line {line} has more values than the header")
        if None in row.values():  # a truncated line: its missing cells would clear those fields
            raise MRNetVLADError(f"metadata {path}: line {line} has fewer values than the header")
        name = check_name(row.get("name"), f"metadata {path} line {line}: name")
        if name in by_name:
            raise MRNetVLADError(f"metadata {path}: line {line} repeats name {name!r}")
        if name not in wanted:
            raise MRNetVLADError(f"metadata {path}: line {line} names {name!r}, which is not among {among}")
        by_name[name] = clean_fields(row, f"metadata {path} line {line}")
    return [f for f in FIELDS if f in (reader.fieldnames or ())], by_name


def parse_metadata_json(text: str | None, names: list[str], what: str = "metadata") -> tuple[list[str], list[dict]]:
    """Names and metadata from a JSON list of objects, one per image, in upload order.

    An object's ``name`` replaces the uploaded file's name. ``text`` None or empty: no metadata.
    """
    if text is None or not str(text).strip():
        return names, [{} for _ in names]
    data = _json(text, what)
    if not isinstance(data, list) or len(data) != len(names):
        raise MRNetVLADError(f"{what}: expected a JSON list of {len(names)} object(s), one per image")
    out_names, records = [], []
    for i, (name, record) in enumerate(zip(names, data)):
        where = f"{what}[{i}]"
        records.append(clean_fields(record, where, typed=True))
        out_names.append(check_name(record.get("name", name), f"{where}.name"))
    return out_names, records


def parse_metadata_updates(text: str | None, what: str = "metadata") -> dict[str, dict]:
    """Metadata changes from a JSON list of objects, each with the ``name`` of an image and the
    fields to set (null clears one; fields it does not give stay): ``{name: {field: value}}``."""
    data = _json(text or "", what)
    if not isinstance(data, list) or not data:
        raise MRNetVLADError(f"{what}: expected a JSON list of objects, each with a name and the fields to set")
    out: dict[str, dict] = {}
    for i, record in enumerate(data):
        where = f"{what}[{i}]"
        fields = clean_fields(record, where, typed=True)  # also refuses a non-object and unknown fields
        name = check_name(record.get("name"), f"{where}.name")
        if name in out:
            raise MRNetVLADError(f"{where}.name: {name!r} is given twice")
        if not set(record) - {"name"}:
            raise MRNetVLADError(f"{where}: no field to set beside name (expected any of {', '.join(FIELDS)})")
        out[name] = {k: fields.get(k) for k in FIELDS if k in record}
    return out
