"""Plain-text tables of scores, as the commands print them."""

from __future__ import annotations


def _pr_text(r: dict) -> str:
    auc, r100 = r.get("auc_pr"), r.get("recall_at_100_precision")
    return f"  {auc:<6.3f} {100 * r100:<7.1f}" if auc is not None and r100 is not None else ""


def format_table(variants: dict[str, dict]) -> str:
    """Recall@N of results entries (``{variant: entry}``): percent, with the R@1 95% interval,
    then the area under the precision-recall curve and the recall at 100% precision (percent)
    when the entries have them.

    The N shown are those of 1, 5, 10, 20 that every entry has.
    """
    ns = [n for n in ("1", "5", "10", "20") if all(n in r["recalls"] for r in variants.values())]
    pr = all("auc_pr" in r for r in variants.values())
    head = f"{'variant':<8} " + " ".join(f"R@{n:<5}" for n in ns) + "  R@1 95% CI" + ("    AUC    R@100P" if pr else "")
    lines = [head, "-" * len(head)]
    for v, r in variants.items():
        ci = (r.get("intervals") or {}).get("1")
        ci_txt = f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]" if ci else ""
        lines.append(f"{v:<8} " + " ".join(f"{100 * r['recalls'][n]:<7.1f}" for n in ns) + f" {ci_txt:<13}"
                     + (_pr_text(r) if pr else ""))
    return "\n".join(lines)


def format_loop_closure(variants: dict[str, dict]) -> str:
    """Sequence-matching rows and accept thresholds of results entries ("" when none)."""
    lines = []
    for v, r in variants.items():
        for length, s in (r.get("sequence") or {}).items():
            ci = (s.get("intervals") or {}).get("1")
            ci_txt = f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]" if ci else ""
            centred = ", centred" if s.get("centred") else ""
            lines.append(f"{v} {s['method']} L={length}{centred}: R@1 {100 * s['recalls']['1']:.1f} {ci_txt}  AUC "
                         f"{s['auc_pr']:.3f}  R@100P {100 * s['recall_at_100_precision']:.1f}"
                         f"  ({s['search_seconds']:.2f} s)")
        for what, e in (("single frame", r), *((f"{s['method']} L={n}", s) for n, s in (r.get("sequence") or {}).items())):
            a = e.get("accept_threshold")
            if a:
                score = "similarity" if what == "single frame" else "sequence score"  # --score S for a sequence
                thr = "none reaches it" if a["threshold"] is None else f"accept {score} >= {a['threshold']:.7g}"
                lines.append(f"{v} {what}: precision {a['target_precision']:g}: {thr} (recall {100 * a['recall']:.1f}%, "
                             f"precision {100 * a['precision']:.1f}%)")
        mm = r.get("multi_match")
        if mm:
            lines.append(f"{v} multi-match: AUC {mm['auc_pr']:.3f}  R@100P {100 * mm['recall_at_100_precision']:.1f}")
    return "\n".join(lines)


def format_recall_table(label: str, scored: dict) -> str:
    """One run's Recall@N (percent) with intervals when present, as ``mrnetvlad recall`` prints it.

    ``scored``: ``recalls``, ``num_queries``, optional ``intervals`` (``{"recalls": {N: [lo, hi]}}``)
    and ``matches_stored`` (whether recomputed recalls equal the file's).
    """
    lines = [f"{label}  ({scored['num_queries'] if scored['num_queries'] is not None else '?'} queries)"]
    lines.append(f"{'N':>5}  {'Recall@N':>9}  95% interval")
    ivs = (scored.get("intervals") or {}).get("recalls", {})
    for n, r in scored["recalls"].items():
        iv = ivs.get(n)
        iv_s = f"[{100 * iv[0]:5.1f}, {100 * iv[1]:5.1f}]" if iv else "-"
        lines.append(f"{n:>5}  {100 * r:8.2f}%  {iv_s}")
    m = scored.get("matches_stored")
    if m is not None:
        lines.append("recomputed from predictions: " + ("matches the file's recalls exactly" if m else "DIFFERS from the file's recalls"))
    return "\n".join(lines)


def format_compare_table(cmp: dict) -> str:
    """A paired comparison (``pipelines.score.compare_runs``) as ``mrnetvlad compare`` prints it."""
    conf = int(round(100 * cmp["interval"]["confidence"]))
    lines = [
        f"A: {cmp['a']['label']}  ({cmp['a']['source']})",
        f"B: {cmp['b']['label']}  ({cmp['b']['source']})",
        f"{cmp['num_queries']} paired queries",
        f"{'N':>5}  {'A':>7}  {'B':>7}  {'A-B':>7}  {conf}% paired bootstrap",
    ]
    for n, d in cmp["difference"].items():
        lines.append(
            f"{n:>5}  {100 * cmp['a']['recalls'][n]:6.2f}%  {100 * cmp['b']['recalls'][n]:6.2f}%  "
            f"{100 * d['difference']:+6.2f}  [{100 * d['low']:+6.2f}, {100 * d['high']:+6.2f}]"
        )
    mc = cmp["mcnemar_r1"]
    lines.append(
        f"McNemar exact test on R@1: A-only correct {mc['a_only']}, B-only correct "
        f"{mc['b_only']}, p = {mc['p_value']:.4g}"
    )
    return "\n".join(lines)
