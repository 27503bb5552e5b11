"""The suite's command line and its run: the targets P1..P12, one module each."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from types import ModuleType

import torch

from benchmarks import (
    p1_aggregation,
    p2_multires,
    p3_extract,
    p4_memory,
    p5_index,
    p6_cache,
    p7_peak,
    p8_bf16,
    p9_int8,
    p10_maps,
    p11_sequence,
    p12_rerank,
    timing,
)
from benchmarks.timing import SIZES, Context, Sizes
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.retrieval.search import parse_index_spec

PROG = "python -m benchmarks"
#: target id -> its module (each has ``ID``, ``TARGETS`` and ``run(sizes, ctx) -> list[dict]``)
MODULES: dict[str, ModuleType] = {
    m.ID: m for m in (p1_aggregation, p2_multires, p3_extract, p4_memory, p5_index, p6_cache, p7_peak, p8_bf16,
                      p9_int8, p10_maps, p11_sequence, p12_rerank)
}


def parse_only(text: str | None) -> list[str] | None:
    """``"p1, P3"`` -> ``["P1", "P3"]``; None for every target."""
    if not text:
        return None
    only = [s.strip().upper() for s in text.split(",") if s.strip()]
    unknown = [s for s in only if s not in MODULES]
    if unknown or not only:
        raise MRNetVLADError(f"--only '{text}': expected a comma-separated subset of {','.join(MODULES)}")
    return only


def parse_device(name: str | None) -> torch.device:
    """The device to run on: ``name``, else cuda when present, else cpu."""
    if name is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise MRNetVLADError(f"--device '{name}': expected cpu or cuda[:N]") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise MRNetVLADError(f"--device '{name}': no CUDA device is available (use cpu)")
    return device


def run(sizes: Sizes, ctx: Context, only: list[str] | None = None) -> dict:
    """Run the suite (or the ``only`` targets: P1..P6, P10) and return the JSON document."""
    start = time.perf_counter()
    results: list[dict] = []
    durations: dict[str, float] = {}
    with timing.quiet():
        for name, module in MODULES.items():
            if only and name not in only:
                continue
            t0 = time.perf_counter()
            results.extend(module.run(sizes, ctx))
            durations[name] = time.perf_counter() - t0
            print(f"[bench] {name} done in {durations[name]:.1f} s", file=sys.stderr, flush=True)
    return {
        "mode": sizes.mode,
        "reduced_sizes": sizes.mode != "full",
        "bf16": ctx.bf16,
        "machine": timing.machine_info(ctx.device),
        "sizes": dataclasses.asdict(sizes),
        "results": results,
        "durations_s": durations,
        "elapsed_s": time.perf_counter() - start,
    }


def build_parser() -> argparse.ArgumentParser:
    """The suite's options."""
    parser = argparse.ArgumentParser(prog=PROG, description="Performance suite of mrnetvlad: targets "
                                     f"{', '.join(MODULES)}, each a ratio timed side by side in one run.")
    parser.add_argument("--quick", action="store_true", help="smaller sizes (<= 3 min on 2 cores); says so")
    parser.add_argument("--smoke", action="store_true", help="smallest sizes (CI smoke test; figures meaningless)")
    parser.add_argument("--json", type=Path, default=None, help="write the results JSON here")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast for the encoder timings")
    parser.add_argument("--only", default=None, help=f"comma-separated subset of {','.join(MODULES)}, e.g. P1,P2")
    parser.add_argument("--repeats", type=int, default=None, help="override the number of timed repeats")
    parser.add_argument("--weights", default="auto", help="encoder weights for P5 (auto or random)")
    parser.add_argument("--p5-whiten", action="store_true", help="P5 on PCA-whitened descriptors (default: plain PCA)")
    parser.add_argument("--p5-index", action="append", default=None, metavar="NAME[@KEY=VALUE;...]",
                        help="P5 index to time against exact search, repeatable; the first is scored "
                        "(default: ivfpq-refine), e.g. 'ivfpq-refine@nprobe=48;refine=SQ8'")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; a user error is one line on stderr and exit code 2."""
    args = build_parser().parse_args(argv)
    try:
        return _main(args)
    except MRNetVLADError as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return err.exit_code


def _main(args: argparse.Namespace) -> int:
    only = parse_only(args.only)
    device = parse_device(args.device)
    if args.repeats is not None and args.repeats < 1:
        raise MRNetVLADError(f"--repeats {args.repeats}: expected a positive integer")
    sizes = SIZES["smoke" if args.smoke else "quick" if args.quick else "full"]
    changes: dict = {"p5_whiten": args.p5_whiten}
    if args.repeats:
        changes["repeats"] = args.repeats
    if args.p5_index:
        for spec in args.p5_index:
            parse_index_spec(spec)  # a malformed spec fails here, before any work
        changes["p5_indices"] = list(args.p5_index)
    sizes = dataclasses.replace(sizes, **changes)
    ctx = Context(device=device, bf16=args.bf16, weights=args.weights, warmup=not args.smoke)
    doc = run(sizes, ctx, only=only)
    if doc["reduced_sizes"]:
        print(f"NOTE: {sizes.mode} mode uses reduced sizes (see 'sizes' in the JSON); targets are for the full run.")
    print(timing.format_table(doc["results"]))
    print(f"machine: {doc['machine']['cpu']}, {doc['machine']['cores']} cores, torch {doc['machine']['torch']}, "
          f"device {doc['machine']['device']}; elapsed {doc['elapsed_s']:.0f} s")
    if args.json:
        timing.write_results(args.json, doc)
    return 0
