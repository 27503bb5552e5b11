"""Score the similarity matrices of ``scripts/loop_closure_similarity.py``: single frame and
sequence matching, in one results file (``docs/results.md``; ``docs/loop_closure.md``).

The single-frame ranking is the exact top-100 of each matrix (what ``evaluate``'s flat index
finds), scored like ``evaluate``: Recall@N with bootstrap intervals, precision-recall of the best
matches, and for each ``--sequence`` length the ``sequence`` sub-entry (``seqslam`` by
default). Usage::

    MRNETVLAD_DATA=../shared/data python scripts/loop_closure_score.py outputs/lc/br --sequence 10,20 \
        --json outputs/lc/br.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from mrnetvlad.data.registry import load_dataset
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation import writer
from mrnetvlad.evaluation.pr import ranking_pr
from mrnetvlad.evaluation.scoring import ns_within, score_ranking
from mrnetvlad.evaluation.sequence import check_similarity, top_k
from mrnetvlad.pipelines.loop_closure import (
    LoopClosureConfig,
    check_loop_closure,
    loop_closure_fields,
)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="the output folder of loop_closure_similarity.py")
    ap.add_argument("--sequence", default="10,20")
    ap.add_argument("--seq-method", default="seqslam")
    ap.add_argument("--target-precision", type=float, default=None)
    ap.add_argument("--velocities", default=None, help="comma-separated (default: the method's)")
    ap.add_argument("--seq-centre", action="store_true", help="traverse centring before the sequence search")
    ap.add_argument("--bootstrap", type=int, default=1000)
    ap.add_argument("--json", type=Path, required=True)
    args = ap.parse_args(argv)
    info = json.loads((args.folder / "info.json").read_text())
    ds = load_dataset(info["spec"], radius=info["radius"])
    if info.get("frames"):
        a, b = (int(x) for x in info["frames"].split(":"))
        ds = ds.subset(range(a, b), range(a, b), name=f"{ds.name}/frames{a}-{b}", meta={"frames": [a, b]})
    loop = LoopClosureConfig(sequence=[int(x) for x in args.sequence.split(",") if x], seq_method=args.seq_method,
                             target_precision=args.target_precision, seq_centre=args.seq_centre,
                             velocities=[float(v) for v in args.velocities.split(",")] if args.velocities else None)
    check_loop_closure(loop, ds)
    entries = {}
    for v in info["variants"]:
        path = args.folder / f"S_{v.replace('+', '_')}.npy"
        sim = check_similarity(np.load(path), f"similarity {path}")
        t0 = time.perf_counter()
        preds, sims = top_k(sim, 100)
        scores = score_ranking(preds, ds.positives, ns_within(preds.shape[1]), ds.db_group_size, n_boot=args.bootstrap, seed=0)
        pr = ranking_pr(scores.ranks, sims[:, 0], ds.positives, loop.precision_at_recalls, loop.target_precision)
        entry = writer.variant_entry(
            dataset=ds.name, variant=v, method="mrnetvlad", recalls=scores.recalls, intervals=scores.intervals,
            num_queries=ds.num_queries, num_database=ds.num_database, descriptor_dim=info["descriptor_dim"][v],
            index={"index": "exact top-100 of the similarity matrix", "k": 100}, predictions_file=None,
            config={**info, "bootstrap": args.bootstrap, "seed": 0, "search_seconds": round(time.perf_counter() - t0, 2)},
            fingerprint=info["fingerprints"][v], pr=pr)
        entry.update(loop_closure_fields(ds, v, None, None, loop, 100, args.bootstrap, 0, None, True, similarity=sim))
        entries[v] = entry
        print(v, "R@1", round(entry["recalls"]["1"], 4), "AUC", round(entry["auc_pr"], 4),
              {n: round(s["recalls"]["1"], 4) for n, s in entry.get("sequence", {}).items()}, flush=True)
    body = next(iter(entries.values())) if len(entries) == 1 else {"variants": entries, "config": info}
    writer.write_results(args.json, body)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except MRNetVLADError as err:  # one line and exit 2, as the CLI's
        print(f"loop_closure_score: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
