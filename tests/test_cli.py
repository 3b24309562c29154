"""`python -m msf3d_minimal COMMAND`: dispatch and --help of every command."""

from __future__ import annotations

import subprocess
import sys

import pytest
from conftest import ROOT

from msf3d_minimal.__main__ import COMMANDS, main


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "usage:" in out and "--" in out  # argparse help with options


def test_top_level_help_lists_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for command in ("demo", "predict", "train", "evaluate", "generate-data"):
        assert command in out


def test_no_command_and_unknown_command_fail(capsys):
    assert main([]) == 2
    assert main(["nope"]) == 2
    assert "unknown command 'nope'" in capsys.readouterr().err


def test_delegation_reaches_the_owning_modules():
    import msf3d_minimal.data.synthetic as synthetic
    import msf3d_minimal.eval.__main__ as evaluate

    assert COMMANDS["evaluate"][0] == evaluate.__name__ and callable(evaluate.main)
    assert COMMANDS["generate-data"][0] == synthetic.__name__ and callable(synthetic.main)


def test_module_entry_point_runs():
    r = subprocess.run(
        [sys.executable, "-m", "msf3d_minimal", "train", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "--resume" in r.stdout and "--init-from" in r.stdout
