"""Training-free baselines of the paper's comparison: HOG, CoHOG, DenseVLAD and GeM.

Each method is registered once with :func:`register_method` (below; the recipe for adding one is
``docs/extend/baseline.md``). Registry::

    from mrnetvlad.baselines import get_method, available_methods
    method = get_method("cohog")                      # or get_method("densevlad", {"step": 2})
    db = method.fit_describe(database_images)         # uint8 HxWx3 RGB arrays
    q = method.describe(query_images)
    for start, scores in method.iter_similarity(q, db):   # float32 [chunk, Ndb]
        ...

``gem`` needs the encoder it pools: ``get_method("gem", encoder=load_model())`` (a mrnetvlad
model: its encoder and its input normalisation; a bare encoder module pools inputs normalised
with ``conf`` mean/std unless ``normalize=`` is given). NetVLAD and
NV+SPC are variants of the mrnetvlad model itself, not baselines here.

The VPR-Bench techniques AlexNet, AMOSNet, HybridNet, CALC and RegionVLAD need their authors'
Caffe weights, which cannot be obtained here; asking for them raises :class:`MRNetVLADError`
rather than approximating them under their names (see :data:`UNAVAILABLE_METHODS`).
"""

from __future__ import annotations

import importlib
import inspect
import json
from dataclasses import dataclass
from typing import Any

from mrnetvlad.baselines.base import BaselineMethod
from mrnetvlad.errors import MRNetVLADError

_CAFFE = "needs its authors' Caffe weights, which cannot be obtained here"

UNAVAILABLE_METHODS: dict[str, str] = {
    "alexnet": f"AlexNet (conv3 features, VPR-Bench) {_CAFFE}",
    "amosnet": f"AMOSNet (Chen et al. 2017) {_CAFFE}",
    "hybridnet": f"HybridNet (Chen et al. 2017) {_CAFFE}",
    "calc": f"CALC (Merrill & Huang 2018) {_CAFFE}",
    "regionvlad": f"RegionVLAD (Khaliq et al. 2019) {_CAFFE} (its AlexNet-365 backbone)",
}

#: Optional modules the baselines import, and the PyPI package of each (the ``baselines`` extra).
OPTIONAL_MODULES = {"cv2": "opencv-python-headless", "skimage": "scikit-image"}
EXTRA_INSTALL = "pip install 'mrnetvlad[baselines]'"


@dataclass(frozen=True)
class MethodEntry:
    """A registered baseline: where its class is, its table label, a one-line help and the
    optional modules it imports (checked before any work: :func:`check_requirements`)."""

    name: str
    target: str | type[BaselineMethod]  # "module:Class" (imported on first use) or the class
    label: str
    help: str
    requires: tuple[str, ...] = ()


#: Every registered baseline by name, in registration order (filled by :func:`register_method`).
BASELINES: dict[str, MethodEntry] = {}


def _key(name: str) -> str:
    return str(name).strip().lower().replace("-", "").replace("_", "")


def register_method(
    name: str, target: str | type[BaselineMethod], label: str | None = None, help: str = "",
    requires: tuple[str, ...] = (),
) -> MethodEntry:
    """Register a baseline under ``name`` (looked up case- and ``-``/``_``-insensitively).

    ``target`` is a :class:`BaselineMethod` subclass or its ``"module:Class"`` path (imported when
    the method is first asked for, so optional dependencies load only then). Constructor
    arguments other than ``conf`` become the ``**kwargs`` of :func:`get_method`; those without
    a default are required (the pipeline passes ``encoder=`` and ``normalize=`` to a method whose
    constructor names ``encoder``). ``requires``: modules it imports that may be missing (keys
    of :data:`OPTIONAL_MODULES`, or any importable name).
    """
    if not isinstance(target, str) and not (isinstance(target, type) and issubclass(target, BaselineMethod)):
        raise MRNetVLADError(f"method {name!r}: expected a BaselineMethod subclass or 'module:Class', got {target!r}")
    for old in [n for n in BASELINES if _key(n) == _key(name)]:
        del BASELINES[old]  # re-registering replaces
    entry = MethodEntry(name, target, label or name, help, tuple(requires))
    BASELINES[name] = entry
    return entry


register_method("hog", "mrnetvlad.baselines.hog:HOGMethod", "HOG", "HOG of the whole image", ("cv2", "skimage"))
register_method("cohog", "mrnetvlad.baselines.cohog:CoHOGMethod", "CoHOG", "region HOG, region-to-region matching",
                ("cv2", "skimage"))
register_method("densevlad", "mrnetvlad.baselines.densevlad:DenseVLADMethod", "DenseVLAD", "dense RootSIFT VLAD",
                ("cv2",))
register_method("gem", "mrnetvlad.baselines.gem:GeMMethod", "GeM (VGG-16)", "GeM pooling of the encoder's map")


def available_methods() -> list[str]:
    """Names :func:`get_method` accepts, in registration order."""
    return list(BASELINES)


def _entry(name: str) -> MethodEntry:
    key = _key(name)
    if key in UNAVAILABLE_METHODS:
        raise MRNetVLADError(f"method {name!r} is not available: {UNAVAILABLE_METHODS[key]}")
    entry = next((e for n, e in BASELINES.items() if _key(n) == key), None)
    if entry is None:
        raise MRNetVLADError(
            f"method {name!r}: unknown, expected one of {available_methods()} "
            f"(not available here: {sorted(UNAVAILABLE_METHODS)})"
        )
    return entry


def check_requirements(name: str) -> None:
    """Refuse, in one line naming the install command, a method whose optional modules are
    missing (so a run stops before describing anything)."""
    entry = _entry(name)
    missing = []
    for module in entry.requires:
        try:
            importlib.import_module(module)
        except ImportError:
            missing.append(module)
    if missing:
        what = ", ".join(f"{OPTIONAL_MODULES.get(m, m)} (module {m})" for m in missing)
        raise MRNetVLADError(f"method {entry.name!r} needs {what}, which is not installed: {EXTRA_INSTALL}")


def method_class(name: str) -> type[BaselineMethod]:
    """The class registered as ``name`` (imported now if registered by path)."""
    entry = _entry(name)
    check_requirements(name)
    if isinstance(entry.target, str):
        module, _, attr = entry.target.partition(":")
        return getattr(importlib.import_module(module), attr)
    return entry.target


def method_identity(name: str) -> str:
    """Which implementation ``name`` is now: its class and default settings (a cache key part: a
    method registered again under its name, other class or defaults, reused the old descriptors)."""
    cls = method_class(name)
    return f"{cls.__module__}:{cls.__qualname__}:{json.dumps(cls.default_conf, sort_keys=True, default=str)}"


def method_arguments(name: str) -> dict[str, bool]:
    """Constructor arguments of method ``name`` besides ``conf``: ``{argument: required}``."""
    params = list(inspect.signature(method_class(name).__init__).parameters.values())[1:]
    return {p.name: p.default is inspect.Parameter.empty for p in params
            if p.name != "conf" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)}


def get_method(name: str, conf: Any = None, **kwargs: Any) -> BaselineMethod:
    """A new baseline method by name.

    Args:
        name: one of :func:`available_methods` (case-insensitive).
        conf: the method's config dataclass or a dict of overrides of its ``default_conf``.
        **kwargs: constructor arguments of the method (``gem`` needs ``encoder=``; it also takes
            ``normalize=`` and ``whitening=``).

    Raises:
        MRNetVLADError: for an unavailable method (Caffe weights), an unknown name, a bad
            config field, or a missing / unknown constructor argument.
    """
    cls = method_class(name)
    args = method_arguments(name)
    unknown = sorted(set(kwargs) - set(args))
    if unknown:
        takes = ", ".join(f"{a}=" for a in args) or "no argument but conf"
        raise MRNetVLADError(f"method {name!r} takes no argument {unknown[0]!r} (it takes {takes})")
    missing = [a for a, required in args.items() if required and a not in kwargs]
    if missing:
        raise MRNetVLADError(
            f"method {name!r} needs {', '.join(f'{a}=' for a in missing)}: get_method({name!r}, "
            f"{missing[0]}=...) (for 'encoder': the module whose feature map it pools)"
        )
    return cls(conf=conf, **kwargs)


__all__ = [
    "BASELINES", "BaselineMethod", "MethodEntry", "OPTIONAL_MODULES", "UNAVAILABLE_METHODS", "available_methods",
    "check_requirements",
    "get_method", "method_arguments", "method_class", "register_method",
]
