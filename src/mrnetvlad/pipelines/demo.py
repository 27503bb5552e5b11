"""``mrnetvlad demo``: the main job on real data, in a few minutes on a 2-core CPU.

On the Corridor dataset (VPR-Bench layout) with ImageNet VGG-16 weights: build the k-means
vocabulary from the database, evaluate BR, BR+MLR and BR+SPC from one encoder pass per image,
print the Recall@N table, write ``OUT/results.json`` and a PNG grid of queries with their top-3
matches (failures first, each match captioned with its name and similarity). The images
(160x120) are upsampled to 320x240 so every level of the L=10 pyramid has a non-empty conv5_3
map (a level needs >= 16 px per side); at other sizes (``--resize none``) the levels that do not
fit are left out of BR+MLR with one warning and listed in the results (``skipped_levels``).
"""

from __future__ import annotations

import logging
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

from mrnetvlad.config import (
    VARIANTS,
    ScalesText,
    check_at_least,
    check_variant,
    from_dict,
    parse_resize,
    to_dict,
)
from mrnetvlad.data.registry import locate_dataset
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.report import format_table
from mrnetvlad.evaluation.writer import write_results
from mrnetvlad.io import check_writable_dir
from mrnetvlad.models.backbones import backbone_class
from mrnetvlad.models.config import ModelConfig
from mrnetvlad.models.precision import PRECISIONS
from mrnetvlad.models.pyramid import BASE, check_image_size, parse_scales
from mrnetvlad.pipelines.evaluate import EvaluateConfig, model_descriptors, score_outputs
from mrnetvlad.pipelines.methods import MethodOutput
from mrnetvlad.training.clustering import ClusterConfig

log = logging.getLogger(__name__)

@dataclass
class DemoConfig:
    """Settings of the demo (about 25 s on a 2-core CPU with AMX-BF16, 2 minutes in fp32 on one
    without: README's *Results on real data*)."""

    resize: str = "320x240"
    scales: ScalesText = "1-10"
    variants: list[str] = field(default_factory=lambda: list(VARIANTS))
    weights: str = "auto"
    backbone: str | None = None
    # encoder precision: fp32, bf16, or auto (bf16 where the hardware has it natively)
    precision: str = "auto"
    batch_size: int = 8
    grid_queries: int = 8
    # The variant matches.png shows (None: BR+MLR when evaluated, else the first variant).
    grid_variant: str | None = None
    # Pyramid levels too small at the chosen size are left out of BR+MLR (warned, recorded).
    skip_small_levels: bool = True
    seed: int = 0
    # the k-means vocabulary (cluster.seed: its sampled features and start; R@1 moves with it, docs/performance.md)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)

    def validate(self) -> None:
        check_at_least(self, batch_size=1, grid_queries=1, seed=0)
        size = parse_resize(self.resize)  # before "demo: settings: resize 64by48" was printed as if it ran
        parse_scales(self.scales)
        if size:  # the base level needs a conv5_3 map (deeper levels that have none are left out, said)
            check_image_size(size[1], size[0], BASE, backbone_class(self.backbone or ModelConfig.backbone).stride, "resize")
        self.cluster.validate()
        for v in self.variants:
            check_variant(v)
        if self.precision not in PRECISIONS:  # int8 runs graphs exported from a checkpoint; the demo has none
            raise MRNetVLADError(f"precision: the demo fits its own vocabulary (no checkpoint to export int8 graphs "
                                 f"from); expected one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.grid_variant is not None and self.grid_variant not in self.variants:
            raise MRNetVLADError(f"grid_variant: {self.grid_variant!r} is not one of the variants evaluated "
                                 f"({', '.join(self.variants)})")

    def drawn_variant(self) -> str:
        """The variant shown in matches.png."""
        if self.grid_variant is not None:
            return self.grid_variant
        return "BR+MLR" if "BR+MLR" in self.variants else self.variants[0]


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
    conf.validate()
    folder = find_corridor(data)
    out = Path(out)
    check_writable_dir(out / "results.json", "demo output")
    ev = EvaluateConfig(
        # the folder absolute, as evaluate records it
        dataset=f"vprbench:{Path(folder).resolve()}", variants=list(conf.variants), resize=conf.resize, scales=conf.scales,
        weights=conf.weights, backbone=conf.backbone, precision=conf.precision, batch_size=conf.batch_size, top_k=100, seed=conf.seed,
        skip_small_levels=conf.skip_small_levels, cluster=conf.cluster,
    )
    from mrnetvlad.data.registry import load_dataset

    t0 = time.perf_counter()
    dataset = load_dataset(ev.dataset)
    print(f"demo: Corridor from {folder}: {dataset.num_queries} queries, {dataset.num_database} database images")
    print(f"demo: settings: resize {conf.resize}, scales {conf.scales}, weights {conf.weights} "
          "(a model without a vocabulary gets k-means on the database)")
    # one line before the longest step: without a terminal (no progress bars) it was minutes of silence
    print(f"demo: describing {dataset.num_database + dataset.num_queries} images, every variant from one encoder pass",
          flush=True)
    q, db, extra = model_descriptors(dataset, ev, progress)
    outputs = {v: MethodOutput(v, q[v], db[v], extra) for v in conf.variants}
    variants, runs = score_outputs(dataset, outputs, ev, lambda v: out / f"predictions.{v.replace('+', '_')}.npz")
    elapsed = time.perf_counter() - t0
    grid = out / "matches.png"
    draw_matches(dataset, runs[conf.drawn_variant()], grid, conf.grid_queries)
    results = write_results(out / "results.json", {
        # the Corridor layout's folder --data named (a copy or a subset of it is another dataset)
        "dataset": "corridor" if data is None else ev.dataset,
        "variants": variants,
        "skipped_levels": extra.get("skipped_levels") or {},
        "wall_seconds": round(elapsed, 1),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "processor": platform.processor()},
        "config": to_dict(conf),
        "matches_png": grid.name,
    })
    print(format_table(variants))
    print(f"demo: {elapsed:.0f} s; wrote {out / 'results.json'} and {grid}")
    return results


def grid_queries(correct_top1: list[bool], num_queries: int) -> list[int]:
    """Which queries the grid shows, in row order: the failures first (up to half the rows, in
    query order), then evenly spaced queries of the rest."""
    n = len(correct_top1)
    picks = [i for i in range(n) if not correct_top1[i]][: max(1, num_queries // 2)]
    chosen = set(picks)
    rest = [i for i in range(n) if i not in chosen]
    want = min(num_queries - len(picks), len(rest))
    for j in range(want):
        picks.append(rest[round(j * (len(rest) - 1) / max(1, want - 1))])
    return picks


def draw_matches(dataset, run, path: Path, num_queries: int, top: int = 3) -> Path:
    """The query grid of ``run`` (its variant): failures first, each match captioned with its
    database name and similarity, green when it is a positive, red otherwise."""
    from mrnetvlad.evaluation.plots import plot_qualitative_grid

    positives = [set(p.tolist()) for p in dataset.positives]
    correct = [int(run.predictions[i, 0]) in positives[i] for i in range(dataset.num_queries)]
    picks = grid_queries(correct, num_queries)
    matches = [[int(j) for j in run.predictions[i, :top]] for i in picks]
    return plot_qualitative_grid(
        [dataset.queries[i] for i in picks],
        [[dataset.database[j] for j in row] for row in matches],
        [[j in positives[i] for j in row] for i, row in zip(picks, matches)],
        path,
        query_titles=[f"query {dataset.queries[i].name}" + ("" if correct[i] else " (failure)") for i in picks],
        match_titles=[[f"{dataset.database[j].name} {float(run.similarities[i, r]):.3f}" for r, j in enumerate(row)]
                      for i, row in zip(picks, matches)],
        title=f"Corridor, {run.variant}: top-{top} matches, failures first (green correct, red wrong; similarity)",
    )
