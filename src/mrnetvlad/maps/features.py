"""Descriptors that were already extracted (h5 feature files) entering a map.

Such a file is accepted only when it was made by the map's own model: its
``mrnetvlad_fingerprint`` attribute (written by ``extract``) is compared with the map's (one
line when they differ), and from the images now in its folder (their sizes when described).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io.feature_parts import resized_since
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
    check_images_unchanged(path, names)
    return names, read_descriptors(path, names)


def check_images_unchanged(path: Path, names: list[str]) -> None:
    """Refuse a feature file whose images changed size since it was made, as ``evaluate
    --features`` does (a map took a replaced image's old descriptor under its name, and the new
    image then matched another place). Images no longer in their folder cannot be compared:
    they are taken as described."""
    config = read_config(path) or {}
    folder, prefix = config.get("folder"), config.get("prefix", "")
    if not folder or not Path(folder).is_dir():
        return
    changed = resized_since(path, ((n, Path(folder) / n.removeprefix(prefix)) for n in names),
                            lambda image: image.stat().st_size if image.is_file() else None)
    if changed:
        name, image, then, now = changed[0]
        raise MRNetVLADError(f"feature file {path}: {name} was described from {image} when it held {then} "
                             f"bytes; it holds {now} now: extract it again")
