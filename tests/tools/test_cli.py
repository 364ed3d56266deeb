"""The `hil` command line: one skeleton, one error policy."""

import subprocess
import sys

import pytest

from tools.cli import COMMANDS, build_parser, main


def _names():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return sorted(sub.choices)


def test_every_subcommand_parses_its_help(capsys):
    assert len(_names()) >= len(COMMANDS)          # a module may add several (tools/commands/studies.py)
    for name in _names():
        with pytest.raises(SystemExit) as done:
            main([name, "--help"])
        assert done.value.code == 0
        assert f"usage: hil {name}" in capsys.readouterr().out


def test_an_unknown_controller_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as done:
        main(["bench", "--controller", "mpc9000"])
    assert done.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_a_domain_error_is_one_line_with_status_2_and_debug_shows_the_traceback(tmp_path, capsys):
    missing = tmp_path / "nope.dbc"
    assert main(["dbc-report", "--dbc", str(missing)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hil dbc-report:") and str(missing) in err and "\n" not in err
    assert main(["--debug", "dbc-report", "--dbc", str(missing)]) == 2
    assert "Traceback" in capsys.readouterr().err


def test_the_installed_entry_point_runs_from_the_venv():
    r = subprocess.run([sys.executable, "-m", "tools.cli", "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "solver-bench" in r.stdout
