"""``mrnetvlad demo``: the main job on real data, in a few minutes on a 2-core CPU.

On the Corridor dataset (VPR-Bench layout) with ImageNet VGG-16 weights: build the k-means
vocabulary from the database, evaluate BR, BR+MLR and BR+SPC from one encoder pass per image,
print the Recall@N table, write ``OUT/results.json`` and a PNG grid of queries with their top-3
matches. The images (160x120) are upsampled to 320x240 so every level of the L=10 pyramid has a
non-empty conv5_3 map (a level needs >= 16 px per side).
"""

from __future__ import annotations

import logging
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

from mrnetvlad.config import VARIANTS, from_dict, to_dict
from mrnetvlad.data.registry import locate_dataset
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.report import format_table
from mrnetvlad.evaluation.writer import write_results
from mrnetvlad.io import check_writable_dir
from mrnetvlad.pipelines.evaluate import EvaluateConfig, describe_dataset, score_outputs
from mrnetvlad.pipelines.methods import MethodOutput

log = logging.getLogger(__name__)

@dataclass
class DemoConfig:
    """Settings of the demo (chosen to finish in <= 5 minutes on a 2-core CPU)."""

    resize: str = "320x240"
    scales: str = "1-10"
    variants: list[str] = field(default_factory=lambda: list(VARIANTS))
    weights: str = "auto"
    backbone: str | None = None
    # encoder precision: fp32, bf16, or auto (bf16 where the hardware has it natively)
    precision: str = "auto"
    batch_size: int = 8
    grid_queries: int = 8
    seed: int = 0


def find_corridor(data: Path | None) -> Path:
    """Where the Corridor data is: ``data`` (its folder or a root holding it), then
    ``$MRNETVLAD_DATA/corridor`` (the registry's entry says which files it needs)."""
    try:
        return locate_dataset("corridor", folder=data)
    except MRNetVLADError as err:
        raise MRNetVLADError(f"the Corridor dataset was not found; pass --data DIR or set MRNETVLAD_DATA ({err})") from None


def main(conf: DemoConfig | dict | None = None, data: Path | None = None, out: Path = Path("outputs/demo"),
         progress: bool = True) -> dict:
    """Run the demo (``conf``: a :class:`DemoConfig`, a dict of its fields or None); returns the
    results dict written to ``out/results.json``."""
    conf = from_dict(DemoConfig, conf)
    folder = find_corridor(data)
    out = Path(out)
    check_writable_dir(out / "results.json", "demo output")
    ev = EvaluateConfig(
        dataset=f"vprbench:{folder}", variants=list(conf.variants), resize=conf.resize, scales=conf.scales,
        weights=conf.weights, backbone=conf.backbone, precision=conf.precision, batch_size=conf.batch_size, top_k=100, seed=conf.seed,
    )
    from mrnetvlad.data.registry import load_dataset

    t0 = time.perf_counter()
    dataset = load_dataset(ev.dataset)
    print(f"demo: Corridor from {folder}: {dataset.num_queries} queries, {dataset.num_database} database images")
    print(f"demo: settings: resize {conf.resize} (images upsampled so all L=10 levels fit), scales {conf.scales}, "
          "untrained: ImageNet VGG-16 + k-means vocabulary on the database")
    q, db, extra = describe_dataset(dataset, ev, progress)
    outputs = {v: MethodOutput(v, q[v], db[v], extra) for v in conf.variants}
    variants, runs = score_outputs(dataset, outputs, ev, lambda v: out / f"predictions.{v.replace('+', '_')}.npz")
    elapsed = time.perf_counter() - t0
    grid = out / "matches.png"
    _draw_grid(dataset, runs[conf.variants[-1]], grid, conf.grid_queries)
    results = write_results(out / "results.json", {
        "dataset": "corridor",
        "variants": variants,
        "wall_seconds": round(elapsed, 1),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "processor": platform.processor()},
        "config": to_dict(conf),
        "matches_png": grid.name,
    })
    print(format_table(variants))
    print(f"demo: {elapsed:.0f} s; wrote {out / 'results.json'} and {grid}")
    return results


def _draw_grid(dataset, run, path: Path, num_queries: int) -> None:
    from mrnetvlad.evaluation.plots import plot_qualitative_grid

    n = dataset.num_queries
    # Show the failures first (up to half the rows), then evenly spaced queries.
    wrong = [i for i in range(n) if int(run.predictions[i, 0]) not in set(dataset.positives[i].tolist())]
    picks = wrong[: num_queries // 2]
    for i in range(num_queries):
        j = round(i * (n - 1) / max(1, num_queries - 1))
        if len(picks) < num_queries and j not in picks:
            picks.append(j)
    picks = sorted(picks)
    plot_qualitative_grid(
        [dataset.queries[i] for i in picks],
        [[dataset.database[j] for j in run.predictions[i, :3]] for i in picks],
        [[int(j) in set(dataset.positives[i].tolist()) for j in run.predictions[i, :3]] for i in picks],
        path,
        query_titles=[f"query {dataset.queries[i].name}" for i in picks],
        title=f"Corridor, {run.variant}: top-3 matches (green correct, red wrong)",
    )
