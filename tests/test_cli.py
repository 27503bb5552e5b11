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
