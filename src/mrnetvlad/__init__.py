"""mrnetvlad — MultiRes-NetVLAD visual place recognition.

The public API in one import::

    from mrnetvlad import describe_paths, load_model
    from mrnetvlad.pipelines.common import ensure_vocabulary
    model = load_model(weights="auto")          # ImageNet VGG-16, k-means vocabulary to fit
    ensure_vocabulary(model, database_paths)    # describing before it is refused (random centres)
    descs = describe_paths(model, paths, ["BR+MLR"])["BR+MLR"]
"""

from __future__ import annotations

__version__ = "0.1.0"

from mrnetvlad.errors import MRNetVLADError

__all__ = ["MRNetVLADError", "__version__", "load_model", "MRNetVLAD", "describe_paths"]

# lazy: `import mrnetvlad` must not pay for torch
_LAZY = {"load_model": "mrnetvlad.factory", "MRNetVLAD": "mrnetvlad.models.model", "describe_paths": "mrnetvlad.describe"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(name)
