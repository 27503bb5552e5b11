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

import numpy as np
import torch

from mrnetvlad.config import check_variant
from mrnetvlad.errors import MRNetVLADError

#: The configuration fields that change descriptors (``weights`` names are left out: the
#: tensors themselves are hashed).
DESCRIPTOR_FIELDS = ("backbone", "num_clusters", "scales", "resize", "preprocessing", "vlad_bias",
                     "scale_clusters", "spc_regions")


def _tensor_digest(state: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for key in sorted(state):
        t = state[key]
        if not torch.is_tensor(t):
            continue
        h.update(key.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(np.ascontiguousarray(t.detach().cpu().float().numpy()).tobytes())
    return h.hexdigest()


def model_fingerprint(model, variant: str | None = None) -> str:
    """A 16-hex-digit hash of ``model``'s descriptor-deciding state (and of ``variant``).

    With ``variant`` the PCA of that variant is included (and only it); without, every part.
    """
    from dataclasses import asdict

    conf = asdict(model.config)
    settings = {k: conf.get(k) for k in DESCRIPTOR_FIELDS}
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("whitening.")}
    if variant is not None:
        check_variant(variant)
        settings["variant"] = variant
        key = f"whitening.{variant.replace('+', '_')}."
        state.update({k: v for k, v in model.state_dict().items() if k.startswith(key)})
    else:
        state.update({k: v for k, v in model.state_dict().items() if k.startswith("whitening.")})
    h = hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode())
    h.update(_tensor_digest(state).encode())
    return h.hexdigest()[:16]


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
