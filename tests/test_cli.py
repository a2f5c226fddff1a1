"""Pins the command line: every command is listed and has --help; `python -m guide_bench` runs."""

import subprocess
import sys

import pytest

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


def test_a_bug_is_an_internal_error_and_bad_input_a_user_error(tmp_path, monkeypatch, capsys):
    """UserError: one line, exit 1; any other exception is reported as a bug of guide-bench (exit 3),
    not as the user's fault; -v raises it with its traceback."""
    import importlib

    from guide_bench.core.errors import EXIT_INTERNAL_ERROR, EXIT_USER_ERROR, UserError

    ev = importlib.import_module("guide_bench.evaluation.evaluate")  # the module, not the function
    argv = ["score", str(tmp_path / "p.pkl"), "--gt", str(tmp_path), "--out", str(tmp_path / "o")]
    (tmp_path / "p.pkl").write_bytes(b"")

    def boom(o):
        raise ValueError("index 3 is out of bounds")  # what numpy says of a bug

    monkeypatch.setattr(ev, "prepare", boom)
    assert main(argv) == EXIT_INTERNAL_ERROR
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("guide-bench score: internal error: ValueError: index 3")
    assert "a bug in guide-bench" in err[0] and "-v" in err[0]
    with pytest.raises(ValueError, match="index 3"):
        main([*argv, "-v"])

    def refuse(o):
        raise UserError("p.pkl: sample t: field labels is not an integer array")

    monkeypatch.setattr(ev, "prepare", refuse)
    assert main(argv) == EXIT_USER_ERROR
    assert capsys.readouterr().err.strip() == \
        "guide-bench score: error: p.pkl: sample t: field labels is not an integer array"
