"""Nordland 64x32 training ablation (the paper's Table IV claim, small scale, CPU).

Runs, with the same seed and budget: no training (k-means vocabulary only), L=1 (vanilla
NetVLAD), L=3 ({1,2,4}), L=10 (1..10); each tested at BR and BR+MLR (test pyramid 1..10), R@1/5
with 95% bootstrap intervals, and writes the Markdown table. All runs share one frozen-prefix
cache (conv1-4 are frozen ImageNet VGG-16; conv5 + the VLAD layer train), so the prefix is
computed once. Usage::

    MRNETVLAD_DATA=../shared/data python scripts/nordland_ablation.py --out outputs/nordland \
        --md docs/nordland_ablation.md [--step 12] [--queries 64] [--epochs 2]
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import sys
import time
from pathlib import Path

from mrnetvlad.config import from_dict, load_preset
from mrnetvlad.pipelines.train import TrainConfig, main

RUNS = [
    ("no training (k-means only)", "1-10", False),
    ("L=1 (vanilla NetVLAD)", "1", True),
    ("L=3 {1,2,4}", "1,2,4", True),
    ("L=10 {1..10}", "1-10", True),
]


def main_cli(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--md", type=Path, default=Path("docs/nordland_ablation.md"))
    ap.add_argument("--preset", default="nordland64-ablation")
    ap.add_argument("--step", type=int, default=None, help="frame step of train/test selections (overrides preset)")
    ap.add_argument("--queries", type=int, default=None, help="queries per epoch (overrides preset)")
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--lr", type=float, default=None, help="learning rate (overrides preset)")
    ap.add_argument("--only", default=None, help="comma-separated run indices (0..3)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stdout)
    base = load_preset(args.preset)
    if args.step:
        for key in ("frames", "test_frames"):
            base[key] = [base[key][0], base[key][1], args.step]
    if args.queries:
        base["queries_per_epoch"] = args.queries
    if args.epochs:
        base["epochs"] = args.epochs
    if args.lr:
        base["lr"] = args.lr
    args.out.mkdir(parents=True, exist_ok=True)
    base.setdefault("prefix_cache", str(args.out / "prefix_cache.pt"))
    rows = []
    only = {int(i) for i in args.only.split(",")} if args.only else None
    for i, (label, scales, train) in enumerate(RUNS):
        if only is not None and i not in only:
            continue
        d = copy.deepcopy(base)
        d["model"]["scales"] = scales
        d["train"] = train
        d["vocabulary"] = str(args.out / f"vocab_{scales.replace(',', '_')}.npz")
        conf = from_dict(TrainConfig, d)
        t0 = time.perf_counter()
        try:
            res = main(conf, args.out / f"run{i}", progress=False)
        except Exception as err:  # keep the other runs' rows (e.g. a diverged run)
            print(f"FAILED {label}: {type(err).__name__}: {err}", flush=True)
            continue
        seconds = time.perf_counter() - t0
        rows.append({"label": label, "scales": scales, "train": train, "seconds": seconds, "result": res})
        (args.out / f"run{i}.json").write_text(json.dumps(rows[-1], default=str, indent=1))
        print(f"done {label} in {seconds:.0f}s: {json.dumps(res.get('test'))}", flush=True)
    write_table(rows, base, args)
    return 0


def _cell(r: dict, n: str) -> str:
    lo, hi = r["intervals"][n]
    return f"{100 * r['recalls'][n]:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def write_table(rows: list[dict], base: dict, args) -> None:
    if not rows:
        return
    t = rows[0]["result"]["test_dataset"]
    lines = [
        "# Nordland 64x32 training ablation (paper Table IV, small scale, CPU)",
        "",
        f"Test: winter queries vs summer database, frames {base['test_frames']} ({t['queries']} queries, "
        f"{t['database']} database), positive within +-1 frame. Train: frames {base['frames']} "
        f"(validation/model selection on frames {base['val_frames']}). Images {base['model']['resize'][0]}x"
        f"{base['model']['resize'][1]} (upsampled from 64x32, so every L=10 level has a conv5_3 map). "
        f"ImageNet VGG-16, conv1-4 frozen and cached (`cache_frozen_prefix`), conv5 + VLAD trained; "
        f"K={base['model']['num_clusters']}, SGD lr {base['lr']}, momentum 0.9, wd 1e-3, "
        f"{base['epochs']} epochs x {base['queries_per_epoch']} queries, 4 queries/batch, 10 negatives of "
        f"{base['mining']['num_neg_samples']} samples + cache, margin 0.1 (plain distance, sqrt(0.1)), "
        f"seed {base['seed']}. No PCA. BR+MLR tested with scales 1..10 for every model. "
        "R@N in %, 95% bootstrap intervals (1000 resamples).",
        "",
        "| training | BR R@1 | BR R@5 | BR+MLR R@1 | BR+MLR R@5 | run time (s) |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        test = row["result"]["test"]
        lines.append(f"| {row['label']} | {_cell(test['BR'], '1')} | {_cell(test['BR'], '5')} | "
                     f"{_cell(test['BR+MLR'], '1')} | {_cell(test['BR+MLR'], '5')} | {row['seconds']:.0f} |")
    lines += ["", "Command:", "", "```", "MRNETVLAD_DATA=../shared/data python " + " ".join(["scripts/nordland_ablation.py", *sys.argv[1:]]), "```", ""]
    lines += ["Timings per run (s): " + "; ".join(f"{r['label']}: {r['result']['timings']}" for r in rows), ""]
    args.md.parent.mkdir(parents=True, exist_ok=True)
    args.md.write_text("\n".join(lines))
    print(f"wrote {args.md}")


if __name__ == "__main__":
    sys.exit(main_cli())
