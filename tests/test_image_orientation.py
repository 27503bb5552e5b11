"""Images are described upright: an EXIF orientation (phone photos) is applied when decoding."""

from __future__ import annotations

import numpy as np
from PIL import Image

from mrnetvlad.data.images import ORIENTATION, load_image


def test_an_exif_orientation_is_applied_and_its_absence_changes_nothing(tmp_path):
    rng = np.random.default_rng(0)
    upright = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)  # H x W, not square
    Image.fromarray(upright).save(tmp_path / "plain.png")
    exif = Image.Exif()
    exif[ORIENTATION] = 6  # "turn 90 degrees clockwise to view": the pixels are stored turned back
    Image.fromarray(np.rot90(upright, k=1)).save(tmp_path / "turned.png", exif=exif)
    with Image.open(tmp_path / "turned.png") as im:
        assert im.size == (20, 30)  # stored 20 wide, 30 high
    assert np.array_equal(np.asarray(load_image(tmp_path / "turned.png")), upright)
    assert np.array_equal(np.asarray(load_image(tmp_path / "plain.png")), upright)
