"""The interface every training-free baseline implements, and the helpers they share.

A baseline turns images into one fixed-size descriptor per image and scores queries against a
database. The evaluation pipeline uses every method the same way::

    method = get_method("densevlad")          # or get_method("gem", encoder=...)
    db = method.fit_describe(database_images) # fit (vocabulary / PCA, database only), then
                                              # describe: float32 [Ndb, method.dim]
    q = method.describe(query_images)         # float32 [Nq, method.dim]
    for start, scores in method.iter_similarity(q, db, chunk_size=256):
        ...                                   # scores: float32 [chunk, Ndb], higher = better

Images are ``uint8`` ``H x W x 3`` RGB arrays, already resized by the caller (a method that
works at a fixed size of its own, like HOG at 512 x 512, resizes again internally and says so in
its config).

**Matching.** Methods whose descriptors are compared by inner product (cosine, as descriptors
are L2-normalised) have ``uses_inner_product = True``: the pipeline may then put the database
into a faiss ``IndexFlatIP`` and search it directly. Methods that match otherwise (CoHOG's
region-to-region matching) set it to ``False`` and override :meth:`BaselineMethod.similarity`;
the pipeline must then rank with :meth:`BaselineMethod.iter_similarity` (or
:meth:`BaselineMethod.rank`), which calls ``similarity`` on query chunks so that the score matrix
is never held whole. Calling ``similarity`` is correct for every method, so a pipeline that
always uses it needs no special case.

**Recording.** :meth:`BaselineMethod.info` gives the method's name, its full configuration, the
descriptor dimension, what ``fit`` learnt (``fit_info``) and a human-readable ``note``: the
pipeline stores it with results and uses it in descriptor-cache keys.
"""

from __future__ import annotations

import abc
import dataclasses
import functools
from collections.abc import Iterator, Sequence
from typing import Any, ClassVar

import numpy as np

from mrnetvlad.config import from_dict
from mrnetvlad.errors import MRNetVLADError


def build_config(config_class: type, conf: Any, method: str) -> Any:
    """Return an instance of ``config_class`` from ``None``, a dict of overrides or an instance.

    Unknown keys raise :class:`MRNetVLADError` naming the field and the fields expected; the
    instance's own ``validate()`` (if any) then checks the values.
    """
    if conf is None:
        cfg = config_class()
    elif isinstance(conf, config_class):
        cfg = dataclasses.replace(conf)
    elif isinstance(conf, dict):
        names = {f.name for f in dataclasses.fields(config_class)}
        unknown = sorted(set(conf) - names)
        if unknown:
            raise MRNetVLADError(
                f"{method} config: unknown field {unknown[0]!r}, expected one of {sorted(names)}"
            )
        cfg = from_dict(config_class, conf, prefix=f"{method} config: ")  # typed: {"whiten": "no"} was true
    else:
        raise MRNetVLADError(
            f"{method} config: expected a dict or {config_class.__name__}, got {type(conf).__name__}"
        )
    validate = getattr(cfg, "validate", None)
    if validate is not None:
        validate()
    return cfg


def check_images(images: Sequence[np.ndarray], method: str) -> list[np.ndarray]:
    """Check that ``images`` is a list of ``uint8`` ``H x W x 3`` arrays; return it as a list."""
    if isinstance(images, np.ndarray) and images.ndim == 4:
        images = list(images)
    out = []
    for i, img in enumerate(images):
        if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3:
            shape = getattr(img, "shape", type(img).__name__)
            raise MRNetVLADError(f"{method}: image {i} has shape {shape}, expected H x W x 3 RGB")
        if img.dtype != np.uint8:
            raise MRNetVLADError(f"{method}: image {i} has dtype {img.dtype}, expected uint8 RGB")
        out.append(img)
    return out


def to_gray(img: np.ndarray) -> np.ndarray:
    """ITU-R 601 luma of a ``uint8`` RGB image, as ``uint8`` (what OpenCV's RGB2GRAY gives)."""
    import cv2

    return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)


def l2_normalize(x: np.ndarray, axis: int = -1, eps: float = 1e-12) -> np.ndarray:
    """``x`` divided by its L2 norm along ``axis`` (all-zero vectors stay zero), as float32."""
    x = np.asarray(x, dtype=np.float32)
    norm = np.linalg.norm(x, axis=axis, keepdims=True)
    return x / np.maximum(norm, eps)


def check_descriptors(desc: Any, num_images: int, dim: int, method: str, unit_rows: bool = False) -> np.ndarray:
    """Check that a describe returned float32 ``[num_images, dim]`` finite descriptors, and with
    ``unit_rows`` (a method searched by inner product) rows of L2 norm 1 or 0 (an image with
    nothing to describe): a longer row outranked better matches by its length alone."""
    if not isinstance(desc, np.ndarray):
        raise MRNetVLADError(f"{method}: describe returned {type(desc).__name__}, expected a numpy array")
    if desc.dtype != np.float32:
        raise MRNetVLADError(f"{method}: describe returned dtype {desc.dtype}, expected float32")
    if desc.shape != (num_images, dim):
        raise MRNetVLADError(
            f"{method}: describe returned shape {desc.shape}, expected ({num_images}, {dim}) (images, dim)"
        )
    if not np.isfinite(desc).all():
        raise MRNetVLADError(f"{method}: describe returned NaN or inf values")
    if unit_rows and len(desc):
        norms = np.linalg.norm(desc.astype(np.float64), axis=1)
        bad = np.flatnonzero((np.abs(norms - 1.0) > 1e-3) & (norms > 1e-6))
        if len(bad):
            raise MRNetVLADError(f"{method}: describe returned row {bad[0]} of L2 norm {norms[bad[0]]:.6g}, expected "
                                 "L2-normalised rows (norm 1; it is searched by inner product)")
    return desc


def _checked(describe):
    @functools.wraps(describe)
    def wrapper(self: BaselineMethod, images: Sequence[np.ndarray]) -> np.ndarray:
        out = describe(self, images)
        return check_descriptors(out, len(images), self.dim, self.name or type(self).__name__, self.uses_inner_product)

    wrapper._checks_output = True
    return wrapper


class BaselineMethod(abc.ABC):
    """A descriptor method the pipeline can evaluate next to MR-NetVLAD.

    Subclasses set ``name``, ``config_class`` (a dataclass whose defaults are the method's
    settings) and implement :meth:`describe` and :attr:`dim`; methods that learn something
    from the database (a vocabulary, a PCA) implement :meth:`fit`. What a subclass's
    ``describe`` / ``fit_describe`` returns is checked (:func:`check_descriptors`): float32
    ``[len(images), dim]``, finite, and for a method searched by inner product rows of L2 norm 1
    (or 0); anything else raises :class:`MRNetVLADError` naming the method.

    Attributes:
        name: registry name (``"hog"``, ``"cohog"``, ...).
        config_class: the method's configuration dataclass.
        default_conf: the defaults of ``config_class`` as a plain dict.
        uses_inner_product: whether ``similarity`` is the inner product of descriptors.
        needs_fit: whether :meth:`fit` must be called before :meth:`describe`.
        conf: this instance's configuration (a ``config_class`` instance).
        note: one line for the output (caveats, what differs from the paper).
        fit_info: what :meth:`fit` learnt and any setting it had to change (recorded).
    """

    name: ClassVar[str] = ""
    config_class: ClassVar[type]
    default_conf: ClassVar[dict[str, Any]] = {}
    uses_inner_product: ClassVar[bool] = True
    needs_fit: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "config_class" in cls.__dict__:
            cls.default_conf = dataclasses.asdict(cls.config_class())
        # Every describe a subclass writes is checked on the way out, so a new method that
        # returns the wrong shape, dtype or NaNs fails here, naming itself, not in the search.
        for attr in ("describe", "fit_describe"):
            fn = cls.__dict__.get(attr)
            if fn is not None and not getattr(fn, "_checks_output", False):
                setattr(cls, attr, _checked(fn))

    def __init__(self, conf: Any = None) -> None:
        self.conf = build_config(self.config_class, conf, self.name)
        self.note: str = ""
        self.fit_info: dict[str, Any] = {}

    # -- learning and describing -------------------------------------------------------------

    @property
    def is_fitted(self) -> bool:
        """True once :meth:`fit` has run (always True for methods that learn nothing)."""
        return not self.needs_fit or bool(self.fit_info)

    def fit(self, database_images: Sequence[np.ndarray]) -> None:
        """Learn what the method needs from the *database* images only; no-op by default."""
        return None

    @abc.abstractmethod
    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """Descriptors of ``images``: float32 ``[N, dim]``, each row L2-normalised."""

    def fit_describe(self, database_images: Sequence[np.ndarray]) -> np.ndarray:
        """:meth:`fit` on the database, then its descriptors; methods may share the work.

        The pipeline should call this for the database (DenseVLAD then extracts its dense
        SIFT once instead of twice).
        """
        self.fit(database_images)
        return self.describe(database_images)

    @property
    @abc.abstractmethod
    def dim(self) -> int:
        """Descriptor length (may depend on what :meth:`fit` learnt)."""

    def known_dim(self) -> int | None:
        """:attr:`dim`, or None while it waits for :meth:`fit` (DenseVLAD's PCA)."""
        try:
            return self.dim
        except MRNetVLADError:
            return None

    def _require_fitted(self) -> None:
        if not self.is_fitted:
            raise MRNetVLADError(f"{self.name}: call fit(database_images) before describe()")

    def _empty(self) -> np.ndarray:
        return np.zeros((0, self.dim), dtype=np.float32)

    # -- matching ----------------------------------------------------------------------------

    def similarity(self, query_desc: np.ndarray, db_desc: np.ndarray) -> np.ndarray:
        """Scores of each query against each database image: float32 ``[Nq, Ndb]``.

        Higher is better. The default is the inner product (cosine similarity of the
        L2-normalised descriptors). Do not call it with all queries of a large set at once; use
        :meth:`iter_similarity`, which feeds it query chunks.
        """
        q = np.asarray(query_desc, dtype=np.float32)
        d = np.asarray(db_desc, dtype=np.float32)
        return q @ d.T

    def iter_similarity(
        self, query_desc: np.ndarray, db_desc: np.ndarray, chunk_size: int = 256
    ) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(start, scores)`` for query chunks; ``scores`` is float32 ``[chunk, Ndb]``."""
        if chunk_size < 1:
            raise MRNetVLADError(f"chunk_size: expected a positive integer, got {chunk_size}")
        for start in range(0, len(query_desc), chunk_size):
            scores = np.asarray(self.similarity(query_desc[start : start + chunk_size], db_desc), dtype=np.float32)
            want = (min(chunk_size, len(query_desc) - start), len(db_desc))
            if scores.shape != want:  # a column short was an IndexError in rank, naming no method
                raise MRNetVLADError(f"{self.name}: similarity returned shape {scores.shape}, expected {want} "
                                     "(queries, database)")
            if not np.isfinite(scores).all():  # NaN sorted anywhere: R@5 73.3 against 80.0, without a word
                raise MRNetVLADError(f"{self.name}: similarity returned NaN or inf values")
            yield start, scores

    def rank(
        self, query_desc: np.ndarray, db_desc: np.ndarray, k: int, chunk_size: int = 256
    ) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` best database indices per query (best first) and their scores.

        Returns ``(indices int64 [Nq, k'], scores float32 [Nq, k'])`` with ``k' = min(k, Ndb)``.
        """
        n_db = len(db_desc)
        k = max(0, min(int(k), n_db))
        idx = np.zeros((len(query_desc), k), dtype=np.int64)
        val = np.zeros((len(query_desc), k), dtype=np.float32)
        if k == 0:
            return idx, val
        for start, scores in self.iter_similarity(query_desc, db_desc, chunk_size):
            top = np.argpartition(-scores, k - 1, axis=1)[:, :k] if k < n_db else np.tile(
                np.arange(n_db), (len(scores), 1)
            )
            top_val = np.take_along_axis(scores, top, axis=1)
            order = np.argsort(-top_val, axis=1, kind="stable")
            idx[start : start + len(scores)] = np.take_along_axis(top, order, axis=1)
            val[start : start + len(scores)] = np.take_along_axis(top_val, order, axis=1)
        return idx, val

    # -- recording ---------------------------------------------------------------------------

    def info(self) -> dict[str, Any]:
        """Name, configuration, dimension, fit record and note, for results and cache keys."""
        return {
            "method": self.name,
            "conf": dataclasses.asdict(self.conf),
            "dim": self.known_dim(),
            "uses_inner_product": self.uses_inner_product,
            "fit_info": dict(self.fit_info),
            "note": self.note,
        }

    def __repr__(self) -> str:
        return f"{type(self).__name__}({dataclasses.asdict(self.conf)})"
