"""Typed configuration: dataclasses with YAML presets (``mrnetvlad/presets/*.yaml``).

Every dataclass converts to and from plain dicts (for checkpoints, feature-file attributes and
results JSON), and refuses unknown or ill-typed fields with an error naming the field.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import re
import types
import typing
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, TypeVar

import yaml

from mrnetvlad.errors import MRNetVLADError

T = TypeVar("T")

VARIANTS = ("BR", "BR+MLR", "BR+SPC")


def parse_resize(text: str | None) -> tuple[int, int] | None:
    """``"640x480"`` -> (640, 480) as (width, height); ``None``/``"none"`` keeps the image size."""
    if text is None or str(text).lower() in ("", "none", "native"):
        return None
    if isinstance(text, (list, tuple)) and len(text) == 2:
        w, h = int(text[0]), int(text[1])
    else:
        m = re.fullmatch(r"\s*(\d+)\s*[xX*,]\s*(\d+)\s*", str(text))
        if not m:
            raise MRNetVLADError(f"resize: {text!r} is not WIDTHxHEIGHT, e.g. 640x480")
        w, h = int(m.group(1)), int(m.group(2))
    if w < 1 or h < 1 or w > 16384 or h > 16384:
        raise MRNetVLADError(f"resize: {w}x{h} is out of range, expected 1..16384 per side")
    return (w, h)


def format_resize(size) -> str | None:
    """(width, height) -> ``"640x480"`` (None: the image's own size), :func:`parse_resize`'s inverse."""
    return f"{size[0]}x{size[1]}" if size else None


def first_repeat(values):
    """The first value that appears earlier in ``values`` too (None when each is given once):
    what "X given twice" refusals name."""
    seen = []
    for v in values:
        if v in seen:
            return v
        seen.append(v)
    return None


def scales_text(value: Any, name: str) -> str:
    """A pyramid setting given in a config file, as the text ``--scales`` takes: a number L is
    the levels 1..L (as :func:`mrnetvlad.models.pyramid.parse_scales` reads an int; YAML's
    ``scales: 3`` was the text "3", the single factor 3), a list its factors in order."""
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        if value < 1:
            raise MRNetVLADError(f"{name}: L must be >= 1, got {value}")
        return f"1-{int(value)}"
    if isinstance(value, (list, tuple)) and value and all(
            isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in value):
        return ",".join(str(int(v)) for v in value)
    if not isinstance(value, str):
        raise MRNetVLADError(f"{name}: expected e.g. '1-10', '1,2,4', 'gaussian:2', an integer L or a list of factors, "
                             f"got {value!r}")
    return value


#: A config field holding a pyramid (``scales: 10`` is 1..10, ``scales: [1, 2, 4]`` its factors).
ScalesText = Annotated[str, scales_text]


def check_variant(variant: str) -> str:
    """Return ``variant`` if it is one of BR, BR+MLR, BR+SPC, else raise naming the field."""
    if variant not in VARIANTS:
        raise MRNetVLADError(f"variant: unknown {variant!r}, expected one of {', '.join(VARIANTS)}")
    return variant


_YAML11_FLOAT = re.compile(r"[-+]?\d+(\.\d*)?[eE][-+]?\d+")


def _coerce(tp: Any, value: Any, name: str) -> Any:
    origin = typing.get_origin(tp)
    if origin is Annotated:  # a field with its own reading (ScalesText)
        return tp.__metadata__[0](value, name)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, prefix=f"{name}.")
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        given = [arg for arg in args if arg is not type(None)]
        if len(given) == 1:  # X | None: X's own message ("expected a number, got 'a'")
            return _coerce(given[0], value, name)
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value, name)
            except MRNetVLADError:
                continue
        raise MRNetVLADError(f"{name}: {value!r} does not fit type {tp}")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise MRNetVLADError(f"{name}: expected a list, got {value!r}")
        (inner, *_) = typing.get_args(tp) or (Any,)
        return [_coerce(inner, v, f"{name}[]") for v in value]
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise MRNetVLADError(f"{name}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise MRNetVLADError(f"{name}: expected true/false, got {value!r}")
    if tp is float and isinstance(value, str) and _YAML11_FLOAT.fullmatch(value.strip()):
        value = float(value)  # `lr: 1e-3`: PyYAML (YAML 1.1) reads a number without a dot as a string
    if tp in (int, float):
        # numbers.Real: numpy's scalars too (np.int64(8) became an object no safe loader reads)
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise MRNetVLADError(f"{name}: expected a number, got {value!r}")
        if math.isnan(value) or (tp is int and math.isinf(value)):  # int(nan) was a ValueError traceback
            raise MRNetVLADError(f"{name}: expected {'an integer' if tp is int else 'a number'}, got {value!r}")
        if tp is int and float(value) != int(value):
            raise MRNetVLADError(f"{name}: expected an integer, got {value!r}")
        return tp(value)
    if tp is str:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)
        if not isinstance(value, str):
            raise MRNetVLADError(f"{name}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: dict | None, prefix: str = "") -> T:
    """Build dataclass ``cls`` from a dict, refusing unknown fields and wrong types."""
    if data is None:
        return cls()
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise MRNetVLADError(f"{prefix.rstrip('.') or cls.__name__}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls, include_extras=True)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise MRNetVLADError(f"{prefix}{unknown[0]}: unknown field, expected one of {sorted(names)}")
    kwargs = {k: _coerce(hints[k], v, f"{prefix}{k}") for k, v in data.items()}
    return cls(**kwargs)


def check_at_least(obj: Any, prefix: str = "", **minimums: float) -> None:
    """Refuse a field of ``obj`` below its minimum, one line naming it (None is left to the
    field's own meaning): ``check_at_least(conf, batch_size=1, seed=0)``."""
    for name, low in minimums.items():
        check_value_at_least(prefix + name, getattr(obj, name), low)


def check_value_at_least(name: str, value: float | None, low: float) -> None:
    """Refuse one value below ``low`` (None passes), one line naming ``name``."""
    if value is not None and value < low:
        raise MRNetVLADError(f"{name}: expected >= {low}, got {value}")


# Fields of nested configs that have a command-line flag of their own (the rest are set as name=value).
NESTED_FLAGS = {"cluster.seed": "--vocabulary-seed"}


def changed(name: str, value: Any, default: Any) -> str | None:
    """How setting ``name`` differs from its default, as a user set it (``--weights random``;
    ``--vocabulary-seed 5`` or ``cluster.niter=3`` for a field of a nested config), or None."""
    if value == default:
        return None
    if dataclasses.is_dataclass(value) and dataclasses.is_dataclass(default):
        shown = []
        for f in dataclasses.fields(value):
            mine, theirs, key = getattr(value, f.name), getattr(default, f.name), f"{name}.{f.name}"
            if mine != theirs:
                shown.append(f"{NESTED_FLAGS[key]} {mine}" if key in NESTED_FLAGS else f"{key}={mine}")
        return ", ".join(shown)
    return f"--{name.replace('_', '-')} {value}"


def to_dict(obj: Any) -> dict:
    """A dataclass as a plain, JSON-serialisable dict."""
    return dataclasses.asdict(obj)


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping: plain PyYAML keeps the
    last, so a setting typed twice in a config would run with whichever came later, silently."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # '<<: *base' may be overridden
                continue
            key = self.construct_object(key_node, deep=True)
            if not isinstance(key, (str, int, float, bool)):
                continue
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} given twice (line {key_node.start_mark.line + 1})",
                    key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def load_yaml(path: Path) -> dict:
    """Read a YAML mapping with a clear error for a missing or malformed file or a key given
    twice."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise MRNetVLADError(f"{path}: cannot read config ({err.strerror})") from err
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.YAMLError as err:
        raise MRNetVLADError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise MRNetVLADError(f"{path}: expected a YAML mapping at the top level")
    return data


def list_presets() -> list[str]:
    """Names of the presets shipped in the package."""
    root = resources.files("mrnetvlad") / "presets"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml"))


def load_preset(name: str) -> dict:
    """The YAML mapping of a shipped preset."""
    root = resources.files("mrnetvlad") / "presets"
    target = root / f"{name}.yaml"
    if not target.is_file():
        raise MRNetVLADError(f"preset: unknown {name!r}, expected one of {', '.join(list_presets()) or '(none)'}")
    return yaml.load(target.read_text(), Loader=_UniqueKeyLoader) or {}
