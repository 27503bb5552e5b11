"""Figures as PNG files: recall curves, precision-recall curves, qualitative grids, base-resolution
sensitivity, cluster-assignment maps, matched patch pairs.

Every function takes plain arrays / dicts (no model objects), draws on a standalone
:class:`matplotlib.figure.Figure` with the Agg canvas (no pyplot state, no display needed) and
writes the PNG atomically (temp file + ``os.replace``). Each returns the written path.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import atomic_path

if TYPE_CHECKING:
    from matplotlib.figure import Figure

ImageLike = np.ndarray | str | Path

CORRECT_COLOUR = "#1a9641"
WRONG_COLOUR = "#d7191c"
UNKNOWN_COLOUR = "#808080"  # no ground truth (``mrnetvlad rank``)


def _new_figure(width: float, height: float) -> Figure:
    # matplotlib is imported on first use: it is a third of a second of every command's start
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def check_png_name(out: str | Path) -> Path:
    """Refuse a figure name that is not ``.png`` (callers that work first check it before)."""
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise MRNetVLADError(f"plot output {out}: expected a .png file name")
    return out


def _save(fig: Figure, out: str | Path) -> Path:
    out = check_png_name(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    return out


def _load_image(img: ImageLike) -> np.ndarray:
    if isinstance(img, str | Path):  # decoded as it is described (RGB, upright: its EXIF orientation applied)
        from mrnetvlad.data.images import load_image

        return np.asarray(load_image(img))
    arr = np.asarray(img)
    if arr.ndim == 2:
        return arr
    if arr.ndim == 3 and arr.shape[2] in (1, 3, 4):
        return arr[..., 0] if arr.shape[2] == 1 else arr
    raise MRNetVLADError(f"image array has shape {arr.shape}, expected HxW or HxWx3")


def _sorted_curve(recalls: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray]:
    pairs = sorted((int(k), float(v)) for k, v in recalls.items())
    if not pairs:
        raise MRNetVLADError("recall curve: no values")
    n, r = zip(*pairs, strict=True)
    return np.asarray(n), np.asarray(r)


def plot_recall_curves(
    runs: Mapping[str, Mapping[str, float]],
    out: str | Path,
    title: str | None = None,
    max_n: int | None = None,
    intervals: Mapping[str, Mapping[str, Sequence[float]]] | None = None,
) -> Path:
    """Recall@N (percent) against N for several runs in one figure.

    Args:
        runs: label -> ``{"1": 0.71, "5": ...}``.
        out: PNG path.
        max_n: draw N up to this value (default: all).
        intervals: optional label -> ``{"1": [low, high], ...}`` drawn as shaded bands.
    """
    if not runs:
        raise MRNetVLADError("recall plot: no runs given")
    fig = _new_figure(6.4, 4.4)
    ax = fig.add_subplot(1, 1, 1)
    largest = 1
    for label, rec in runs.items():
        n, r = _sorted_curve(rec)
        if max_n is not None:
            keep = n <= max_n
            n, r = n[keep], r[keep]
        largest = max(largest, int(n.max()) if n.size else 1)
        marker = "o" if n.size <= 30 else None
        (line,) = ax.plot(n, 100 * r, marker=marker, markersize=3, label=label)
        band = (intervals or {}).get(label)
        if band:
            bn = np.array([int(k) for k in band])
            order = np.argsort(bn)
            lo = np.array([band[k][0] for k in band])[order]
            hi = np.array([band[k][1] for k in band])[order]
            ax.fill_between(bn[order], 100 * lo, 100 * hi, color=line.get_color(), alpha=0.2)
    if largest > 30:
        ax.set_xscale("log")
    ax.set_xlabel("N (number of top retrieved database images)")
    ax.set_ylabel("Recall@N (%)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    if title:
        ax.set_title(title)
    return _save(fig, out)


def plot_pr_curves(
    curves: Mapping[str, Mapping],
    out: str | Path,
    title: str | None = None,
) -> Path:
    """Precision over recall of several runs, one colour each, the area under each curve in the
    legend and its 100%-precision point (the largest recall without a false accept) marked.

    Args:
        curves: label -> ``{"recall": [...], "precision": [...], "auc_pr": a,
            "recall_at_100_precision": r}`` (a results entry's ``pr_curve`` with its numbers).
    """
    if not curves:
        raise MRNetVLADError("precision-recall plot: no curves given")
    fig = _new_figure(6.4, 4.8)
    ax = fig.add_subplot(1, 1, 1)
    for label, c in curves.items():
        r, p = np.asarray(c["recall"], dtype=float), np.asarray(c["precision"], dtype=float)
        (line,) = ax.plot(100 * r, 100 * p, label=f"{label} (AUC {c['auc_pr']:.3f})", linewidth=1.4)
        r100 = float(c["recall_at_100_precision"])
        ax.plot([100 * r100], [100.0], marker="o", markersize=6, color=line.get_color(), markeredgecolor="black",
                markeredgewidth=0.6)
    ax.plot([], [], linestyle="none", marker="o", color="grey", markeredgecolor="black", label="recall at 100% precision")
    ax.set_xlim(0, 100)
    ax.set_ylim(0, 102)
    ax.set_xlabel("Recall (%)")
    ax.set_ylabel("Precision (%)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    if title:
        ax.set_title(title)
    return _save(fig, out)


def plot_qualitative_grid(
    queries: Sequence[ImageLike],
    retrieved: Sequence[Sequence[ImageLike]],
    correct: Sequence[Sequence[bool | None]],
    out: str | Path,
    query_titles: Sequence[str] | None = None,
    cell_size: float = 1.8,
    title: str | None = None,
    match_titles: Sequence[Sequence[str]] | None = None,
) -> Path:
    """One row per query: the query, then its top-k matches with green (correct) or red
    (incorrect) borders, grey where correctness is unknown (``None``: no ground truth).

    Args:
        queries: query images (HxW[x3] arrays or image paths).
        retrieved: per query, its top-k database images.
        correct: per query, k booleans (is the match a positive).
        query_titles: a caption per query (default ``"query i"``).
        title: a title over the whole grid.
        match_titles: per query, a caption per match (default ``"top-j"``).
    """
    if not queries:
        raise MRNetVLADError("qualitative grid: no queries")
    if len(retrieved) != len(queries) or len(correct) != len(queries):
        raise MRNetVLADError(
            f"qualitative grid: {len(queries)} queries but {len(retrieved)} retrieval rows and "
            f"{len(correct)} correctness rows"
        )
    k = max(len(r) for r in retrieved)
    for i, (r, c) in enumerate(zip(retrieved, correct, strict=True)):
        if len(r) != len(c):
            raise MRNetVLADError(f"qualitative grid: row {i} has {len(r)} images but {len(c)} flags")
    rows, cols = len(queries), k + 1
    fig = _new_figure(cell_size * cols, cell_size * rows * 0.85)
    for i in range(rows):
        ax = fig.add_subplot(rows, cols, i * cols + 1)
        ax.imshow(_load_image(queries[i]), cmap="gray")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(query_titles[i] if query_titles else f"query {i}", fontsize=7)
        for spine in ax.spines.values():
            spine.set_edgecolor("#3060c0")
            spine.set_linewidth(2)
        for j, (img, ok) in enumerate(zip(retrieved[i], correct[i], strict=True)):
            ax = fig.add_subplot(rows, cols, i * cols + j + 2)
            ax.imshow(_load_image(img), cmap="gray")
            ax.set_xticks([])
            ax.set_yticks([])
            colour = UNKNOWN_COLOUR if ok is None else CORRECT_COLOUR if ok else WRONG_COLOUR
            for spine in ax.spines.values():
                spine.set_edgecolor(colour)
                spine.set_linewidth(4)
            ax.set_title(match_titles[i][j] if match_titles else f"top-{j + 1}", fontsize=7, color=colour)
    if title:
        fig.suptitle(title, fontsize=9)
    return _save(fig, out)


def plot_base_resolution_sensitivity(
    scale_factors: Sequence[float],
    recalls: Mapping[str, Sequence[float]],
    out: str | Path,
    n: int = 1,
    dataset: str | None = None,
) -> Path:
    """Recall@n as the test-time base resolution is scaled (paper Fig. 3).

    Args:
        scale_factors: the factors applied to the base resolution (x axis).
        recalls: method label (e.g. ``"BR"``, ``"BR+MLR"``) -> Recall@n per factor (fractions).
    """
    x = np.asarray(scale_factors, dtype=float)
    if x.size == 0 or not recalls:
        raise MRNetVLADError("sensitivity plot: needs scale factors and at least one method")
    fig = _new_figure(5.6, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    for label, vals in recalls.items():
        y = np.asarray(vals, dtype=float)
        if y.shape != x.shape:
            raise MRNetVLADError(
                f"sensitivity plot: '{label}' has {y.size} values for {x.size} scale factors"
            )
        ax.plot(x, 100 * y, marker="o", label=label)
    ax.set_xlabel("base resolution scale factor")
    ax.set_ylabel(f"Recall@{n} (%)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    if dataset:
        ax.set_title(dataset)
    return _save(fig, out)


def _upsample_nearest(a: np.ndarray, h: int, w: int) -> np.ndarray:
    rows = np.minimum((np.arange(h) * a.shape[0]) // h, a.shape[0] - 1)
    cols = np.minimum((np.arange(w) * a.shape[1]) // w, a.shape[1] - 1)
    return a[rows][:, cols]


def plot_cluster_assignments(
    image: ImageLike,
    assignments: Sequence[np.ndarray],
    out: str | Path,
    num_clusters: int | None = None,
    level_names: Sequence[str] | None = None,
    level_histograms: np.ndarray | None = None,
    alpha: float = 0.55,
) -> Path:
    """Hard assignment of each level's local features to VLAD centres, drawn over the image,
    plus (optionally) per-centre histograms of which pyramid level contributes.

    Args:
        image: the input image.
        assignments: per pyramid level, an (h_l, w_l) int map of the centre index of each
            feature location (upsampled, nearest, to the image size).
        num_clusters: number of centres K (default: max index + 1).
        level_names: a name per level (default ``"level 0"``...).
        level_histograms: optional (K, L) counts (or fractions): features of level ``l``
            assigned to centre ``k``; drawn as stacked bars per centre.
    """
    img = _load_image(image)
    if not assignments:
        raise MRNetVLADError("cluster plot: no assignment maps")
    maps = [np.asarray(a) for a in assignments]
    for i, a in enumerate(maps):
        if a.ndim != 2 or a.dtype.kind not in "iu":
            raise MRNetVLADError(f"cluster plot: level {i} map must be a 2-D integer array, got {a.shape} {a.dtype}")
    k = int(num_clusters) if num_clusters else int(max(int(a.max()) for a in maps)) + 1
    names = list(level_names) if level_names else [f"level {i}" for i in range(len(maps))]
    if len(names) != len(maps):
        raise MRNetVLADError(f"cluster plot: {len(names)} level names for {len(maps)} levels")
    cols = len(maps)
    rows = 2 if level_histograms is not None else 1
    fig = _new_figure(max(3.0 * cols, 6.0), 3.0 * rows)
    from matplotlib import colormaps

    cmap = colormaps["tab20"].resampled(max(k, 2))
    h, w = img.shape[:2]
    for i, a in enumerate(maps):
        ax = fig.add_subplot(rows, cols, i + 1)
        ax.imshow(img, cmap="gray")
        ax.imshow(_upsample_nearest(a, h, w), cmap=cmap, vmin=-0.5, vmax=k - 0.5, alpha=alpha,
                  interpolation="nearest")
        ax.set_title(f"{names[i]} ({a.shape[0]}x{a.shape[1]})", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    if level_histograms is not None:
        hist = np.asarray(level_histograms, dtype=float)
        if hist.ndim != 2 or hist.shape != (k, len(maps)):
            raise MRNetVLADError(
                f"cluster plot: level_histograms has shape {hist.shape}, expected ({k}, {len(maps)})"
            )
        ax = fig.add_subplot(rows, 1, 2)
        bottom = np.zeros(k)
        for li in range(hist.shape[1]):
            ax.bar(np.arange(k), hist[:, li], bottom=bottom, label=names[li], width=0.85)
            bottom += hist[:, li]
        ax.set_xlabel("VLAD centre")
        ax.set_ylabel("features per level")
        ax.legend(fontsize=7, ncol=min(len(maps), 5))
    return _save(fig, out)


def plot_patch_matches(
    query: ImageLike,
    candidate: ImageLike,
    matches: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray]],
    out: str | Path,
    title: str | None = None,
    candidate_correct: bool | None = None,
) -> Path:
    """A query and a candidate side by side, with lines joining their matched patch centres.

    Args:
        query, candidate: the two images at the resolution the centres are in (pixels, x right,
            y down).
        matches: per patch size, ``(label, query_xy (n, 2), candidate_xy (n, 2), inlier (n,) bool)``;
            inliers are drawn in colour, other mutual matches thin and grey.
        candidate_correct: frames the candidate green / red (None: grey).
    """
    q, c = _load_image(query), _load_image(candidate)
    h = max(q.shape[0], c.shape[0])
    fig = _new_figure(8.0, 8.0 * h / (q.shape[1] + c.shape[1]) + 0.8)
    ax = fig.add_axes((0, 0, 1, 0.92))
    canvas = np.zeros((h, q.shape[1] + c.shape[1], 3), dtype=np.uint8)
    for img, x0 in ((q, 0), (c, q.shape[1])):
        rgb = img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=2)
        canvas[: rgb.shape[0], x0 : x0 + rgb.shape[1]] = rgb[..., :3]
    ax.imshow(canvas)
    colours = ("#ffbf00", "#00c0ff", "#ff40c0", "#40ff40", "#ff6020")
    counts = []
    for i, (label, qxy, cxy, inl) in enumerate(matches):
        colour = colours[i % len(colours)]
        for (x1, y1), (x2, y2), ok in zip(np.asarray(qxy), np.asarray(cxy), np.asarray(inl, dtype=bool), strict=True):
            ax.plot([x1, x2 + q.shape[1]], [y1, y2], color=colour if ok else UNKNOWN_COLOUR,
                    linewidth=0.9 if ok else 0.3, alpha=0.9 if ok else 0.35)
        counts.append(f"{label}: {int(np.sum(inl))}/{len(qxy)}")
    frame = UNKNOWN_COLOUR if candidate_correct is None else CORRECT_COLOUR if candidate_correct else WRONG_COLOUR
    from matplotlib.patches import Rectangle

    ax.add_patch(Rectangle((q.shape[1], 0), c.shape[1] - 1, c.shape[0] - 1, fill=False, edgecolor=frame, linewidth=3))
    ax.set_xlim(0, canvas.shape[1])
    ax.set_ylim(h, 0)
    ax.axis("off")
    fig.suptitle(((title + "\n") if title else "") + "inliers / mutual matches: " + ", ".join(counts), fontsize=8)
    return _save(fig, out)
