"""``evaluate``'s loop-closure flags (``pipelines.loop_closure.LoopClosureConfig``)."""

from __future__ import annotations

import argparse

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.sequence import SEQUENCE_METHODS
from mrnetvlad.pipelines.loop_closure import LoopClosureConfig

# the defaults shown in --help (the flags default to None: a flag not given leaves a --config's value)
_LOOP = LoopClosureConfig()


def add_loop_closure_args(p: argparse.ArgumentParser) -> None:
    """Add the flags; their dests are ``LoopClosureConfig`` fields."""
    g = p.add_argument_group("loop closure", "precision-recall, accept threshold and sequence matching")
    g.add_argument("--target-precision", type=float, default=None, metavar="P",
                   help="report the similarity threshold reaching precision P in (0, 1] on this data, and the "
                   "recall there")
    g.add_argument("--multi-match", action="store_true", default=None,
                   help="also the multi-match precision-recall over every (query, database) pair")
    g.add_argument("--save-similarity", default=None, metavar="S.npy",
                   help="write the queries x database similarity matrix (float32; several variants: S.VARIANT.npy)")
    g.add_argument("--max-similarity-bytes", type=int, default=None,
                   help=f"the largest similarity matrix computed or written (bytes; default {_LOOP.max_similarity_bytes})")
    g.add_argument("--sequence", default=None, metavar="L[,L2,...]",
                   help="sequence matching of L ordered frames (traverse datasets); several lengths: one run")
    g.add_argument("--seq-method", default=None,
                   help="; ".join(f"{m.name}: {m.help}" for m in SEQUENCE_METHODS.values()) + f" (default {_LOOP.seq_method})")
    g.add_argument("--velocities", default=None, metavar="V[,V2,...]",
                   help="database frames per query frame tried by the sequence search (default: the method's)")
    g.add_argument("--seq-window", type=int, default=None,
                   help=f"seqslam contrast enhancement: database frames on each side (default {_LOOP.seq_window})")
    g.add_argument("--seq-centre", action="store_true", default=None,
                   help="centre each database frame's similarities on their mean over the query traverse "
                   "before the sequence search (= query descriptors centred on the traverse mean; offline)")


def _numbers(text: str, kind: type, flag: str) -> list:
    parts = [t.strip() for t in str(text).split(",")]
    if not any(parts):
        return []
    try:
        return [kind(t) for t in parts]
    except ValueError:
        raise MRNetVLADError(f"{flag}: {text!r} is not a comma-separated list of {kind.__name__} numbers") from None


def parse_loop_closure_args(args: argparse.Namespace) -> None:
    """Turn the comma-separated flags into lists (one error line when they are not numbers)."""
    if getattr(args, "sequence", None) is not None:
        args.sequence = _numbers(args.sequence, int, "--sequence")
        if not args.sequence:
            raise MRNetVLADError("--sequence: empty, expected a length such as 10 or 10,20")
    if getattr(args, "velocities", None) is not None:
        args.velocities = _numbers(args.velocities, float, "--velocities")
