"""The one way image files become descriptors: :func:`describe_paths`.

Extraction, evaluation, the demo, the comparison table, PCA fitting, training's feature-cache
refresh and the figures all call it. It decodes and batches the files (``data.images``), runs
the model's one batched describe (every variant from one encoder pass per image) and gathers
the rows. Images whose feature maps already exist, kept from vocabulary fitting or held by a
frozen-prefix cache, come in through ``encoded`` and are aggregated without the encoder.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from tqdm import tqdm

from mrnetvlad.data.images import check_batch_size, iter_batches, should_prefetch
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.model import MRNetVLAD


class EncodedLevels(Protocol):
    """Feature maps that exist already, by image index (row of the ``paths`` described)."""

    def __contains__(self, index: object) -> bool: ...

    def levels(self, indices: Sequence[int], multires: bool) -> list[torch.Tensor]:
        """The kept feature maps of ``indices`` batched per pyramid level, on the model's device
        (``multires`` False: the base level only, as BR and BR+SPC aggregate)."""
        """The batch's maps: every pyramid level (``multires``) or the base level alone."""
        ...


class KeptLevels:
    """Per-image maps kept from vocabulary fitting: ``{index: [level maps (1, D, h, w)]}``;
    ``paths``: the images they are of, in index order (checked by :func:`describe_paths`)."""

    def __init__(self, maps: dict[int, list[torch.Tensor]], model: MRNetVLAD,
                 paths: Sequence[str | Path] | None = None) -> None:
        self.maps = maps
        self.model = model
        self.paths = None if paths is None else [Path(p) for p in paths]

    def __contains__(self, index: object) -> bool:
        return index in self.maps

    def subset(self, indices: Sequence[int]) -> KeptLevels:
        """The maps of ``indices``, renumbered 0.. in that order (for describing a batch)."""
        return KeptLevels({j: self.maps[i] for j, i in enumerate(indices) if i in self.maps}, self.model,
                          None if self.paths is None else [self.paths[i] for i in indices])

    def levels(self, indices: Sequence[int], multires: bool) -> list[torch.Tensor]:
        num = len(self.maps[indices[0]])
        out = [torch.cat([self.maps[i][lv] for i in indices]).float().to(self.model.device) for lv in range(num)]
        if not multires:
            base = self.model.base_level_index()
            return [out[base]] if base >= 0 else []
        return out


@torch.inference_mode()
def describe_paths(
    model: MRNetVLAD,
    paths: Sequence[str | Path],
    variants: Sequence[str] = ("BR",),
    batch_size: int = 8,
    encoded: EncodedLevels | None = None,
    whiten: bool = True,
    dtype: type = np.float32,
    progress: bool = True,
    desc: str = "describe",
) -> dict[str, np.ndarray]:
    """Descriptors of image files for several variants: ``{variant: (N, dim) array}``.

    Rows follow ``paths``. Images are resized to ``model.config.resize`` (without a resize, a
    batch holds images of one size). ``whiten=False`` leaves out a fitted PCA (the raw
    descriptor training mines on); ``dtype`` is the returned arrays' type.
    """
    if isinstance(paths, (str, Path)):  # one file's name was described character by character
        raise MRNetVLADError(f"paths: expected a list of image files, got one {type(paths).__name__} {str(paths)!r}")
    if isinstance(variants, str):  # "BR" was the variants "B" and "R"
        raise MRNetVLADError(f"variants: expected a list such as [{variants!r}], got the string {variants!r}")
    if not np.issubdtype(np.dtype(dtype), np.floating):  # an integer array held zeros
        raise MRNetVLADError(f"dtype: expected a floating type (float32, float16), got {np.dtype(dtype)}")
    if not isinstance(paths, Iterable):  # None: "'NoneType' object is not iterable"
        raise MRNetVLADError(f"paths: expected a list of image files, got {type(paths).__name__}")
    paths = list(paths)
    odd = next((i for i, p in enumerate(paths) if not isinstance(p, str | os.PathLike)), None)
    if odd is not None:  # a PIL image or an array: "expected str, bytes or os.PathLike object", naming nothing
        raise MRNetVLADError(f"paths[{odd}]: expected an image file's path, got {type(paths[odd]).__name__} "
                             "(images in memory: model(x) takes a (B, 3, H, W) tensor in [0, 1])")
    paths = [Path(p) for p in paths]
    kept_for = getattr(encoded, "paths", None)
    if kept_for is not None and kept_for != paths:  # the maps were matched by row: another list got them
        raise MRNetVLADError(f"encoded: the feature maps given are of {len(kept_for)} other images (first "
                             f"{kept_for[0] if kept_for else 'none'}); describe the paths they were kept for")
    check_batch_size(batch_size)
    model.check_vocabulary()  # before the first batch, also where every image was encoded already
    was_training = model.training
    model.eval()
    try:
        out = {v: np.zeros((len(paths), model.descriptor_dim(v, whiten)), dtype=dtype)
               for v in variants}
        have = [i for i in range(len(paths)) if encoded is not None and i in encoded]
        have_set = set(have)
        todo = [i for i in range(len(paths)) if i not in have_set]
        bar = tqdm(total=len(paths), desc=desc, unit="img", disable=not progress or None, leave=False)
        multires = "BR+MLR" in variants
        for s in range(0, len(have), batch_size):
            idx = have[s : s + batch_size]
            levels = encoded.levels(idx, multires)
            base = None
            if not levels or (multires and model.base_level_index() < 0 and any(v != "BR+MLR" for v in variants)):
                base = _encode_base(model, [paths[i] for i in idx])  # a pyramid without l=1
            _store(out, idx, model.aggregate_variants(levels or [base], variants, multires, base, whiten))
            bar.update(len(idx))
        todo_paths = [paths[i] for i in todo]
        for sub, batch in iter_batches(todo_paths, model.config.resize, batch_size, prefetch=should_prefetch(model.device)):
            idx = [todo[j] for j in sub]
            _store(out, idx, model.describe_batch(batch, variants, source=f"image {paths[idx[0]]}", whiten=whiten))
            bar.update(len(idx))
        bar.close()
        return out
    finally:
        model.train(was_training)


def _encode_base(model: MRNetVLAD, paths: Sequence[Path]) -> torch.Tensor:
    batch = torch.cat([b for _, b in iter_batches(paths, model.config.resize, len(paths), prefetch=False)])
    return model.encode_levels(batch, multires=False, source=f"image {paths[0]}")[0]


def _store(out: dict[str, np.ndarray], idx: Sequence[int], descs: dict[str, torch.Tensor]) -> None:
    for v, t in descs.items():
        out[v][idx] = t.float().cpu().numpy()
