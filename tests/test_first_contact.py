"""What a new user meets first: small images, table specs, logs without a terminal, the demo's
match grid, missing optional extras.

Every run here is tiny (random VGG-16 weights, 80x64 images); the Corridor runs at its native
160x120 are in the README (measured with the commands there).
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from PIL import Image

from mrnetvlad.cli.main import progress_bars
from test_bad_inputs import error_line, run_cli

SMALL = (80, 64)  # W, H: levels 5..10 of the default 1-10 pyramid give empty conv5_3 maps


def _images(folder: Path, n: int, seed: int = 0, size: tuple[int, int] = SMALL) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        Image.fromarray(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)).save(folder / f"{i:02d}.png")
    return folder


def _vprbench(folder: Path, n: int = 6) -> Path:
    _images(folder / "query", n, seed=1)
    _images(folder / "ref", n, seed=2)
    gt = np.empty((n, 2), dtype=object)
    for i in range(n):
        gt[i, 0], gt[i, 1] = i, [i]
    np.save(folder / "ground_truth_new.npy", gt, allow_pickle=True)
    return folder


def _left_out(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if "left out at" in r.getMessage()]


# -- BR never needs the pyramid ----------------------------------------------------------------
def test_br_extract_at_native_size_with_the_default_pyramid(tmp_path: Path, caplog) -> None:
    images = _images(tmp_path / "images", 6)
    out = tmp_path / "feats.h5"
    with caplog.at_level(logging.WARNING, logger="mrnetvlad"):
        code, _, err = run_cli(["extract", str(images), "--out", str(out), "--variant", "BR", "--resize", "none",
                                "--weights", "random"])
    assert code == 0, err
    warned = _left_out(caplog)
    assert len(warned) == 1, warned  # once, however many batches
    assert "scales 1-10: levels 5-10 left out at 80x64" in warned[0] and "using 1-4" in warned[0]
    with h5py.File(out, "r") as fh:
        assert len(fh) == 6 and fh["00.png/global_descriptor"].shape == (64 * 512,)


def test_br_mlr_that_does_not_fit_is_one_line_naming_fixes_of_extract(tmp_path: Path) -> None:
    images = _images(tmp_path / "images", 6)
    code, _, err = run_cli(["extract", str(images), "--out", str(tmp_path / "f.h5"), "--variant", "BR+MLR",
                            "--resize", "none", "--weights", "random"])
    line = error_line(err)
    assert code == 2 and line.startswith("mrnetvlad extract: error: ")
    assert "80x64 is too small for pyramid level 5" in line and "--resize" in line and "--scales" in line
    assert not (tmp_path / "f.h5").exists()


def test_demo_at_native_size_records_the_levels_left_out(tmp_path: Path, caplog) -> None:
    from mrnetvlad.pipelines.demo import main

    data = _vprbench(tmp_path / "corridor")
    with caplog.at_level(logging.WARNING, logger="mrnetvlad"):
        res = main({"resize": "none", "weights": "random", "grid_queries": 4}, data=data, out=tmp_path / "out",
                   progress=False)
    assert res["skipped_levels"] == {"80x64": ["5", "6", "7", "8", "9", "10"]}
    assert res["variants"]["BR+MLR"]["config"]["skipped_levels"] == res["skipped_levels"]
    assert set(res["variants"]) == {"BR", "BR+MLR", "BR+SPC"}
    assert len(_left_out(caplog)) == 1
    assert json.loads((tmp_path / "out" / "results.json").read_text())["skipped_levels"] == res["skipped_levels"]
    assert (tmp_path / "out" / "matches.png").stat().st_size > 0


# -- matches.png -------------------------------------------------------------------------------
def test_grid_shows_failures_first_then_spread_correct_queries() -> None:
    from mrnetvlad.pipelines.demo import grid_queries

    correct = [True] * 20
    for i in (3, 11, 17):
        correct[i] = False
    picks = grid_queries(correct, 8)
    assert picks[:3] == [3, 11, 17]
    assert len(picks) == 8 and all(correct[i] for i in picks[3:]) and picks[3] == 0 and picks[-1] == 19
    assert grid_queries([False] * 10, 4) == [0, 1, 2, 9]  # failures first: half the rows, then spread
    assert grid_queries([True] * 5, 8) == [0, 1, 2, 3, 4]


def test_grid_captions_each_match_with_name_and_similarity(tmp_path: Path, monkeypatch) -> None:
    from mrnetvlad.evaluation import plots
    from mrnetvlad.pipelines import demo
    from mrnetvlad.pipelines.score import VariantRun

    seen = {}
    monkeypatch.setattr(plots, "plot_qualitative_grid", lambda *a, **kw: seen.update(args=a, kw=kw))

    class Data:
        queries = [Path(f"q{i}.png") for i in range(3)]
        database = [Path(f"db{i}.png") for i in range(3)]
        positives = [np.array([0]), np.array([1]), np.array([2])]
        num_queries = 3

    preds = np.array([[0, 1, 2], [2, 1, 0], [2, 0, 1]])
    sims = np.array([[0.9, 0.5, 0.1], [0.8, 0.7, 0.2], [0.6, 0.3, 0.2]], dtype=np.float32)
    run = VariantRun("BR+SPC", {}, {}, preds, sims, {}, 8)
    demo.draw_matches(Data(), run, tmp_path / "m.png", num_queries=2)
    queries, retrieved, correct, _ = seen["args"]
    assert queries == [Path("q1.png"), Path("q0.png")]  # the failure (query 1) first
    assert seen["kw"]["match_titles"][0] == ["db2.png 0.800", "db1.png 0.700", "db0.png 0.200"]
    assert correct[0] == [False, True, False] and retrieved[1][0] == Path("db0.png")
    assert "BR+SPC" in seen["kw"]["title"] and "(failure)" in seen["kw"]["query_titles"][0]


def test_demo_refuses_a_grid_variant_it_does_not_evaluate(tmp_path: Path) -> None:
    from mrnetvlad.errors import MRNetVLADError
    from mrnetvlad.pipelines.demo import main

    with pytest.raises(MRNetVLADError, match="grid_variant: 'BR\\+SPC' is not one of the variants evaluated"):
        main({"variants": ["BR"], "grid_variant": "BR+SPC"}, data=tmp_path, out=tmp_path / "out")
    # refused before it printed its settings, loaded weights and ran k-means
    for resize, msg in (("64by48", "is not WIDTHxHEIGHT"), ("10x10", "too small for pyramid level 1")):
        with pytest.raises(MRNetVLADError, match=msg):
            main({"resize": resize}, data=tmp_path, out=tmp_path / "out")
    assert not (tmp_path / "out").exists()


# -- table ---------------------------------------------------------------------------------------
def test_table_takes_specs_with_commas(tmp_path: Path) -> None:
    q, db = _images(tmp_path / "q", 3, seed=1), _images(tmp_path / "db", 3, seed=2)
    spec = f"traverses:{q},{db}"
    out = tmp_path / "out"
    code, _, err = run_cli(["table", "--dataset", spec, "--methods", "hog", "--resize", f"{spec}=40x32",
                            "--bootstrap", "10", "--out", str(out)])
    assert code == 0, err
    cells = json.loads((out / "table.json").read_text())["cells"]
    assert list(cells) == [spec] and cells[spec]["HOG"]["num_queries"] == 3
    assert cells[spec]["HOG"]["config"]["resize"] == "40x32"  # the key written as the spec was used


def test_table_refuses_a_comma_list_that_cuts_a_spec(tmp_path: Path) -> None:
    code, _, err = run_cli(["table", "--datasets", "utm:/a,/b", "--methods", "hog", "--out", str(tmp_path / "o")])
    line = error_line(err)
    assert code == 2 and "cuts the spec 'utm:/a'" in line and "--dataset SPEC" in line
    assert not (tmp_path / "o").exists()


def test_table_refuses_resize_and_subsample_keys_of_no_dataset(tmp_path: Path) -> None:
    for flag in ("--resize", "--subsample"):
        value = "nordland64=100x50" if flag == "--resize" else "nordland64=4"
        code, _, err = run_cli(["table", "--datasets", "corridor", "--methods", "hog", flag, value,
                                "--out", str(tmp_path / "o")])
        line = error_line(err)
        assert code == 2 and f"{flag} nordland64=" in line and "not a dataset of this run (datasets: corridor)" in line


# -- logs without a terminal -----------------------------------------------------------------
def test_no_bars_or_escape_codes_when_stderr_is_not_a_terminal(tmp_path: Path) -> None:
    images = _images(tmp_path / "images", 6, size=(64, 48))
    proc = subprocess.run([sys.executable, "-m", "mrnetvlad.cli.main", "extract", str(images), "--out",
                           str(tmp_path / "f.h5"), "--weights", "random", "--scales", "1,2", "--resize", "64x48",
                           "--batch-size", "2"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "vocabulary:" in proc.stderr  # the log lines are there
    assert "\r" not in proc.stderr and "\x1b" not in proc.stderr and "%|" not in proc.stderr


def test_bars_are_patched_only_inside_the_command(tmp_path: Path) -> None:
    from tqdm import std, tqdm

    before = vars(std.tqdm)["__init__"]
    with progress_bars(terminal=False):
        assert tqdm(range(3), disable=False).disable
    assert vars(std.tqdm)["__init__"] is before
    assert not tqdm(range(3), disable=False, file=open(tmp_path / "log", "w")).disable


def test_open_bars_are_closed_before_an_error_on_a_terminal(tmp_path: Path) -> None:
    from tqdm import tqdm

    from mrnetvlad.errors import MRNetVLADError

    with open(tmp_path / "tty", "w") as fh, pytest.raises(MRNetVLADError):
        with progress_bars(terminal=True):
            bar = tqdm(total=10, file=fh, leave=False)
            bar.update(3)
            raise MRNetVLADError("boom")
    assert bar.disable  # closed: the error line then starts a line of its own
    assert bar not in getattr(tqdm, "_instances", set())


# -- optional extras -----------------------------------------------------------------------------
def test_missing_opencv_is_one_line_before_any_work(tmp_path: Path, monkeypatch) -> None:
    from mrnetvlad.pipelines import methods

    monkeypatch.setitem(sys.modules, "cv2", None)  # `import cv2` now raises ImportError
    calls = []
    monkeypatch.setattr(methods, "load_arrays", lambda *a, **kw: calls.append(a) or [])
    data = _vprbench(tmp_path / "vpr", 3)
    code, _, err = run_cli(["evaluate", "--method", "densevlad", "--dataset", f"vprbench:{data}",
                            "--json", str(tmp_path / "r.json")])
    line = error_line(err)
    assert code == 2 and "Traceback" not in err
    assert line == ("mrnetvlad evaluate: error: method 'densevlad' needs opencv-python-headless (module cv2), "
                    "which is not installed: pip install 'mrnetvlad[baselines]'")
    assert not calls and not (tmp_path / "r.json").exists()


def test_installed_extras_pass_the_check() -> None:
    from mrnetvlad.baselines import BASELINES, check_requirements

    pytest.importorskip("cv2")
    pytest.importorskip("skimage")
    for name in BASELINES:
        check_requirements(name)
    assert BASELINES["densevlad"].requires == ("cv2",) and BASELINES["gem"].requires == ()


# -- the generated bad-input document ----------------------------------------------------------
def test_bad_inputs_document_is_only_the_table() -> None:
    import test_bad_inputs as T

    text = (Path(__file__).resolve().parents[1] / "docs" / "bad_inputs.md").read_text()
    assert text.startswith("# Bad inputs and the exact message each gives\n")
    assert "wrote " not in text
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and not ln.startswith("| row ")]
    assert [r.split(" | ")[0][2:] for r in rows] == [c.id for c in T.CASES]
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert f"no partial output — {len(T.CASES)} cases, each a" in readme  # it said 32 when there were 81
