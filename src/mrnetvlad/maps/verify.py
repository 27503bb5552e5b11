"""Checking that a map's parts agree (``map verify``) and describing a map (``map info``)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np

import mrnetvlad.maps.store as store
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.maps.map import Map
from mrnetvlad.maps.metadata import check_name
from mrnetvlad.maps.model import load_map_model
from mrnetvlad.maps.patches import has_patches, patch_bytes, verify_patches
from mrnetvlad.maps.sequence import sequence_thresholds


def verify_map(root: str | Path) -> dict:
    """Check manifest, model, metadata, descriptors and index agree; one-line error otherwise.

    Returns a summary (``images``, ``generation``, ``uncommitted_bytes``: the tail an interrupted
    write left after the committed descriptors, dropped by the next writer; ``uncommitted_files``
    and their ``uncommitted_file_bytes``: files of a later generation that an interrupted write
    left, removed by the next add or remove; ``uploads_without_image``: files under ``uploads/`` no
    image row names (a service add killed before its commit, a temporary copy); ``index_file_rows``:
    the rows a compressed map's index file holds, the rest added from the descriptors when it is
    opened, None for an exact map).
    """
    root = Path(root)
    manifest = store.read_manifest(root)
    model = load_map_model(root, manifest)
    if model.descriptor_dim(manifest["variant"]) != manifest["dim"]:
        raise MRNetVLADError(f"map {root}: the model gives {manifest['variant']} descriptors of dimension "
                             f"{model.descriptor_dim(manifest['variant'])}, the manifest says {manifest['dim']}")
    con = store.connect(root)
    try:
        check = con.execute("PRAGMA integrity_check").fetchone()[0]
        total = con.execute("SELECT COUNT(*) FROM images").fetchone()[0]
    except sqlite3.DatabaseError as err:
        raise store.db_error(root, err) from None
    finally:
        con.close()
    if check != "ok":
        raise MRNetVLADError(f"map {root}: {store.DATABASE} fails SQLite's integrity check ({check})")
    opened = Map(root, manifest, model)  # counts of descriptors, index and rows
    if total != opened.count:
        raise MRNetVLADError(f"map {root}: {store.DATABASE} holds {total} image rows, but its state counts "
                             f"{opened.count} (metadata count mismatch)")
    for r in opened.rows():
        check_name(r["name"], f"map {root}: image row {r['row']}")
    desc = opened.descriptors()
    for s in range(0, len(desc), 4096):
        if not np.isfinite(np.asarray(desc[s : s + 4096], dtype=np.float32)).all():
            raise MRNetVLADError(f"map {root}: descriptors near row {s} hold NaN or inf")
    itemsize = np.dtype(store.DTYPES[manifest["dtype"]][0]).itemsize
    size = (root / opened.snapshot_descriptor_file()).stat().st_size
    index_rows = opened.snapshot_index_rows() if opened.snapshot_index_file() else None
    # files of a write after the committed generation that never committed (an interrupted remove's
    # rewritten descriptors, 7 MB, went unmentioned); older ones may be a reader's (add keeps the last index)
    # temporary files too (a killed index rewrite's 237 MB .index.N.faiss...tmp went unmentioned)
    stale = [p for p in store.stale_files(root)
             if (g := store.generation_of(p.name)) is None or g > opened.generation]  # generation 0 is older, not none
    uploads = root / store.UPLOADS
    names = set(opened.names())
    orphans = sorted(p.relative_to(uploads).as_posix() for p in uploads.rglob("*")
                     if p.is_file() and p.relative_to(uploads).as_posix() not in names) if uploads.is_dir() else []
    return {"map": str(root), "images": opened.count, "generation": opened.generation,
            "uncommitted_bytes": int(size - opened.count * opened.dim * itemsize), "index_file_rows": index_rows,
            "uncommitted_files": [p.name for p in stale], "uncommitted_file_bytes": sum(_size(p) for p in stale),
            "uploads_without_image": orphans,
            **verify_patches(opened), "ok": True}


def _size(path: Path) -> int:
    return path.stat().st_size if path.is_file() else 0


def map_info(m: Map) -> dict:
    """What ``map info`` shows: images, model, index, threshold and the sizes on disk."""
    conf = m.manifest.get("model_config") or {}
    sizes = {
        "descriptors": _size(m.root / m.snapshot_descriptor_file()),
        "index": _size(m.root / m.snapshot_index_file()) if m.snapshot_index_file() else 0,
        "metadata": sum(_size(m.root / (store.DATABASE + s)) for s in ("", "-wal", "-shm")),
        "model": _size(m.root / store.MODEL),
        "patches": patch_bytes(m),
    }
    sizes["total"] = sum(sizes.values())
    per_image = (sizes["descriptors"] + sizes["index"] + sizes["metadata"] + sizes["patches"]) / max(1, m.count)
    return {
        "map": str(m.root),
        "format": m.manifest["format"],
        "version": m.manifest["version"],
        "images": m.count,
        "model_fingerprint": m.fingerprint,
        "variant": m.variant,
        "dim": m.dim,
        "dtype": m.manifest["dtype"],
        "model": {k: conf.get(k) for k in ("backbone", "num_clusters", "scales", "resize", "weights", "weights_resolved")},
        "index": m.manifest["index"],
        "threshold": m.threshold,
        "sequence_thresholds": sequence_thresholds(m),
        "patches": m.manifest.get("patches", {}).get("config") if has_patches(m) else None,
        "image_root": m.manifest.get("image_root"),
        "shard": m.manifest.get("shard"),
        "generation": m.generation,
        "index_file_rows": m.snapshot_index_rows() if m.snapshot_index_file() else None,  # the rest added since
        "sizes_bytes": sizes,
        "bytes_per_image": round(per_image, 1),
    }
