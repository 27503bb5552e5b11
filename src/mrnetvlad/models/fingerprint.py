"""A model's identity: one short hash of everything that decides its descriptors.

Two descriptor sets may be compared only when they come from the same weights, vocabulary,
PCA, pyramid, preprocessing, input size and variant. The fingerprint hashes exactly those (the
tensors' bytes, not file names), so a vocabulary rebuilt on other images, another checkpoint or
another ``--resize`` gives another fingerprint, and copying a model file elsewhere does not.
Files that hold descriptors (h5 attributes, vocabulary caches, checkpoints, results, maps)
record it; whatever combines two of them refuses a mismatch (:func:`check_same_model`).
Numeric precision (fp32 / bf16) is not part of it: it changes the last bits, not the model.
"""

from __future__ import annotations

import hashlib
import json
import weakref
from pathlib import Path

import torch

from mrnetvlad.config import check_variant
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import file_cache
from mrnetvlad.models.backbones.base import is_shipped

#: The configuration fields that change descriptors (``weights`` names are left out: the
#: tensors themselves are hashed).
DESCRIPTOR_FIELDS = ("backbone", "num_clusters", "scales", "resize", "preprocessing", "vlad_bias",
                     "scale_clusters", "spc_regions")
#: Names the cached tensor digests (:mod:`mrnetvlad.io.file_cache`): bump it when
#: :func:`_tensor_digest` changes what it hashes, so that older digests are not used.
DIGEST_VERSION = 1


def _tensor_digest(state: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for key in sorted(state):
        t = state[key]
        if not torch.is_tensor(t):
            continue
        h.update(key.encode())
        h.update(str(tuple(t.shape)).encode())
        # the float32 values in C order (torch's copy into that order is multi-threaded and the
        # hash reads the array's buffer directly; the same bytes as the array's ``tobytes()``)
        h.update(t.detach().cpu().float().contiguous().numpy())
    return h.hexdigest()


def _state_snapshot(model, keys) -> tuple | None:
    """The parameter and buffer objects named ``keys`` (weakly), where their data lives and how
    often each was changed in place; None when some keep no version counter (tensors made under
    ``torch.inference_mode``) or a key names no such object."""
    objects = dict(model.named_parameters())
    objects.update(model.named_buffers())
    try:
        return tuple((k, weakref.ref(objects[k]), objects[k].data_ptr(), objects[k]._version) for k in keys)
    except (KeyError, RuntimeError, TypeError):
        return None


def _same_snapshot(a: tuple, b: tuple) -> bool:
    # weak references compare equal when both are alive and refer to the same object
    return len(a) == len(b) and all(x[0] == y[0] and x[1]() is not None and x[1]() is y[1]() and x[2:] == y[2:]
                                    for x, y in zip(a, b))


def note_file_source(model, path: str | Path, identity: str) -> None:
    """Record that ``model``'s tensors are, now, exactly those read from the file ``path``, whose
    identity (:func:`mrnetvlad.io.file_cache.file_identity`) was ``identity`` before and after
    the read. While no tensor is replaced or changed in place, the hash of them is then taken
    from, or kept in, the digest cache, so the next process loading that file does not hash it."""
    snapshot = _state_snapshot(model, sorted(k for k, v in model.state_dict().items() if torch.is_tensor(v)))
    if snapshot is not None:
        model.__dict__["_fingerprint_source"] = (Path(path), identity, snapshot)


def _digest(model, state: dict[str, torch.Tensor]) -> str:
    """:func:`_tensor_digest` of ``state``, through the digest cache when the model's tensors are
    still those of the file it was loaded from."""
    source = model.__dict__.get("_fingerprint_source")
    now = None if source is None else _state_snapshot(model, [entry[0] for entry in source[2]])
    unchanged = now is not None and _same_snapshot(source[2], now)
    layout = json.dumps([[k, list(state[k].shape)] for k in sorted(state) if torch.is_tensor(state[k])])
    name = f"tensor-digest/v{DIGEST_VERSION}/{hashlib.sha256(layout.encode()).hexdigest()[:16]}"
    if unchanged:
        known = file_cache.lookup(source[0], source[1], name)
        if known is not None:
            return known
    digest = _tensor_digest(state)
    if unchanged:
        file_cache.store(source[0], source[1], name, digest)
    return digest


def model_fingerprint(model, variant: str | None = None) -> str:
    """A 16-hex-digit hash of ``model``'s descriptor-deciding state (and of ``variant``).

    With ``variant`` the PCA of that variant is included (and only it); without, every part.
    The result is remembered on the model until a tensor of it is replaced or changed in place
    (hashing VGG-16 takes 0.05-0.1 s; ``extract`` and the int8 graph check both ask); for a model
    loaded from a checkpoint whose tensors are unchanged, across processes too (:func:`note_file_source`).
    """
    from dataclasses import asdict

    conf = asdict(model.config)
    settings = {k: conf.get(k) for k in DESCRIPTOR_FIELDS}
    # scales are hashed as spelled ('1,2,3' is not '1-3'): one spelling for both would change the
    # fingerprint of every map and checkpoint recorded with the other
    encoder = getattr(model, "encoder", None)
    if encoder is not None and not is_shipped(type(encoder)):
        # a backbone of one's own: its layers too (two classes of one name, ReLU and Tanh, had one fingerprint)
        settings["backbone_layers"] = hashlib.sha256(repr(encoder).encode()).hexdigest()[:16]
    full = model.state_dict()
    state = {k: v for k, v in full.items() if not k.startswith("whitening.")}
    if variant is not None:
        check_variant(variant)
        settings["variant"] = variant
        key = f"whitening.{variant.replace('+', '_')}."
        state.update({k: v for k, v in full.items() if k.startswith(key)})
    else:
        state.update({k: v for k, v in full.items() if k.startswith("whitening.")})
    text = json.dumps(settings, sort_keys=True, default=str)
    snapshot = _state_snapshot(model, sorted(k for k, v in state.items() if torch.is_tensor(v)))
    memo = model.__dict__.setdefault("_fingerprint_memo", {})
    known = memo.get((text, variant))
    if snapshot is not None and known is not None and _same_snapshot(known[0], snapshot):
        return known[1]
    h = hashlib.sha256(text.encode())
    h.update(_digest(model, state).encode())
    fingerprint = h.hexdigest()[:16]
    if snapshot is not None:
        memo[(text, variant)] = (snapshot, fingerprint)
    return fingerprint


def check_same_model(a: str | None, b: str | None, what_a: str, what_b: str) -> None:
    """Refuse to combine descriptors of two different models (or one of unknown origin)."""
    if a is None or b is None:
        missing = what_a if a is None else what_b
        raise MRNetVLADError(f"{missing}: carries no model fingerprint (made by an older mrnetvlad); describe it again")
    if a != b:
        raise MRNetVLADError(
            f"{what_a} and {what_b}: made by different models (fingerprints {a} and {b}); describe both with the same "
            "model (e.g. extract the second with --checkpoint or --vocabulary of the first)"
        )
