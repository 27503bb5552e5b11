"""The command line: subcommands, help, error lines and exit codes."""

from __future__ import annotations

import subprocess
import sys

import pytest

from mrnetvlad.cli.main import COMMAND_MODULES, build_parser, main


def test_every_subcommand_has_help():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    names = set(sub.choices)
    assert {"demo", "extract", "evaluate"} <= names
    assert len(names) >= len(COMMAND_MODULES)
    for name, p in sub.choices.items():
        assert p.format_help().startswith("usage: mrnetvlad " + name)


def test_user_error_is_one_line_exit_2(tmp_path, capsys):
    code = main(["extract", str(tmp_path / "nope"), "--out", str(tmp_path / "f.h5"), "--weights", "random"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err[-1].startswith("mrnetvlad extract: error: image folder") and "no such directory" in err[-1]
    assert "Traceback" not in "\n".join(err)
    assert not (tmp_path / "f.h5").exists()


@pytest.mark.parametrize("resize", ["640by480", "0x10", "x"])
def test_malformed_resize(tmp_path, capsys, resize):
    (tmp_path / "imgs").mkdir()
    code = main(["extract", str(tmp_path / "imgs"), "--out", str(tmp_path / "f.h5"), "--resize", resize, "--weights", "random"])
    assert code == 2 and "resize" in capsys.readouterr().err


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "mrnetvlad.cli.main", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.startswith("mrnetvlad ")


def test_index_param_values_and_errors(capsys):
    from mrnetvlad.cli.evaluate import parse_index_param

    assert parse_index_param("nprobe=128") == ("nprobe", 128)
    assert parse_index_param("k_factor=1.5") == ("k_factor", 1.5)
    assert parse_index_param("refine=SQ8") == ("refine", "SQ8")
    with pytest.raises(SystemExit) as exit_info:  # argparse's own one-line usage error
        main(["evaluate", "--dataset", "corridor", "--index-param", "nprobe"])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert exit_info.value.code == 2
    assert err == "mrnetvlad evaluate: error: argument --index-param: expected KEY=VALUE (e.g. nprobe=128), got 'nprobe'"
