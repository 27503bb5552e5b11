"""Training-free baselines of the paper's comparison: HOG, CoHOG, DenseVLAD and GeM.

Registry::

    from mrnetvlad.baselines import get_method, available_methods
    method = get_method("cohog")                      # or get_method("densevlad", {"step": 2})
    db = method.fit_describe(database_images)         # uint8 HxWx3 RGB arrays
    q = method.describe(query_images)
    for start, scores in method.iter_similarity(q, db):   # float32 [chunk, Ndb]
        ...

``gem`` needs the encoder it pools: ``get_method("gem", encoder=vgg16_conv5_3)``. NetVLAD and
NV+SPC are variants of the mrnetvlad model itself, not baselines here.

The VPR-Bench techniques AlexNet, AMOSNet, HybridNet, CALC and RegionVLAD need their authors'
Caffe weights, which cannot be obtained here; asking for them raises :class:`MRNetVLADError`
rather than approximating them under their names (see :data:`UNAVAILABLE_METHODS`).
"""

from __future__ import annotations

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

_METHODS = ("hog", "cohog", "densevlad", "gem")


def available_methods() -> list[str]:
    """Names :func:`get_method` accepts."""
    return list(_METHODS)


def get_method(name: str, conf: Any = None, **kwargs: Any) -> BaselineMethod:
    """A new baseline method by name.

    Args:
        name: one of :func:`available_methods` (case-insensitive).
        conf: the method's config dataclass or a dict of overrides of its ``default_conf``.
        **kwargs: constructor arguments of the method (``gem`` needs ``encoder=``; it also takes
            ``normalize=`` and ``whitening=``).

    Raises:
        MRNetVLADError: for an unavailable method (Caffe weights), an unknown name, a bad
            config field, or ``gem`` without an encoder.
    """
    key = str(name).strip().lower().replace("-", "").replace("_", "")
    if key in UNAVAILABLE_METHODS:
        raise MRNetVLADError(f"method {name!r} is not available: {UNAVAILABLE_METHODS[key]}")
    if kwargs and key != "gem":
        raise MRNetVLADError(
            f"method {name!r} takes no argument {sorted(kwargs)[0]!r} (only 'gem' takes encoder=, "
            "normalize=, whitening=)"
        )
    if key == "hog":
        from mrnetvlad.baselines.hog import HOGMethod

        return HOGMethod(conf)
    if key == "cohog":
        from mrnetvlad.baselines.cohog import CoHOGMethod

        return CoHOGMethod(conf)
    if key == "densevlad":
        from mrnetvlad.baselines.densevlad import DenseVLADMethod

        return DenseVLADMethod(conf)
    if key == "gem":
        from mrnetvlad.baselines.gem import GeMMethod

        encoder = kwargs.pop("encoder", None)
        if encoder is None:
            raise MRNetVLADError(
                "method 'gem' needs the encoder it pools: get_method('gem', encoder=...) "
                "(the VGG-16 conv5_3 module)"
            )
        return GeMMethod(encoder, conf, **kwargs)
    raise MRNetVLADError(
        f"method {name!r}: unknown, expected one of {available_methods()} "
        f"(not available here: {sorted(UNAVAILABLE_METHODS)})"
    )


__all__ = ["BaselineMethod", "UNAVAILABLE_METHODS", "available_methods", "get_method"]
