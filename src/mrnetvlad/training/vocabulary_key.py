"""What a cached k-means vocabulary was fitted on: the key stored in its ``.npz``.

A cache is reused only for the same key: the model settings that shape the features (scales,
resize, K, weights), the sampling settings, and the images: how many, the first one's resolved
path, and a digest of every image's name (relative to their common folder) and file size.
The first path was kept as typed (``i/0001.jpg``): the same folder given as ``$PWD/i``, through a
symlink or from another folder was "fitted on other images", and a resumed ``extract`` from there
was refused; and a folder whose images were replaced, same count and first name, reused a
vocabulary of other images. Keys of earlier releases (no digest, the path as typed) still match
where what they record agrees.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

from mrnetvlad.data.images import image_file_size
from mrnetvlad.io.names import relative_names

#: Key fields that say which images (named "images" in the error).
IMAGE_FIELDS = ("num_images", "first", "images")


def images_digest(paths: Sequence[Path]) -> str:
    """A digest of the images' names (relative to their common folder) and file sizes."""
    h = hashlib.sha256()
    for name, p in zip(relative_names(list(paths)), paths, strict=True):
        h.update(f"{name}\0{image_file_size(p)}\n".encode("utf-8", "surrogateescape"))
    return h.hexdigest()[:16]


def encoder_digest(model) -> str:
    """A digest of the encoder's weights (a random encoder's identity: ``cluster`` and ``extract``
    drew theirs from different seeds, and one's vocabulary was reused with the other's encoder).
    Up to 4096 evenly spaced values per tensor: two random draws differ in every value (0.12 s
    for all of VGG-16's, paid by every k-means of a random model, against ~1 ms)."""
    h = hashlib.sha256()
    for key, t in sorted(model.encoder.state_dict().items()):
        flat = t.detach().reshape(-1)
        h.update(f"{key}{tuple(t.shape)}".encode())
        h.update(flat[:: max(1, flat.numel() // 4096)].cpu().float().numpy().tobytes())
    return h.hexdigest()[:16]


def cache_key(model, paths: Sequence[Path], conf) -> str:
    """The key of a vocabulary of ``model`` fitted on ``paths`` with clustering settings ``conf``."""
    info = {
        "scales": model.config.scales,
        "resize": model.config.resize,
        "num_clusters": model.config.num_clusters,
        "weights": model.config.weights_resolved or model.config.weights,
        "num_images": len(paths),
        "first": str(Path(paths[0]).resolve()) if paths else "",
        "images": images_digest(paths),
        "conf": conf.key_fields(),
    }
    if getattr(model.config, "scale_clusters", None) is not None:  # absent: shared keys unchanged
        info["scale_clusters"] = list(model.config.scale_clusters)
    if str(info["weights"]).startswith("random"):  # "random (untrained)" names no one encoder: its weights do
        info["encoder"] = encoder_digest(model)
    return json.dumps(info, sort_keys=True, default=str)


def _fields(key: str) -> dict | None:
    """A key's fields, the clustering settings as ``cluster.NAME`` (``batch_size``, in the keys of
    earlier releases, left out: it never changed the vocabulary)."""
    try:
        data = json.loads(key)
    except ValueError:
        return None
    if not isinstance(data, dict):
        return None
    conf = data.pop("conf", None)
    if isinstance(conf, dict):
        data.update({f"cluster.{k}": v for k, v in conf.items() if k != "batch_size"})
    elif conf is not None:
        data["conf"] = conf
    return data


def same_key(stored: str, key: str) -> bool:
    """Whether a cache made with ``stored`` serves ``key`` (an earlier release's key: compared on
    what it records, its first path resolved here)."""
    if stored == key:
        return True
    a, b = _fields(stored), _fields(key)
    if a is None or b is None:
        return False
    if "images" not in a:
        b.pop("images", None)
    first_a, first_b = a.pop("first", ""), b.pop("first", "")
    return a == b and (first_a == first_b or (bool(first_a) and str(Path(first_a).resolve()) == first_b))


def differs_only_in_images(stored: str, key: str) -> bool:
    """Whether two keys agree on every setting and differ in the images (the folder changed)."""
    a, b = _fields(stored), _fields(key)
    if a is None or b is None or same_key(stored, key):
        return False
    return all(a.get(k) == b.get(k) for k in set(a) | set(b) if k not in IMAGE_FIELDS)


def key_difference(old: str, new: str) -> str:
    """Which settings two cache keys differ in (``images`` for the image set), for the error."""
    a, b = _fields(old), _fields(new)
    if a is None or b is None:
        return "images or settings"
    diff = sorted({"images" if k in IMAGE_FIELDS else k for k in set(a) | set(b) if a.get(k) != b.get(k)})
    return ", ".join(diff) or "images or settings"
