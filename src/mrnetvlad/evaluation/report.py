"""Plain-text tables of scores, as the commands print them."""

from __future__ import annotations


def format_table(variants: dict[str, dict]) -> str:
    """Recall@N of results entries (``{variant: entry}``): percent, with the R@1 95% interval.

    The N shown are those of 1, 5, 10, 20 that every entry has.
    """
    ns = [n for n in ("1", "5", "10", "20") if all(n in r["recalls"] for r in variants.values())]
    head = f"{'variant':<8} " + " ".join(f"R@{n:<5}" for n in ns) + "  R@1 95% CI"
    lines = [head, "-" * len(head)]
    for v, r in variants.items():
        ci = (r.get("intervals") or {}).get("1")
        ci_txt = f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]" if ci else ""
        lines.append(f"{v:<8} " + " ".join(f"{100 * r['recalls'][n]:<7.1f}" for n in ns) + f" {ci_txt}")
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
