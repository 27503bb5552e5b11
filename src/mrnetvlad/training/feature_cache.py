"""What training runs images through: the training descriptor, the mining feature cache, and
the optional frozen-prefix cache.

* :class:`TrainEncoder` makes the *training* descriptor of images: MR-NetVLAD over the union of
  every pyramid level (``model.encode_levels`` + ``model.pool``, exactly the BR+MLR variant of the
  model's pyramid; L=1 is vanilla NetVLAD), or with ``random_resize`` each image subsampled by
  a factor drawn per image and iteration (the paper's resize-augmentation baseline).
* :func:`refresh_descriptors` rebuilds the mining cache of every training image (float16,
  batched, progress bar) through :func:`~mrnetvlad.describe.describe_paths` (the prefix cache
  feeding it when there is one), shardable across DDP ranks.
* :class:`PrefixCache` (``cache_frozen_prefix: true``): when the backbone's prefix is frozen
  (VGG-16: conv1-conv4, ``trainable: conv5``), its output (``model.encode_levels(...,
  part="prefix")``: for VGG-16 after the 4th max-pool) of each pyramid level of each image never
  changes, so it is computed once, stored (float16 by default) and training runs only the
  backbone's suffix (conv5) + pooling. In float32 this is exactly the full forward (same
  operations in the same order); float16 storage rounds the cached maps.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from mrnetvlad.data.images import iter_batches, load_tensor
from mrnetvlad.describe import describe_paths
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import atomic_path
from mrnetvlad.io.file_cache import files_digest
from mrnetvlad.models.pyramid import PyramidSpec

log = logging.getLogger(__name__)

_DTYPES = {"float16": torch.float16, "float32": torch.float32, "bfloat16": torch.bfloat16}


def level_keys(model) -> list[str]:
    """Names of the model's pyramid levels (stride factor, or ``g<i>`` for Gaussian levels)."""
    spec = model.pyramid
    if spec.mode == "stride":
        return [str(f) for f in spec.factors]
    return [f"{spec}#{i}" for i in range(spec.num_levels)]


class PrefixCache:
    """Frozen backbone-prefix outputs of every pyramid level of a set of images.

    Args:
        paths: the images (all must be resized to one size, ``resize``).
        resize: (width, height) the model uses.
        dtype: storage dtype name (``float16``, ``float32``).

    The prefix is the backbone's ``features[:prefix_split]`` (VGG-16: up to pool4, so conv5
    trains).
    """

    def __init__(self, paths: Sequence[str | Path], resize: Sequence[int], dtype: str = "float16") -> None:
        if resize is None:
            raise MRNetVLADError("cache_frozen_prefix: needs a fixed resize (all images one size)")
        if dtype not in _DTYPES:
            raise MRNetVLADError(f"prefix_dtype: expected one of {sorted(_DTYPES)}, got {dtype!r}")
        self.paths = [str(Path(p)) for p in paths]
        self.row = {p: i for i, p in enumerate(self.paths)}
        self.resize = [int(resize[0]), int(resize[1])]
        self.dtype = dtype
        self.levels: dict[str, torch.Tensor] = {}

    def key(self, model) -> str:
        # the files themselves (size, modification time), not their names alone: images replaced in
        # place were read from an old cache (R@1 35.0 against 100.0 described again)
        digest = files_digest(self.paths)
        enc = hashlib.sha1()
        split = model.encoder.prefix_split
        for p in model.encoder.features[:split].parameters():
            enc.update(p.detach().cpu().float().numpy().tobytes()[:4096])
        return json.dumps({"paths": digest, "resize": self.resize, "split": split, "dtype": self.dtype,
                           "backbone": model.config.backbone, "weights": enc.hexdigest(),
                           "prep": str(model.config.preprocessing),
                           "precision": model.precision}, sort_keys=True)  # a bf16 run read fp32 maps

    def check_frozen(self, model) -> None:
        first = model.encoder.first_trainable_index()
        split = model.encoder.prefix_split
        if first is not None and first < split:
            position = {name: i for i, (name, _) in enumerate(model.encoder.features.named_children())}
            frozen_suffix = [k for k, v in model.encoder.trainable_groups.items()
                             if v and all(position[n] >= split for n in v)]
            hint = f"; use trainable: {frozen_suffix[0]}" if frozen_suffix else ""
            raise MRNetVLADError(
                f"cache_frozen_prefix: encoder layer {first} trains but is inside the cached prefix "
                f"(features[:{split}]){hint}"
            )

    def rows(self, paths: Sequence[str | Path]) -> list[int]:
        try:
            return [self.row[str(Path(p))] for p in paths]
        except KeyError as err:
            raise MRNetVLADError(f"prefix cache: image {err.args[0]} was not cached") from None

    @torch.inference_mode()
    def build(self, model, keys: Sequence[str] | None = None, batch_size: int = 8, progress: bool = True,
              file: str | Path | None = None) -> None:
        """Compute (or load from ``file`` when it matches) the prefix maps of the given levels."""
        self.check_frozen(model)
        wanted = list(keys or level_keys(model))
        key = self.key(model)
        if file is not None and Path(file).is_file():
            data = torch.load(str(file), map_location="cpu", weights_only=True)
            if data.get("key") == key and all(k in data["levels"] for k in wanted):
                self.levels = dict(data["levels"])
                log.info("prefix cache: reused %s", file)
                return
        all_keys = level_keys(model)
        todo = [i for i, k in enumerate(all_keys) if k in wanted]
        # a stride pyramid computes only the wanted levels; Gaussian levels build on each other
        spec = PyramidSpec("stride", tuple(model.pyramid.factors[i] for i in todo)) if model.pyramid.mode == "stride" else None
        picks = list(range(len(todo))) if spec is not None else todo
        store: dict[str, torch.Tensor] = {}
        bar = tqdm(total=len(self.paths), desc="prefix cache", unit="img", disable=not progress or None, leave=False)
        for idx, batch in iter_batches(self.paths, self.resize, batch_size):
            maps = model.encode_levels(batch, spec=spec, part="prefix", source=f"image {self.paths[idx[0]]}")
            if len(maps) < (len(todo) if spec is not None else len(all_keys)):
                raise MRNetVLADError(f"prefix cache: a pyramid level of {model.pyramid} is empty at {self.resize[0]}x{self.resize[1]}")
            for i, j in zip(todo, picks):
                out = maps[j].to(_DTYPES[self.dtype]).cpu()
                k = all_keys[i]
                if k not in store:
                    store[k] = torch.zeros((len(self.paths), *out.shape[1:]), dtype=out.dtype)
                store[k][idx] = out
            bar.update(len(idx))
        bar.close()
        self.levels.update(store)
        if file is not None:
            with atomic_path(file, ".pt") as tmp:
                torch.save({"key": key, "levels": self.levels}, tmp)

    def encode(self, model, rows: Sequence[int], keys: Sequence[str] | None = None) -> list[torch.Tensor]:
        """conv5_3 maps of the given levels of the given rows (grad through conv5 if enabled)."""
        keys = list(keys or level_keys(model))
        idx = torch.as_tensor(list(rows), dtype=torch.long)
        out = []
        for k in keys:
            if k not in self.levels:
                raise MRNetVLADError(f"prefix cache: level {k} was not cached")
            out.append(model.encoder.suffix(self.levels[k][idx].to(model.device).float()))
        return out

    def view(self, model, paths: Sequence[str | Path]) -> PrefixLevels:
        """These images' maps as :func:`~mrnetvlad.describe.describe_paths` takes them."""
        return PrefixLevels(self, model, self.rows(paths))

    def memory_bytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.levels.values())


class PrefixLevels:
    """A :class:`PrefixCache` seen as the ``encoded`` maps of :func:`describe_paths`: every
    image is cached; the backbone's suffix runs on the cached prefix maps."""

    def __init__(self, cache: PrefixCache, model, rows: Sequence[int]) -> None:
        self.cache, self.model, self.rows = cache, model, list(rows)

    def __contains__(self, index: object) -> bool:
        return isinstance(index, int) and 0 <= index < len(self.rows)

    def levels(self, indices: Sequence[int], multires: bool) -> list[torch.Tensor]:
        keys = level_keys(self.model) if multires else ["1"]
        if not multires and "1" not in self.cache.levels:
            return []
        return self.cache.encode(self.model, [self.rows[i] for i in indices], keys)


class TrainEncoder:
    """The training descriptor of images given by index into ``paths``.

    Args:
        model: the :class:`~mrnetvlad.models.model.MRNetVLAD` being trained.
        paths: every training image (queries first, then database, by convention).
        prefix: a built :class:`PrefixCache` (``cache_frozen_prefix``) or None (full forward).
        random_resize: factors for the resize-augmentation mode (one level per image), or None.
    """

    def __init__(self, model, paths: Sequence[str | Path], prefix: PrefixCache | None = None,
                 random_resize: Sequence[int] | None = None) -> None:
        self.model = model
        self.paths = [Path(p) for p in paths]
        self.prefix = prefix
        self.random_resize = list(random_resize) if random_resize else None
        if self.random_resize and getattr(model, "scale_specific", False):
            raise MRNetVLADError("random_resize: cannot be combined with a scale-specific vocabulary (model.scale_clusters)")
        self.prefix_rows = prefix.rows(self.paths) if prefix is not None else None

    def _images(self, indices: Sequence[int]) -> torch.Tensor:
        return torch.stack([load_tensor(self.paths[i], self.model.config.resize) for i in indices])

    def levels(self, indices: Sequence[int]) -> list[torch.Tensor]:
        """conv5_3 maps (B, D, h, w) of every pyramid level of the images (as trained)."""
        if self.prefix is not None:
            return self.prefix.encode(self.model, [self.prefix_rows[i] for i in indices])
        return self.model.encode_levels(self._images(indices), multires=True)

    def descriptors(self, indices: Sequence[int], generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, K*D) training descriptors (with grad where the model trains)."""
        if self.random_resize is None:
            return self.model.pool(self.levels(indices))
        factors = torch.tensor(self.random_resize)
        pick = factors[torch.randint(len(factors), (len(indices),), generator=generator)].tolist()
        if self.prefix is not None:
            raise MRNetVLADError("random_resize: not supported with cache_frozen_prefix")
        out = []
        for i, f in zip(indices, pick):
            spec = PyramidSpec("stride", (int(f),))
            out.append(self.model.pool(self.model.encode_levels(self._images([i]), spec=spec, source=f"image {self.paths[i]}")))
        return torch.cat(out)


@torch.inference_mode()
def refresh_descriptors(
    encoder: TrainEncoder,
    indices: Sequence[int] | None = None,
    batch_size: int = 8,
    progress: bool = True,
    rank: int = 0,
    world_size: int = 1,
    desc: str = "feature cache",
) -> np.ndarray:
    """Float16 (N, K*D) training descriptors of the images (all by default) for mining.

    With ``world_size > 1`` each rank computes the rows ``rank::world_size`` and the shards are
    all-gathered (every rank ends with the whole cache).
    """
    model = encoder.model
    indices = list(range(len(encoder.paths))) if indices is None else list(indices)
    mine = indices[rank::world_size]
    was = model.training
    model.eval()
    try:
        # The training descriptor without augmentation: BR+MLR of the model's pyramid (== BR for
        # L=1) before any PCA, through the one describe path (fed by the prefix cache if any).
        paths = [encoder.paths[i] for i in mine]
        encoded = encoder.prefix.view(model, paths) if encoder.prefix is not None else None
        part = describe_paths(model, paths, ("BR+MLR",), batch_size, encoded=encoded, whiten=False,
                              dtype=np.float16, progress=progress, desc=desc)["BR+MLR"]
    finally:
        model.train(was)
    if world_size == 1:
        return part
    import torch.distributed as dist

    shards: list = [None] * world_size
    dist.all_gather_object(shards, part)
    out = np.zeros((len(indices), model.pool.output_dim), dtype=np.float16)
    for r, shard in enumerate(shards):
        out[r::world_size] = shard
    return out
