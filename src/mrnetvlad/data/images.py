"""Image loading with clear errors, and batched iteration with decoding overlapped.

Every image becomes 8-bit RGB: greyscale, palette and RGBA/LA images are converted (alpha is
dropped), 16-bit and 32-bit integer greyscale are scaled from their full range, float images
from [0, 1]. A missing, empty, corrupt or non-image file raises MRNetVLADError naming it.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageOps, UnidentifiedImageError

from mrnetvlad.config import check_value_at_least
from mrnetvlad.errors import MRNetVLADError

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")

# Decompression bombs are refused by Pillow above this many pixels (an explicit, large limit).
Image.MAX_IMAGE_PIXELS = 20000 * 20000


def list_images(folder: str | Path, what: str = "image folder", recursive: bool = False) -> list[Path]:
    """Image files in ``folder`` (by extension), sorted by their path relative to it.

    Other files are skipped (documented behaviour: an image folder may hold notes, lists).
    ``recursive`` includes sub-folders.

    Raises:
        MRNetVLADError: the folder does not exist or holds no image files, or an image's path
            relative to it is not valid UTF-8 (its name could not be stored in an h5 file,
            results or predictions): refused before any image is described, naming the files.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise MRNetVLADError(f"{what} {folder}: no such directory")
    candidates = folder.rglob("*") if recursive else folder.iterdir()
    files = sorted(
        (p for p in candidates if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS),
        key=lambda p: p.relative_to(folder).as_posix(),
    )
    if not files:
        raise MRNetVLADError(f"{what} {folder}: no image files (expected {', '.join(IMAGE_EXTENSIONS[:3])}, ...)")
    bad = [p for p in files if not _is_utf8(p.relative_to(folder).as_posix())]
    if bad:
        shown = ", ".join(repr(os.fsencode(p.relative_to(folder))) for p in bad[:3])
        more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
        raise MRNetVLADError(
            f"{what} {_printable(folder)}: {len(bad)} file name(s) are not valid UTF-8 and cannot be stored: "
            f"{shown}{more}; rename them (e.g. convmv -f latin1 -t utf8)"
        )
    return files


def _is_utf8(name: str) -> bool:
    """Python decodes undecodable bytes of file names to lone surrogates, which UTF-8 refuses."""
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _printable(path: Path) -> str:
    return str(path) if _is_utf8(str(path)) else repr(os.fsencode(path))


def _to_rgb(img: Image.Image, path: Path) -> Image.Image:
    if img.mode == "RGB":
        return img
    if img.mode in ("I;16", "I;16B", "I;16L", "I;16N", "I"):
        arr = np.asarray(img).astype(np.float64)
        top = 65535.0 if img.mode.startswith("I;16") or arr.max() <= 65535 else float(arr.max())
        arr8 = np.clip(np.round(arr / top * 255.0), 0, 255).astype(np.uint8)
        return Image.fromarray(arr8, mode="L").convert("RGB")
    if img.mode == "F":
        arr = np.asarray(img, dtype=np.float64)
        arr8 = np.clip(np.round(np.nan_to_num(arr) * 255.0), 0, 255).astype(np.uint8)
        return Image.fromarray(arr8, mode="L").convert("RGB")
    if img.mode == "P" and "transparency" in img.info:
        img = img.convert("RGBA")
    try:
        return img.convert("RGB")
    except (ValueError, OSError) as err:
        raise MRNetVLADError(f"image {path}: cannot convert mode {img.mode} to RGB") from err


def image_file_size(path: str | Path) -> int:
    """The size in bytes of an image file, with a one-line error where it is missing or unreadable."""
    try:
        return os.stat(path).st_size
    except FileNotFoundError:
        raise MRNetVLADError(f"image {path} does not exist") from None
    except OSError as err:
        raise MRNetVLADError(f"image {path}: cannot be read ({err.strerror})") from None


def load_image(path: str | Path) -> Image.Image:
    """Open an image file as an 8-bit RGB PIL image, with a one-line error on any problem."""
    path = Path(path)
    size = image_file_size(path)
    if path.is_dir():
        raise MRNetVLADError(f"image {path} is a folder, expected an image file")
    if size == 0:
        raise MRNetVLADError(f"image {path} is empty (0 bytes)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(path) as img:
                img.load()
                rgb = _to_rgb(_upright(img), path)
                rgb.load()
    except MRNetVLADError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError,
            Image.DecompressionBombWarning) as err:
        raise MRNetVLADError(f"image {path}: not a readable image, corrupt or unsupported ({type(err).__name__})") from None
    if rgb.width < 1 or rgb.height < 1:
        raise MRNetVLADError(f"image {path}: has no pixels")
    return rgb


#: EXIF ``Orientation`` (tag 0x0112): 1 is upright; 2-8 say how the stored pixels are turned.
ORIENTATION = 0x0112


def _upright(img: Image.Image) -> Image.Image:
    """The image as it is meant to be seen: a phone photo's pixels are often stored turned, with
    an EXIF orientation saying so (described as stored, a photo of a place and the same photo
    turned upright had cosine 0.22). Images without the tag (every dataset's) are returned as
    they are, not copied."""
    if img.getexif().get(ORIENTATION, 1) in (2, 3, 4, 5, 6, 7, 8):
        return ImageOps.exif_transpose(img)
    return img


def image_to_tensor(img: Image.Image | np.ndarray, resize: Sequence[int] | None = None) -> torch.Tensor:
    """RGB image -> float32 (3, H, W) tensor in [0, 1], resized to (width, height) if given."""
    if isinstance(img, np.ndarray):
        if img.ndim == 2:
            img = np.stack([img] * 3, axis=-1)
        if img.dtype != np.uint8:
            raise MRNetVLADError(f"image array: expected uint8 HxWx3, got {img.dtype}")
        img = Image.fromarray(img[..., :3])
    if resize is not None:
        w, h = int(resize[0]), int(resize[1])
        if img.size != (w, h):
            img = img.resize((w, h), Image.BILINEAR)
    arr = np.asarray(img, dtype=np.uint8)
    return torch.from_numpy(arr.copy()).permute(2, 0, 1).float().div_(255.0)


def load_tensor(path: str | Path, resize: Sequence[int] | None = None) -> torch.Tensor:
    """``image_to_tensor(load_image(path), resize)``."""
    return image_to_tensor(load_image(path), resize)


def should_prefetch(device: torch.device | str | None = None) -> bool:
    """Whether decoding the next batch in a thread pays: yes when the model runs on an
    accelerator or torch leaves CPU cores free. On a CPU whose cores all run torch's threads the
    decoding thread only preempts them (measured: 0.94 vs 0.98 of the bare encoder throughput
    with and without it on 2 cores)."""
    if device is not None and torch.device(device).type != "cpu":
        return True
    return (os.cpu_count() or 1) > torch.get_num_threads()


def check_batch_size(batch_size: int) -> None:
    """Images per batch: at least one."""
    check_value_at_least("batch_size", batch_size, 1)


def iter_batches(
    paths: Sequence[str | Path],
    resize: Sequence[int] | None,
    batch_size: int,
    prefetch: bool | None = None,
) -> Iterator[tuple[list[int], torch.Tensor]]:
    """Yield ``(indices, (B, 3, H, W) tensor)`` batches.

    ``prefetch`` decodes the next batch in a thread while the caller computes (default:
    :func:`should_prefetch` for the CPU). Without ``resize`` a batch only holds images of one
    size (a new batch starts at a change).
    """
    check_batch_size(batch_size)
    chunks = [list(range(i, min(len(paths), i + batch_size))) for i in range(0, len(paths), batch_size)]

    def load_chunk(idx: list[int]) -> list[tuple[int, torch.Tensor]]:
        return [(i, load_tensor(paths[i], resize)) for i in idx]

    def split_by_size(items: list[tuple[int, torch.Tensor]]):
        group: list[tuple[int, torch.Tensor]] = []
        for item in items:
            if group and item[1].shape != group[0][1].shape:
                yield group
                group = []
            group.append(item)
        if group:
            yield group

    if not chunks:
        return
    if not (should_prefetch() if prefetch is None else prefetch):
        for idx in chunks:
            for group in split_by_size(load_chunk(idx)):
                yield [i for i, _ in group], torch.stack([t for _, t in group])
        return
    with ThreadPoolExecutor(max_workers=1) as pool:
        future = pool.submit(load_chunk, chunks[0])
        for n in range(len(chunks)):
            items = future.result()
            if n + 1 < len(chunks):  # decode the next batch while this one is computed
                future = pool.submit(load_chunk, chunks[n + 1])
            for group in split_by_size(items):
                yield [i for i, _ in group], torch.stack([t for _, t in group])
