"""Typed configuration: dataclasses with YAML presets (``mrnetvlad/presets/*.yaml``).

Every dataclass converts to and from plain dicts (for checkpoints, feature-file attributes and
results JSON), and refuses unknown or ill-typed fields with an error naming the field.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import yaml

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.preprocessing import PreprocessingConfig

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


def check_variant(variant: str) -> str:
    """Return ``variant`` if it is one of BR, BR+MLR, BR+SPC, else raise naming the field."""
    if variant not in VARIANTS:
        raise MRNetVLADError(f"variant: unknown {variant!r}, expected one of {', '.join(VARIANTS)}")
    return variant


@dataclass
class ModelConfig:
    """Architecture and input settings of a MR-NetVLAD model (stored in every checkpoint)."""

    num_clusters: int = 64
    encoder_dim: int = 512
    scales: str = "1-10"
    resize: list[int] | None = field(default_factory=lambda: [640, 480])
    trainable: str = "conv4+conv5"
    vlad_bias: bool = False
    preprocessing: PreprocessingConfig = field(default_factory=PreprocessingConfig)
    # Levels too small for a conv5_3 map: error (default) or skip them, logged.
    skip_small_levels: bool = False
    # The weights asked for (a file, "auto" or "random": re-resolvable, e.g. on resume) and,
    # for the record, which source and file they resolved to.
    weights: str = "auto"
    weights_resolved: str | None = None
    # Scale-specific vocabulary (supplementary table "common_distrib_vocab"): K_l centres for
    # each pyramid level, in the order of ``scales`` (e.g. [34, 18, 12] for "1,2,4"). None: one
    # vocabulary of ``num_clusters`` shared by every level (the paper's method). Their sum must
    # equal ``num_clusters`` (the descriptor keeps K * D entries); stride pyramids with the base
    # level (factor 1) only, and no ``skip_small_levels`` (each level owns a block).
    scale_clusters: list[int] | None = None
    # BR+SPC regions: "cover" cuts each side so that every conv5 position is in one region per
    # grid; "paper" cuts int(size / g) positions per cell from 0 and drops the leftover rows and
    # columns, as the authors' spnetvlad does (mrnetvlad.models.netvlad.SPC_REGION_RULES).
    spc_regions: str = "cover"

    def validate(self) -> None:
        from mrnetvlad.models.pyramid import parse_scales

        if self.num_clusters < 1:
            raise MRNetVLADError(f"num_clusters: expected >= 1, got {self.num_clusters}")
        if self.encoder_dim != 512:
            raise MRNetVLADError(f"encoder_dim: VGG-16 conv5_3 has 512 channels, got {self.encoder_dim}")
        if self.spc_regions not in ("cover", "paper"):
            raise MRNetVLADError(f"spc_regions: unknown {self.spc_regions!r}, expected one of cover, paper")
        spec = parse_scales(self.scales)
        if self.scale_clusters is not None:
            self._validate_scale_clusters(spec)
        if self.resize is not None:
            self.resize = list(parse_resize(self.resize))
        self.preprocessing.validate()

    def _validate_scale_clusters(self, spec) -> None:
        ks = self.scale_clusters
        if not isinstance(ks, (list, tuple)) or not ks:
            raise MRNetVLADError(f"scale_clusters: expected a list of positive integers, got {ks!r}")
        if any(isinstance(k, bool) or not isinstance(k, int) or k < 1 for k in ks):
            raise MRNetVLADError(f"scale_clusters: expected positive integers, got {list(ks)}")
        if spec.mode != "stride":
            raise MRNetVLADError(f"scale_clusters: needs a stride pyramid (e.g. scales '1,2,4'), got scales {self.scales!r}")
        if len(ks) != spec.num_levels:
            raise MRNetVLADError(
                f"scale_clusters: expected one entry per pyramid level ({spec.num_levels} for scales "
                f"{self.scales!r}), got {len(ks)}"
            )
        if 1 not in spec.factors:
            raise MRNetVLADError(f"scale_clusters: the pyramid must hold the base level (factor 1), got scales {self.scales!r}")
        if sum(ks) != self.num_clusters:
            raise MRNetVLADError(
                f"scale_clusters: {list(ks)} sum to {sum(ks)}, but num_clusters is {self.num_clusters}; "
                f"set num_clusters: {sum(ks)}"
            )
        if self.skip_small_levels:
            raise MRNetVLADError("scale_clusters: cannot be combined with skip_small_levels (every level owns a block)")
        self.scale_clusters = [int(k) for k in ks]


def _coerce(tp: Any, value: Any, name: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, prefix=f"{name}.")
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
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
    if tp in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise MRNetVLADError(f"{name}: expected a number, got {value!r}")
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
        raise MRNetVLADError(f"{prefix or cls.__name__}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise MRNetVLADError(f"{prefix}{unknown[0]}: unknown field, expected one of {sorted(names)}")
    kwargs = {k: _coerce(hints[k], v, f"{prefix}{k}") for k, v in data.items()}
    return cls(**kwargs)


def to_dict(obj: Any) -> dict:
    """A dataclass as a plain, JSON-serialisable dict."""
    return dataclasses.asdict(obj)


def load_yaml(path: Path) -> dict:
    """Read a YAML mapping with a clear error for a missing or malformed file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise MRNetVLADError(f"{path}: cannot read config ({err.strerror})") from err
    try:
        data = yaml.safe_load(text)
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
    return yaml.safe_load(target.read_text()) or {}
