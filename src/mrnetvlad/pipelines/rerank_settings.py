"""The settings of ``evaluate --rerank patches[:KEY=VALUE,...]`` and their parser.

The string is ``patches`` then, after a colon, ``KEY=VALUE`` pairs separated by commas; a list
value continues over the commas that follow it (``patches:sizes=2,5,8,levels=1,2,k=20``). Every
value is checked before anything is described (one error line each).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.patches import PatchSpec
from mrnetvlad.retrieval.rerank import GEOMETRIC_MODELS, MATMUL_DTYPES, SCORINGS, MatchSettings

METHODS = ("patches",)


@dataclass
class RerankSettings:
    """The ``--rerank patches:`` keys (defaults: Patch-NetVLAD's ``performance.ini`` where it
    has one, except the PCA dimension, kept small for CPU matching)."""

    k: int = 100  # candidates of the global ranking re-ranked per query
    sizes: list[int] = field(default_factory=lambda: [2, 5, 8])
    strides: list[int] = field(default_factory=lambda: [1])  # one for all sizes, or one per size
    levels: list[int] = field(default_factory=lambda: [1])  # pyramid subsampling factors; 1: base
    dim: int = 128  # PCA dimension of the patch descriptors
    whiten: bool = True  # PCA-whitening (Patch-NetVLAD's WPCA), else plain PCA
    pca_samples: int = 1024  # database patches the PCA is fitted on
    pca_images: int = 32  # database images they are drawn from (evenly spaced)
    scoring: str = "ransac"  # ransac | rapid
    model: str = "homography"  # ransac's geometric model: homography | affine
    threshold: float = 1.5  # ransac inlier distance in patch steps
    iterations: int = 256
    weights: list[float] = field(default_factory=list)  # per size (default: Patch-NetVLAD's 0.45,0.15,0.4 or 1)
    global_weight: float = 0.0  # weight of the global similarity in the fused score
    matmul_dtype: str = "bfloat16"  # patch similarity products: bfloat16 (AMX) or float32
    cache: str | None = None  # patch file (default: RESULTS.patches.h5 beside the results)

    def spec(self) -> PatchSpec:
        strides = self.strides * len(self.sizes) if len(self.strides) == 1 else self.strides
        return PatchSpec(tuple(self.sizes), tuple(strides), tuple(self.levels))

    def match(self, seed: int = 0) -> MatchSettings:
        weights = dict(zip(self.sizes, self.weights, strict=True)) if self.weights else {}
        return MatchSettings(self.scoring, self.model, self.threshold, self.iterations, weights, self.global_weight, seed,
                             matmul_dtype=self.matmul_dtype)

    def as_ran(self, k: int) -> dict:
        """The settings as recorded: ``k`` the candidates re-ranked, ``weights`` those applied
        per size (the default was recorded as ``[]``)."""
        match = self.match()
        return {**dataclasses.asdict(self), "k": int(k), "weights": [match.weight(s) for s in self.sizes]}

    def patch_config(self) -> dict:
        """What decides the stored patch descriptors (a patch file must match it)."""
        spec = self.spec()
        return {"sizes": list(spec.sizes), "strides": list(spec.strides), "levels": list(spec.levels),
                "dim": self.dim, "whiten": self.whiten, "pca_samples": self.pca_samples, "pca_images": self.pca_images}


MAX_ITERATIONS = 100_000  # RANSAC hypotheses per pair (256 by default)

_LISTS = {"sizes": int, "strides": int, "levels": int, "weights": float}
_SCALARS = {"k": int, "dim": int, "pca_samples": int, "pca_images": int, "threshold": float, "iterations": int,
            "global_weight": float, "scoring": str, "model": str, "cache": str, "whiten": bool, "matmul_dtype": str}


def _value(key: str, text: str, kind: type):
    if kind is bool:
        if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
            raise MRNetVLADError(f"--rerank {key}={text}: expected true or false")
        return text.lower() in ("true", "1", "yes")
    try:
        value = kind(text)
    except ValueError:
        raise MRNetVLADError(f"--rerank {key}={text}: expected {'an integer' if kind is int else 'a number'}") from None
    if kind is float and not math.isfinite(value):  # global_weight=nan re-ranked into the global order, -inf reversed it
        raise MRNetVLADError(f"--rerank {key}={text}: expected a finite number")
    return value


def _given(spec: str) -> dict[str, list[str]]:
    """The KEY=VALUE texts of a ``--rerank`` string, as typed (a list keeps its items)."""
    method, _, rest = spec.strip().partition(":")
    if method not in METHODS:
        raise MRNetVLADError(f"--rerank {spec!r}: unknown re-ranking {method!r}, expected {' or '.join(METHODS)}"
                             "[:KEY=VALUE,...]")
    values: dict[str, list[str]] = {}
    key = None
    for token in [t.strip() for t in rest.split(",")] if rest.strip() else []:
        if "=" in token:
            key, _, v = token.partition("=")
            key = key.strip()
            if key not in _LISTS and key not in _SCALARS:
                raise MRNetVLADError(f"--rerank {key}: unknown key, expected one of "
                                     f"{', '.join(f.name for f in dataclasses.fields(RerankSettings))}")
            if key in values:
                raise MRNetVLADError(f"--rerank {key}: given twice")
            values[key] = [v.strip()]
        elif key in _LISTS and token:
            values[key].append(token)
        else:
            raise MRNetVLADError(f"--rerank {spec!r}: expected KEY=VALUE pairs after 'patches:' (lists continue "
                                 f"over commas: sizes=2,5,8), got {token!r}")
    return values


def parse_rerank(spec: str, sizes_known: bool = True) -> RerankSettings:
    """``patches[:KEY=VALUE,...]`` -> settings, every value checked (one error line each);
    ``sizes_known`` False: the sizes are a map's, filled in later, so ``weights`` are counted then."""
    values = _given(spec)
    kw: dict = {}
    for key, items in values.items():
        if key in _LISTS:
            kw[key] = [_value(key, t, _LISTS[key]) for t in items if t]
        elif len(items) != 1:
            raise MRNetVLADError(f"--rerank {key}={','.join(items)}: expected one value")
        else:
            kw[key] = _value(key, items[0], _SCALARS[key])
    settings = RerankSettings(**kw)
    check_settings(settings, sizes_known or "sizes" in kw)
    return settings


def check_k_within(spec: str, kept: int) -> None:
    """Refuse a ``k`` asked for over the ``kept`` predictions per query ``evaluate`` keeps (it
    re-ranked those, silently); the default ``k`` is held to them and recorded so."""
    k = parse_rerank(spec).k
    if "k" in _given(spec) and k > kept:
        raise MRNetVLADError(f"--rerank k={k}: more candidates than the {kept} predictions kept per query (--top-k); "
                             f"raise --top-k or lower k")


def check_settings(s: RerankSettings, sizes_known: bool = True) -> None:
    """Refuse settings that cannot run (before anything is described); ``sizes_known`` False
    leaves the count of ``weights`` to be checked against sizes filled in later."""
    if s.k < 1:
        raise MRNetVLADError(f"--rerank k={s.k}: expected at least 1 candidate to re-rank")
    if len(s.strides) not in (1, len(s.sizes)):
        raise MRNetVLADError(f"--rerank strides={','.join(map(str, s.strides))}: expected one stride or one per size "
                             f"({len(s.sizes)})")
    s.spec()  # sizes, strides and levels
    if sizes_known and s.weights and len(s.weights) != len(s.sizes):
        raise MRNetVLADError(f"--rerank weights: expected one per size ({len(s.sizes)}), got {len(s.weights)}")
    if any(w < 0 for w in s.weights) or (s.weights and sum(s.weights) <= 0) or s.global_weight < 0:
        # a negative sum was taken as 1e-12: scores 1e12 times larger and reversed, global_weight without effect
        raise MRNetVLADError(f"--rerank weights={','.join(map(str, s.weights))}, global_weight={s.global_weight}: "
                             "expected weights >= 0 with a positive sum, and global_weight >= 0")
    if s.dim < 1 or s.pca_samples < 2 or s.pca_images < 1 or s.iterations < 1 or s.threshold <= 0:
        raise MRNetVLADError("--rerank: dim, pca_images, iterations and threshold must be positive, pca_samples >= 2")
    if s.dim >= s.pca_samples:  # found only after every image was described
        raise MRNetVLADError(f"--rerank dim={s.dim}: the PCA needs more than {s.dim} patch samples, pca_samples is "
                             f"{s.pca_samples}; raise pca_samples or lower dim")
    if s.iterations > MAX_ITERATIONS:  # 99999999999 asked for 2.9 TiB, a MemoryError (a 500 in the service)
        raise MRNetVLADError(f"--rerank iterations={s.iterations}: expected at most {MAX_ITERATIONS}")
    if s.scoring not in SCORINGS:
        raise MRNetVLADError(f"--rerank scoring={s.scoring}: expected one of {', '.join(SCORINGS)}")
    if s.model not in GEOMETRIC_MODELS:
        raise MRNetVLADError(f"--rerank model={s.model}: expected one of {', '.join(GEOMETRIC_MODELS)}")
    if s.matmul_dtype not in MATMUL_DTYPES:
        raise MRNetVLADError(f"--rerank matmul_dtype={s.matmul_dtype}: expected one of {', '.join(MATMUL_DTYPES)}")
