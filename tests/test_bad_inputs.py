"""The bad-input table: every row a CLI run that must fail cleanly (or work, where documented).

Each error row runs ``mrnetvlad.cli.main.main([...])`` in-process and checks: exit code 2, one
line on stderr of the form ``mrnetvlad CMD: error: ...`` naming the file or field (the
``expect`` substrings), no traceback, and no file left behind in the row's output folder (no
output file, no temporary file, no ``OUT.parts/`` folder). Working rows (non-image file skipped,
RGBA / greyscale / palette / 16-bit PNG converted to RGB) check the descriptors instead.

The rows are :data:`bad_input_cases.CASES`; ``scripts/bad_inputs_table.py`` runs them through
:func:`run_case` and prints ``docs/bad_inputs.md`` from the real messages.
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from bad_input_cases import CASES
from bad_input_rows import scales_row
from bad_input_world import MODEL, SIZE, Case, World, build_world, save_png
from mrnetvlad.cli.main import main

__all__ = ["CASES", "SIZE", "build_world", "error_line", "run_case", "run_cli", "save_png"]


# -- running a row -----------------------------------------------------------------------------
def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """``main(argv)`` in-process: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse usage errors
            code = exc.code if isinstance(exc.code, int) else 2
    return code, out.getvalue(), err.getvalue()


def error_line(stderr: str) -> str:
    """The error line (tqdm bars share stderr and end with carriage returns)."""
    lines = [ln.split("\r")[-1] for ln in stderr.splitlines()]
    errs = [ln for ln in lines if ": error: " in ln]
    return errs[-1] if errs else ""


def snapshot(folder: Path) -> dict[str, int]:
    return {p.relative_to(folder).as_posix(): p.stat().st_size for p in folder.rglob("*") if p.is_file()}


def run_case(case: Case, world: World, folder: Path) -> tuple[int, str, str]:
    folder.mkdir(parents=True, exist_ok=True)
    argv = case.build(world, folder)
    before = snapshot(folder)
    before_bytes = {k: (folder / k).read_bytes() for k in case.keep}
    code, out, err = run_cli(argv)
    if case.works:
        assert code == 0, err
        assert "Traceback" not in err
        leftovers = [p.name for p in folder.rglob("*") if p.name.endswith((".tmp", ".parts")) or ".parts" in p.parts]
        assert not leftovers, leftovers
        return code, out, err
    line = error_line(err)
    assert code == 2, f"exit {code}, stderr: {err[-2000:]}"
    assert "Traceback" not in err
    assert line.startswith(f"mrnetvlad {argv[0]}: error: "), err[-2000:]
    for sub in case.expect:
        assert sub in line, f"{sub!r} not in {line!r}"
    after = snapshot(folder)
    assert after == before, f"files left behind: {sorted(set(after) - set(before))}"
    assert not [p for p in folder.rglob("*") if p.is_dir() and p.name.endswith(".parts")]
    for k, data in before_bytes.items():
        assert (folder / k).read_bytes() == data, f"{k} was modified"
    return code, out, line


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    return build_world(tmp_path_factory.mktemp("bad_inputs"))


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, world: World, tmp_path: Path) -> None:
    try:
        run_case(case, world, tmp_path / case.id)
    finally:
        for p in tmp_path.rglob("readonly"):
            p.chmod(0o700)
    if case.works and case.check is not None:
        case.check(world, tmp_path / case.id)


def test_table_has_enough_rows() -> None:
    assert len(CASES) >= 20
    assert len({c.id for c in CASES}) == len(CASES)


def test_debug_shows_traceback(world: World, tmp_path: Path) -> None:
    """--debug re-raises the error (full traceback for bug reports)."""
    from mrnetvlad.errors import MRNetVLADError

    with pytest.raises(MRNetVLADError, match="scales"):
        main(["--debug", *scales_row("0")(world, tmp_path)])


def test_subprocess_one_line_no_traceback(world: World, tmp_path: Path) -> None:
    """The real process: exit 2, a single stderr line, no traceback."""
    argv = scales_row("1,1")(world, tmp_path)
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run([sys.executable, "-m", "mrnetvlad.cli.main", *argv], capture_output=True, text=True,
                          env=env, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert lines == ["mrnetvlad extract: error: scales: factor 1 appears twice"], proc.stderr
    assert not list(tmp_path.iterdir())


def test_seed_gives_identical_files(world: World, tmp_path: Path) -> None:
    """Two extract runs with the same --seed (random weights, vocabulary fitted) give identical datasets."""
    outs = []
    images = tmp_path / "images"
    for i in range(6):  # 6 x 14 conv5_3 features >= the 64 k-means centres
        save_png(images / f"{i:02d}.png", 50 + i)
    for run in ("a", "b"):
        out = tmp_path / run / "feats.h5"
        code, _, err = run_cli(["extract", str(images), "--out", str(out), "--weights", "random", *MODEL,
                                "--seed", "7"])
        assert code == 0, err
        with h5py.File(out, "r") as fh:
            outs.append({n: fh[f"{n}/global_descriptor"][()] for n in fh})
    assert outs[0].keys() == outs[1].keys() and len(outs[0]) == 6
    for n in outs[0]:
        assert np.array_equal(outs[0][n], outs[1][n])
