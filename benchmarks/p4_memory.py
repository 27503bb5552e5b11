"""P4: peak RSS of evaluating a 100k x 4096 float32 database with 10k queries (<= 2.5 GB).

The evaluation runs in a fresh process (``python -m benchmarks.p4_memory N_DB,N_Q,DIM``, which
prints one JSON line) that reads its own peak RSS (``VmHWM``, see :func:`peak_rss_bytes`).
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.timing import Context, Sizes, entry
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.evaluation.recall import recall_at_n
from mrnetvlad.retrieval.search import search_with_info

ID = "P4"
TARGETS = {"P4": ("<=", 2.5)}
#: the folder holding the ``benchmarks`` package: the child process runs from there
REPO_ROOT = Path(__file__).resolve().parents[1]


def peak_rss_bytes() -> int:
    """This process's peak resident memory: ``VmHWM`` of ``/proc/self/status`` on Linux.

    Not ``ru_maxrss``: Linux carries it across ``fork`` + ``exec``, so a child started from a
    2.5 GB benchmark process reports at least 2.5 GB whatever it allocates itself. ``VmHWM``
    belongs to the process's own address space. Elsewhere ``ru_maxrss`` (bytes on macOS).
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024  # kB
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024


def child(n_db: int, n_q: int, dim: int) -> dict:
    """Evaluate synthetic unit vectors the way ``evaluate`` does; report peak RSS."""
    rng = np.random.default_rng(0)
    base_rss = peak_rss_bytes()
    database = np.empty((n_db, dim), dtype=np.float32)
    for s in range(0, n_db, 8192):
        chunk = rng.standard_normal((min(8192, n_db - s), dim), dtype=np.float32)
        database[s : s + len(chunk)] = chunk / np.linalg.norm(chunk, axis=1, keepdims=True)
    truth = rng.integers(0, n_db, n_q)
    queries = database[truth]  # a copy; perturbed in place, block by block (no full-size temporaries)
    for s in range(0, n_q, 8192):
        queries[s : s + 8192] += 0.05 * rng.standard_normal((min(8192, n_q - s), dim), dtype=np.float32)
    start = time.perf_counter()
    _, idx, info = search_with_info(database, queries, k=100)
    rec = recall_at_n(idx, [np.array([t]) for t in truth], ns=(1, 5, 10))
    peak = peak_rss_bytes()
    return {"peak_rss_bytes": peak, "rss_after_imports_bytes": base_rss, "method": "VmHWM",
            "matrix_bytes": database.nbytes + queries.nbytes, "search_s": time.perf_counter() - start,
            "recall": rec, "index": info["factory"]}


def run(sizes: Sizes, ctx: Context) -> list[dict]:
    """P4: peak RSS of the evaluation path on a synthetic database, in a fresh process."""
    cmd = [sys.executable, "-m", "benchmarks.p4_memory", f"{sizes.p4_database},{sizes.p4_queries},{sizes.p4_dim}"]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False, cwd=REPO_ROOT)
    if res.returncode != 0:
        raise RuntimeError(f"P4 child failed: {res.stderr.strip().splitlines()[-1:]}")
    data = json.loads(res.stdout.strip().splitlines()[-1])
    scale = sizes.p4_database * sizes.p4_dim / (100_000 * 4096)
    return [entry("P4", TARGETS["P4"], f"peak RSS, {sizes.p4_database}x{sizes.p4_dim} db, {sizes.p4_queries} queries",
                  data["peak_rss_bytes"] / 1e9, "GB", reduced_sizes=scale < 1, **data)]


def main(argv: list[str]) -> int:
    """The child: ``N_DB,N_Q,DIM`` -> one JSON line on stdout."""
    try:
        n_db, n_q, dim = (int(v) for v in argv[0].split(","))
    except (IndexError, ValueError):
        err = MRNetVLADError(f"expected N_DB,N_Q,DIM (three integers), got {' '.join(argv) or 'nothing'}")
        print(f"python -m benchmarks.p4_memory: error: {err}", file=sys.stderr)
        return err.exit_code
    print(json.dumps(child(n_db, n_q, dim)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
