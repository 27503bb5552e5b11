"""``mrnetvlad recall FILE [--json OUT]``: score saved predictions or a paper result file."""

from __future__ import annotations

import argparse

from mrnetvlad.cli.common import output_file
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.recall import DEFAULT_NS


def parse_ns(text: str | None) -> list[int] | None:
    """``"1,5,10"`` -> ``[1, 5, 10]``; ``"1-100"`` -> ``[1, ..., 100]``; None stays None (each
    run's own: the defaults its predictions reach)."""
    if text is None:
        return None
    out: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:  # said "expected N values >= 1"
                    raise MRNetVLADError(f"--ns '{text}': range {part} goes down; expected LOW-HIGH, e.g. 1-100")
                out.extend(range(lo, hi + 1))
            elif part:
                out.append(int(part))
    except ValueError as err:
        raise MRNetVLADError(f"--ns '{text}': expected integers like 1,5,10 or 1-100") from err
    if not out or min(out) < 1:
        raise MRNetVLADError(f"--ns '{text}': expected N values >= 1")
    return out


def at_least(low: int):
    """An argparse type: an integer >= ``low`` (``--bootstrap -5`` was taken as 0)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected >= {low}, got {value}")
        return value

    return parse


def add_scoring_args(p: argparse.ArgumentParser, min_bootstrap: int = 0) -> None:
    """--ns, --bootstrap (at least ``min_bootstrap``), --seed."""
    p.add_argument("--ns", default=None,
                   help="N values, e.g. 1,5,10 or 1-100 (default: those of "
                   f"{','.join(str(n) for n in DEFAULT_NS)} the predictions reach)")
    p.add_argument("--bootstrap", type=at_least(min_bootstrap), default=10000,
                   help="bootstrap resamples for the 95%% intervals" + (" (0: none)" if min_bootstrap == 0 else ""))
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")


def register(sub) -> None:
    p = sub.add_parser(
        "recall", help="Recall@N of saved predictions or of a paper result file",
        description="Recompute Recall@N (with bootstrap 95% intervals) from a results JSON and "
        "its predictions, or from one of the paper's released *_recall.json files. "
        "FILE#VARIANT picks one variant of a multi-variant results file.",
    )
    p.add_argument("file", help="results JSON (ours or the paper's *_recall.json)")
    p.add_argument("--json", type=output_file, default=None, help="write the scores to this JSON file")
    add_scoring_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.pipelines.score import recall_file

    table, _ = recall_file(args.file, args.json, parse_ns(args.ns), args.bootstrap, args.seed)
    print(table)
    if args.json:
        print(f"wrote {args.json}")
    return 0
