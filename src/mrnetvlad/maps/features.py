"""Descriptors that were already extracted (h5 feature files) entering a map.

Such a file is accepted only when it was made by the map's own model: its
``mrnetvlad_fingerprint`` attribute (written by ``extract``) is compared with the map's (one
line when they differ).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mrnetvlad.io.features import (
    list_names,
    precision_of,
    read_config,
    read_descriptors,
    read_fingerprint,
)
from mrnetvlad.maps.map import Map
from mrnetvlad.models.fingerprint import check_same_model
from mrnetvlad.models.precision import say_mixed_precision


def read_feature_file(path: str | Path, m: Map) -> tuple[list[str], np.ndarray]:
    """Names and descriptors of an h5 feature file made by ``m``'s model (refused otherwise; made
    in another precision than the map's: allowed and said, as for images)."""
    path = Path(path)
    check_same_model(read_fingerprint(path), m.fingerprint, f"feature file {path}", f"map {m.root}")
    say_mixed_precision(f"feature file {path}:", precision_of(read_config(path)), f"map {m.root}",
                        m.manifest.get("precision", "fp32"))
    names = list_names(path)
    return names, read_descriptors(path, names)
