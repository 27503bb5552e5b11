"""mrnetvlad — MultiRes-NetVLAD visual place recognition.

The public API in one import::

    from mrnetvlad import load_model
    model = load_model(weights="auto")          # ImageNet VGG-16, k-means vocabulary to fit
    descs = model.describe(paths, variant="BR+MLR")
"""

from __future__ import annotations

__version__ = "0.1.0"

from mrnetvlad.errors import MRNetVLADError

__all__ = ["MRNetVLADError", "__version__", "load_model", "MRNetVLAD"]


def __getattr__(name: str):  # lazy: `import mrnetvlad` must not pay for torch
    if name in ("load_model", "MRNetVLAD"):
        from mrnetvlad.models import model as _model

        return getattr(_model, name)
    raise AttributeError(name)
