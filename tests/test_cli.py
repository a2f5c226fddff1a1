"""Pins the command line: every command is listed and has --help; `python -m guide_bench` runs."""

import subprocess
import sys

from guide_bench.cli import COMMANDS, main


def test_help_lists_every_command(capsys):
    try:
        main(["--help"])
    except SystemExit as e:
        assert e.code == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_each_command_has_help(capsys):
    for name in COMMANDS:
        try:
            main([name, "--help"])
        except SystemExit as e:
            assert e.code == 0
        assert "usage: guide-bench " + name in capsys.readouterr().out


def test_module_entry_point():
    r = subprocess.run([sys.executable, "-m", "guide_bench", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("guide-bench ")
