"""Sequence matching of a stream of query frames against a map's ordered frames
(``map query --sequence L``).

The map's frames: its images grouped by the ``sequence`` metadata (images without one form one
sequence), each group ordered by ``frame`` when every image of the map has a frame index, else by
insertion order (row order). A trajectory never runs across two sequences: each sequence is
searched on its own and the best sequence ends of all are merged by score; a sequence shorter
than L cannot hold a whole trajectory and is not searched.

Query ``j`` of the stream is matched with its last ``min(L, j + 1)`` frames (the stream's frames
``j - L + 1 .. j``) by :func:`mrnetvlad.evaluation.sequence.match_last_frames`, on their
similarities to the map's descriptors (the stored float16 descriptors, memory-mapped, a block
of rows at a time). With L frames seen, that is the score ``evaluate --sequence L`` gives the
query in a whole traverse. A sequence score is on another scale than a cosine similarity, so
``accepted`` comes from a sequence threshold stored for the same method, L, velocities and window
(:func:`set_sequence_threshold`, ``map threshold --sequence L --score S``); without one it is
null, and a query with fewer than L frames seen is never accepted (false).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

import mrnetvlad.maps.store as store
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.sequence import (
    DEFAULT_METHOD,
    DEFAULT_WINDOW,
    check_sequence_settings,
    get_sequence_method,
    match_last_frames,
    window_used,
)
from mrnetvlad.io.names import first_out_of_name_order
from mrnetvlad.maps.map import Map
from mrnetvlad.maps.metadata import public_fields
from mrnetvlad.retrieval.search import normalize_chunk

log = logging.getLogger(__name__)

#: The largest (L x map images) float32 similarity rows one query's sequence search holds
#: (2^24 cells: 64 MiB; the search makes a few arrays of that size).
MAX_SEQUENCE_CELLS = 2**24
STATE_KEY = "sequence_thresholds"


@dataclass(frozen=True)
class SequenceSettings:
    """One sequence search: length L, method (:data:`mrnetvlad.evaluation.sequence.SEQUENCE_METHODS`),
    velocities (None: the method's) and the seqslam contrast window."""

    length: int
    method: str = DEFAULT_METHOD
    velocities: tuple[float, ...] | None = None
    window: int = DEFAULT_WINDOW

    def resolved(self) -> SequenceSettings:
        """The settings with the method's velocities filled in (the method checked)."""
        m = get_sequence_method(self.method)
        vel = m.velocities if self.velocities is None else self.velocities
        return SequenceSettings(int(self.length), m.name, tuple(float(v) for v in vel), int(self.window))

    def key(self) -> dict:
        """What a stored sequence threshold is for (the window only where the method uses it;
        the velocities sorted: 1.25,1.0,0.8 is the same search as 0.8,1.0,1.25 and found
        another threshold, or none)."""
        s = self.resolved()
        return {"method": s.method, "length": s.length, "velocities": sorted(s.velocities),
                "window": s.window if get_sequence_method(s.method).enhance else None}


def _same_key(entry: dict, key: dict) -> bool:
    """Whether a stored threshold ``entry`` is for ``key`` (entries stored before the velocities
    were sorted are matched sorted)."""
    got = {k: entry.get(k) for k in key}
    if isinstance(got.get("velocities"), list):
        got["velocities"] = sorted(got["velocities"])
    return got == key


def map_frames(m: Map) -> tuple[list[np.ndarray], str]:
    """The map's rows as ordered sequences, and how they were ordered (``sequence,frame`` or
    ``insertion``). Refuses a map where only some images have a frame index, or where two
    images of one sequence have the same one."""
    rows = m.rows()
    frames = [r.get("frame") for r in rows]
    have = sum(f is not None for f in frames)
    if 0 < have < len(rows):
        raise MRNetVLADError(f"map {m.root}: {have} of its {len(rows)} images have a frame index (metadata 'frame'); "
                             "sequence matching orders frames by it: set it for every image or for none")
    groups: dict[str, list[int]] = {}
    for r in rows:
        groups.setdefault(r.get("sequence") or "", []).append(int(r["row"]))
    out = []
    for seq, g in groups.items():
        if have:
            g = sorted(g, key=lambda i: (frames[i], i))
            dup = next((i for a, i in zip(g, g[1:]) if frames[a] == frames[i]), None)
            if dup is not None:
                raise MRNetVLADError(f"map {m.root}: two images of sequence {seq!r} have frame {frames[dup]} "
                                     f"({rows[dup]['name']!r} is one)")
        out.append(np.asarray(g, dtype=np.int64))
    return out, "sequence,frame" if have else "insertion"


_said: set[tuple[str, tuple[str, str]]] = set()  # once per map and process: the service matches per request
_looked_at: set[tuple[str, int]] = set()  # (map, generation): its names are sorted again only once it changed


def say_out_of_name_order(m: Map, rows: Sequence[dict], groups: Sequence[np.ndarray]) -> None:
    """Warn when frames matched in insertion order are not in name order: a folder of f1 .. f10
    built without ``--frame-order name`` stores f10 before f2, and its sequences run that way."""
    if (str(m.root), m.generation) in _looked_at:
        return
    _looked_at.add((str(m.root), m.generation))
    for g in groups:
        swapped = first_out_of_name_order([rows[int(i)]["name"] for i in g])
        if swapped is not None and (str(m.root), swapped) not in _said:
            _said.add((str(m.root), swapped))
            log.warning("map %s: sequences run in insertion order, where %r comes before %r; if the names are the "
                        "frame order, rebuild (or add) with --frame-order name, or set each image's 'frame' "
                        "metadata (`map metadata`)", m.root, *swapped)
            return


def check_sequence(m: Map, settings: SequenceSettings, groups: Sequence[np.ndarray] | None = None) -> SequenceSettings:
    """Refuse (one line) a length < 1 or above the map's longest sequence, bad velocities or
    window, and a map too large for the dense similarity rows; returns the resolved settings."""
    s = settings.resolved()
    groups = map_frames(m)[0] if groups is None else groups
    longest = max((len(g) for g in groups), default=0)
    if s.length > longest:
        raise MRNetVLADError(f"sequence: length {s.length} is longer than the map's longest sequence ({longest} frames; "
                             f"{m.count} images in {len(groups)} sequence(s))")
    check_sequence_settings([s.length], s.velocities, s.length, longest, s.window)
    cells = s.length * m.count
    if cells > MAX_SEQUENCE_CELLS:
        raise MRNetVLADError(f"sequence: {s.length} frames x {m.count} map images = {cells} similarity cells per query, "
                             f"above the limit of {MAX_SEQUENCE_CELLS} (MAX_SEQUENCE_CELLS, float32); use a shorter "
                             "--sequence or a smaller map")
    return s


def similarity_rows(m: Map, descriptors: np.ndarray, block: int = 4096) -> np.ndarray:
    """(queries x map images) cosine similarities from the stored descriptors (memory-mapped,
    ``block`` rows at a time, normalised as the index normalises them)."""
    q = normalize_chunk(np.asarray(descriptors), "query descriptors")
    stored = m.descriptors()
    out = np.empty((len(q), len(stored)), dtype=np.float32)
    for s in range(0, len(stored), block):
        out[:, s:s + block] = q @ normalize_chunk(stored[s:s + block], "map descriptors").T
    return out


def sequence_match(m: Map, descriptors: np.ndarray, names: Sequence[str], settings: SequenceSettings,
                   k: int) -> tuple[list[dict], dict]:
    """Each stream frame's top-``k`` sequence matches (frames in stream order, ``descriptors``
    row ``j`` of ``names[j]``). Returns the query results (``name``, ``frames``, ``matches``
    with ``score`` and the frame's own ``similarity``, ``accepted``) and the document's
    ``sequence`` entry."""
    groups, order = map_frames(m)
    s = check_sequence(m, settings, groups)
    rows = m.rows()
    if order == "insertion":
        say_out_of_name_order(m, rows, groups)
    searched = [g for g in groups if len(g) >= s.length]
    threshold = sequence_threshold(m, s)
    desc = np.asarray(descriptors)
    n, length = len(desc), s.length
    block = max(1, MAX_SEQUENCE_CELLS // max(1, m.count) - (length - 1))
    results = []
    for a in range(0, n, block):
        lo, b = max(0, a - length + 1), min(n, a + block)
        sims = similarity_rows(m, desc[lo:b])
        for j in range(a, b):
            first = max(0, j - length + 1)
            last_rows = sims[first - lo: j - lo + 1]
            found: list[tuple[float, int]] = []
            for g in searched:
                idx, val = match_last_frames(last_rows[:, g], s.method, s.velocities, s.window, min(int(k), len(g)))
                found += [(float(v), int(g[i])) for i, v in zip(idx, val, strict=True)]
            found.sort(key=lambda c: -c[0])  # stable: ties keep the sequences' order
            matches = [{"name": rows[r]["name"], "score": round(v, 6), "similarity": round(float(sims[j - lo, r]), 6),
                        **public_fields(rows[r])} for v, r in found[: int(k)]]
            frames = j - first + 1
            accepted = None if threshold is None else bool(
                frames == length and matches and matches[0]["score"] >= threshold)
            results.append({"name": names[j], "frames": frames, "matches": matches, "accepted": accepted})
    entry = {**s.key(), "map_order": order,
             "sequences": len(groups), "searched_sequences": len(searched), "threshold": threshold}
    if entry["window"] is not None:  # as evaluate records it: the window that ran (each sequence clips it)
        used = window_used(s.window, max(len(g) for g in searched))
        entry.update(window=used, **({"window_asked": s.window} if used != s.window else {}))
    return results, entry


# -- stored sequence thresholds -------------------------------------------------------------------
def sequence_thresholds(m: Map) -> list[dict]:
    """The stored sequence thresholds: ``{"method", "length", "velocities", "window", "score"}`` each."""
    return list(store.read_committed(m.root, STATE_KEY, []))


def sequence_threshold(m: Map, settings: SequenceSettings) -> float | None:
    """The stored threshold on the best sequence score for these settings (None: none)."""
    key = settings.key()
    for t in sequence_thresholds(m):
        if _same_key(t, key):
            return float(t["score"])
    return None


def set_sequence_threshold(m: Map, settings: SequenceSettings, score: float | None) -> None:
    """Store (None: clear) the accept threshold on the best sequence score for these settings
    (``evaluate --sequence L --target-precision P`` reports one as ``accept_threshold``)."""
    key = check_sequence(m, settings).key()
    if score is not None and not math.isfinite(float(score)):
        raise MRNetVLADError(f"score: expected a finite sequence score, got {score}")
    with m.writer():
        kept = [t for t in sequence_thresholds(m) if not _same_key(t, key)]
        if score is not None:
            kept.append({**key, "score": float(score)})
        m.commit(**{STATE_KEY: kept})
