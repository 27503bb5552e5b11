"""Markdown table of single-frame vs sequence-matching results (``docs/loop_closure.md``).

Usage: ``python scripts/loop_closure_table.py outputs/lc/br.json outputs/lc/hog.json ...``: one
row per variant and matching mode: R@1 with its bootstrap 95% interval, R@5, AUC of the
precision-recall curve, recall at 100% precision (percent), queries x database.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def label(seq: dict) -> str:
    """``seqslam L=20``, with the velocities when not the default three and ``centred`` when so."""
    text = f"{seq['method']} L={seq['length']}"
    if seq["method"] == "seqslam" and seq.get("velocities") not in (None, [0.8, 1.0, 1.25]):
        text += " v=" + ",".join(f"{v:g}" for v in seq["velocities"])
    return text + (", centred" if seq.get("centred") else "")


def rows(path: Path) -> list[str]:
    doc = json.loads(path.read_text())
    entries = doc["variants"] if "variants" in doc else {doc["variant"]: doc}
    out = []
    for v, e in entries.items():
        name = "HOG" if e.get("method") == "hog" else v
        modes = [("single frame", e), *((label(s), s) for s in (e.get("sequence") or {}).values())]
        for mode, s in modes:
            ci = s["intervals"].get("1")
            ci_txt = f" [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]" if ci else ""
            out.append(f"| {name} | {mode} | {100 * s['recalls']['1']:.1f}{ci_txt} | {100 * s['recalls'].get('5', float('nan')):.1f} "
                       f"| {s['auc_pr']:.3f} | {100 * s['recall_at_100_precision']:.1f} | {e['num_queries']} x {e['num_database']} |")
    return out


def main(argv: list[str]) -> int:
    print("| descriptor | matching | R@1 [95% CI] | R@5 | AUC (PR) | R@100P | queries x database |")
    print("|---|---|---|---|---|---|---|")
    for p in argv:
        print("\n".join(rows(Path(p))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
