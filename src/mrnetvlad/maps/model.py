"""The map's own model: loaded from ``MAP/model.pth`` and checked against the manifest."""

from __future__ import annotations

from pathlib import Path

import mrnetvlad.maps.store as store
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.factory import load_checkpoint
from mrnetvlad.models.fingerprint import model_fingerprint


def load_map_model(root: Path, manifest: dict, device: str = "cpu"):
    """The map's own model, checked against the manifest's fingerprint."""
    path = Path(root) / store.MODEL
    if not path.is_file():
        raise MRNetVLADError(f"map {root}: its model {store.MODEL} is missing")
    model = load_checkpoint(path).to(device).eval()
    have = model_fingerprint(model, manifest["variant"])
    if have != manifest["model_fingerprint"]:
        raise MRNetVLADError(
            f"map {root}: its model {store.MODEL} has fingerprint {have}, but the manifest says "
            f"{manifest['model_fingerprint']} (wrong fingerprint: the model file was replaced)"
        )
    return model
