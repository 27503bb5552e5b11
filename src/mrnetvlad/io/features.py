"""Global-descriptor feature files (h5) in the layout hloc reads.

One group per image name (the image's path relative to the image folder, after an optional
prefix such as ``query/``), holding dataset ``global_descriptor``; the extraction configuration
is a JSON string in the file attribute ``mrnetvlad_config`` and the model fingerprint
(:func:`mrnetvlad.models.fingerprint.model_fingerprint` of the model and variant) is the file
attribute ``mrnetvlad_fingerprint``. Attributes, not datasets: hloc's ``list_h5_names`` takes
the parent group of *every* dataset in the file as an image name.

Writing (kill-safe, in parts, one extract at a time): :mod:`mrnetvlad.io.feature_parts`.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import h5py
import numpy as np

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import atomic_path

CONFIG_ATTR = "mrnetvlad_config"
FINGERPRINT_ATTR = "mrnetvlad_fingerprint"
DATASET = "global_descriptor"
T = TypeVar("T")


def check_prefix(prefix: str) -> str:
    """Refuse a name prefix that h5 or a pairs file cannot hold as given (returns it).

    A prefix is prepended verbatim (``query/`` makes ``query/0001.jpg``); it may not start with
    ``/``, hold empty, ``.`` or ``..`` path parts, whitespace (pairs files are space-separated)
    or commas (Kapture's pairs files are comma-separated)."""
    if not prefix:
        return prefix
    parts = prefix.split("/")
    inner = parts[:-1] if prefix.endswith("/") else parts
    bad = (prefix.startswith("/") or any(p in ("", ".", "..") for p in inner)
           or any(c.isspace() for c in prefix) or "," in prefix)
    if bad:
        raise MRNetVLADError(
            f"prefix {prefix!r}: expected a relative name prefix such as 'query/' (no leading '/', no empty, '.' "
            "or '..' parts, no spaces or commas)"
        )
    return prefix


def _open_error(path: Path, err: Exception) -> MRNetVLADError:
    return MRNetVLADError(f"feature file {path}: not a readable h5 file ({err})")


def read_fingerprint(path: Path) -> str | None:
    """The model fingerprint stored in an h5 feature file (None: written without one)."""
    try:
        with h5py.File(path, "r") as fh:
            raw = fh.attrs.get(FINGERPRINT_ATTR)
    except (OSError, RuntimeError, KeyError, ValueError) as err:  # h5py raises all of these on corrupt files
        raise _open_error(path, err) from None
    if raw is None:
        return None
    return raw.decode() if isinstance(raw, bytes) else str(raw)


def read_config(path: Path) -> dict | None:
    """The extraction configuration stored in an h5 feature file (None if absent)."""
    try:
        with h5py.File(path, "r") as fh:
            raw = fh.attrs.get(CONFIG_ATTR)
    except (OSError, RuntimeError, KeyError, ValueError) as err:  # h5py raises all of these on corrupt files
        raise _open_error(path, err) from None
    if raw is None:
        return None
    try:
        config = json.loads(raw)
    except (TypeError, ValueError) as err:
        raise MRNetVLADError(f"feature file {path}: attribute {CONFIG_ATTR} is not a JSON configuration ({err})") from None
    if not isinstance(config, dict):
        raise MRNetVLADError(f"feature file {path}: attribute {CONFIG_ATTR} is not a JSON mapping")
    return config


def list_names(path: Path) -> list[str]:
    """Names (relative image paths) of every descriptor in an h5 feature file."""
    return list(each_descriptor(path, lambda dataset: None))


def each_descriptor(path: Path, read: Callable[[h5py.Dataset], T]) -> dict[str, T]:
    """``read(dataset)`` of every descriptor dataset in an h5 feature file, by image name (file order)."""
    found: dict[str, T] = {}

    def visit(name: str, obj) -> None:
        if isinstance(obj, h5py.Dataset) and name.endswith("/" + DATASET):
            found[name[: -len(DATASET) - 1]] = read(obj)

    try:
        with h5py.File(path, "r") as fh:
            fh.visititems(visit)
    except (OSError, RuntimeError, KeyError, ValueError) as err:  # h5py raises all of these on corrupt files
        raise _open_error(path, err) from None
    return found


def read_descriptors(path: Path, names: Iterable[str], dtype=np.float32) -> np.ndarray:
    """Descriptors of ``names`` (in that order) from an h5 feature file."""
    names = list(names)
    try:
        with h5py.File(path, "r") as fh:
            missing = [n for n in names if f"{n}/{DATASET}" not in fh]
            if missing:
                raise MRNetVLADError(f"feature file {path}: has no descriptor for {missing[0]!r} ({len(missing)} missing)")
            if not names:
                return np.zeros((0, 0), dtype=dtype)
            first = fh[f"{names[0]}/{DATASET}"]
            if not isinstance(first, h5py.Dataset) or len(first.shape) != 1:
                raise MRNetVLADError(f"feature file {path}: {names[0]}/{DATASET} is not a 1-D descriptor")
            out = np.empty((len(names), first.shape[-1]), dtype=dtype)
            for i, n in enumerate(names):
                out[i] = fh[f"{n}/{DATASET}"][()]
    except MRNetVLADError:
        raise
    except (OSError, RuntimeError, KeyError, ValueError, TypeError) as err:  # corrupt file, wrong shapes or types
        raise MRNetVLADError(f"feature file {path}: cannot read descriptors ({type(err).__name__}: {err})") from None
    bad = np.flatnonzero(~np.isfinite(out).all(axis=1))
    if len(bad):  # named here: the search's "descriptors contain NaN (check the weights)" named neither
        raise MRNetVLADError(f"feature file {path}: the descriptor of {names[bad[0]]!r} holds NaN or inf "
                             f"({len(bad)} such); extract it again")
    return out


#: Keys the extraction configuration gained after files were made: compared only where recorded.
LATER_KEYS = ("folder",)


def as_recorded(old: dict, config: dict) -> dict:
    """``config`` without the :data:`LATER_KEYS` that ``old`` (a file's, or a parts folder's)
    lacks, and with ``old``'s checkpoint path where both hold one model (one fingerprint): the
    path is where the model was read, typed another way (``m.pth``, ``./m.pth``, absolute) or
    from another folder, which refused the resume or the append."""
    out = {k: v for k, v in config.items() if k in old or k not in LATER_KEYS}
    if old.get("fingerprint") is not None and old.get("fingerprint") == out.get("fingerprint") \
            and old.get("checkpoint") and out.get("checkpoint"):
        out["checkpoint"] = old["checkpoint"]
    return out


def check_compatible(path: Path, config: dict) -> None:
    """Refuse to append to ``path`` when it was made with another configuration, or from another
    image folder (its names are relative to the folder: another folder's ``0001.jpg`` would be
    taken for the one already there and skipped). Files older than the ``folder`` key are
    compared without it."""
    old = read_config(path)
    config = config if old is None else as_recorded(old, config)
    if old is not None and old.get("folder") != config.get("folder"):
        raise MRNetVLADError(f"feature file {path}: holds the images of {old['folder']}, not of {config['folder']} "
                             "(names are relative to the folder, so a name in both would be skipped as done); "
                             "write them to another --out, or give the same folder")
    if old is not None and old != config:
        diff = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k))
        raise MRNetVLADError(
            f"feature file {path}: was made with another configuration (differs in {', '.join(diff)}); "
            "write to a new file or use the same settings"
        )


@dataclass
class FeatureFile:
    """Everything of one h5 feature file: names (file order), descriptors (rows follow the
    names, float32), the model fingerprint and the extraction configuration (None: absent)."""

    path: Path
    names: list[str]
    descriptors: np.ndarray
    fingerprint: str | None
    config: dict | None

    @property
    def prefix(self) -> str:
        """The name prefix the file was extracted with (``extract --prefix``; '' when none)."""
        return str((self.config or {}).get("prefix") or "")

    @property
    def precision(self) -> str:
        """The encoder precision the descriptors were made in (:func:`precision_of`)."""
        return precision_of(self.config)


def precision_of(config: dict | None) -> str:
    """The encoder precision recorded in a feature file's configuration (fp32 for files older than the setting)."""
    return str((config or {}).get("precision") or "fp32")


def load_features(path: str | Path) -> FeatureFile:
    """Read a whole h5 feature file (one error line naming it when it is missing or corrupt)."""
    path = Path(path)
    if not path.is_file():
        raise MRNetVLADError(f"feature file {path}: no such file")
    names = list_names(path)
    if not names:
        raise MRNetVLADError(f"feature file {path}: holds no '{DATASET}' datasets")
    return FeatureFile(path, names, read_descriptors(path, names), read_fingerprint(path), read_config(path))


# -- patch descriptors ------------------------------------------------------------------------
#: Per-image datasets of a patch file, beside ``global_descriptor``: descriptors (N, dim)
#: float16, centres (N, 2) float32 (x, y pixels of the base resolution), window size and pyramid
#: level (N,) int16 of each patch.
PATCH_DATASETS = ("patch_descriptors", "patch_centres", "patch_sizes", "patch_levels")
PATCH_DTYPES = {"patch_descriptors": np.float16, "patch_centres": np.float32, "patch_sizes": np.int16,
                "patch_levels": np.int16}
#: File attribute: the patch settings (JSON), beside ``mrnetvlad_config`` and the fingerprint.
PATCH_CONFIG_ATTR = "mrnetvlad_patch_config"
#: Group holding file-wide arrays (the patch PCA); it has no ``global_descriptor``, so it is no image.
PATCH_ARRAYS_GROUP = "_patch_arrays"


@dataclass
class PatchFile:
    """A patch file read whole: per image name its global descriptor (or None) and patch arrays
    (``PATCH_DATASETS``), the model fingerprint, the patch settings and the file-wide arrays."""

    path: Path
    images: dict[str, dict[str, np.ndarray]]
    fingerprint: str | None
    config: dict | None
    arrays: dict[str, np.ndarray]


def write_patch_file(path: str | Path, images: dict[str, dict[str, np.ndarray]], fingerprint: str,
                     config: dict, arrays: dict[str, np.ndarray], global_config: dict | None = None) -> Path:
    """Write (atomically, replacing ``path``) one group per image name holding its
    ``global_descriptor`` (when given) and the ``PATCH_DATASETS`` in their stored types, the
    fingerprint and patch settings as file attributes, and ``arrays`` under
    ``PATCH_ARRAYS_GROUP``. ``global_config`` (the global descriptors' ``variant`` ...) becomes
    ``mrnetvlad_config``, so the file is also a feature file (``evaluate --features F,F``)."""
    path = Path(path)
    with atomic_path(path, ".h5.tmp") as tmp:
        with h5py.File(tmp, "w") as fh:
            fh.attrs[FINGERPRINT_ATTR] = fingerprint
            if global_config is not None:
                fh.attrs[CONFIG_ATTR] = json.dumps(global_config, sort_keys=True)
            fh.attrs[PATCH_CONFIG_ATTR] = json.dumps(config, sort_keys=True)
            grp = fh.create_group(PATCH_ARRAYS_GROUP)
            for key, arr in arrays.items():
                grp.create_dataset(key, data=arr)
            for name, data in images.items():
                g = fh.create_group(name)
                if data.get(DATASET) is not None:
                    g.create_dataset(DATASET, data=np.asarray(data[DATASET], dtype=np.float32))
                for key in PATCH_DATASETS:
                    g.create_dataset(key, data=np.asarray(data[key], dtype=PATCH_DTYPES[key]))
    return path


def patch_names(path: str | Path) -> set[str]:
    """Names of the images a patch file holds patches of (nothing is read but the layout)."""
    names: set[str] = set()

    def visit(name: str, obj) -> None:
        if isinstance(obj, h5py.Group) and PATCH_DATASETS[0] in obj:
            names.add(name)

    try:
        with h5py.File(path, "r") as fh:
            fh.visititems(visit)
    except (OSError, RuntimeError, KeyError, ValueError) as err:  # corrupt file
        raise MRNetVLADError(f"patch file {path}: not a readable h5 file ({err})") from None
    return names


def read_patch_file(path: str | Path, names: Iterable[str] | None = None) -> PatchFile:
    """Read a whole patch file (one error line naming it when it is missing, corrupt or holds no
    patches); with ``names``, only the images of those names that it holds."""
    path = Path(path)
    if not path.is_file():
        raise MRNetVLADError(f"patch file {path}: no such file")
    images: dict[str, dict[str, np.ndarray]] = {}

    def visit(name: str, obj) -> None:
        if isinstance(obj, h5py.Group) and PATCH_DATASETS[0] in obj:
            images[name] = {k: obj[k][()] for k in (DATASET, *PATCH_DATASETS) if k in obj}

    try:
        with h5py.File(path, "r") as fh:
            if names is None:
                fh.visititems(visit)
            for name in names or ():
                if name in fh:
                    visit(name, fh[name])
            raw = fh.attrs.get(PATCH_CONFIG_ATTR)
            fp = fh.attrs.get(FINGERPRINT_ATTR)
            arrays = {k: v[()] for k, v in fh[PATCH_ARRAYS_GROUP].items()} if PATCH_ARRAYS_GROUP in fh else {}
        config = json.loads(raw) if raw is not None else None
    except (OSError, RuntimeError, KeyError, ValueError, TypeError) as err:  # corrupt file or attributes
        raise MRNetVLADError(f"patch file {path}: not a readable patch file ({type(err).__name__}: {err})") from None
    if (not images and names is None) or not isinstance(config, dict):
        raise MRNetVLADError(f"patch file {path}: holds no '{PATCH_DATASETS[0]}' datasets and patch settings")
    for name, data in images.items():
        missing = [k for k in PATCH_DATASETS if k not in data]
        n = {len(data[k]) for k in PATCH_DATASETS if k in data}
        if missing or len(n) != 1:
            raise MRNetVLADError(f"patch file {path}: image {name!r} has incomplete patch datasets")
    fingerprint = None if fp is None else (fp.decode() if isinstance(fp, bytes) else str(fp))
    return PatchFile(path, images, fingerprint, config, arrays)
