"""Descriptors that were already extracted (h5 feature files) entering a map.

Such a file is accepted only when it was made by the map's own model: its configuration
attribute carries the model fingerprint, compared with the map's (one line when they differ).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mrnetvlad.io.features import list_names, read_config, read_descriptors
from mrnetvlad.maps.map import Map
from mrnetvlad.models.fingerprint import check_same_model

#: The key of the model fingerprint in an h5 file's ``mrnetvlad_config`` attribute.
FINGERPRINT_KEY = "model_fingerprint"


def read_feature_file(path: str | Path, m: Map) -> tuple[list[str], np.ndarray]:
    """Names and descriptors of an h5 feature file made by ``m``'s model (refused otherwise)."""
    path = Path(path)
    config = read_config(path) or {}
    check_same_model(config.get(FINGERPRINT_KEY), m.fingerprint, f"feature file {path}", f"map {m.root}")
    names = list_names(path)
    return names, read_descriptors(path, names)
