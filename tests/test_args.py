"""Numeric options are range-checked by the parser (guide_bench/commands/arguments.py), in every command."""

from __future__ import annotations

import argparse

import pytest

from guide_bench.cli import build_parser
from guide_bench.commands.arguments import at_least, int_list, number_in

OTHERS = {"predict", "train"}  # their options are checked in their own tests
LEAD: set[str] = set()  # every command's options are checked here


def _subparsers():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return parser, sub.choices


def _numeric_options(p):
    return [a for a in p._actions if a.option_strings and a.type is not None]


def test_validators():
    assert at_least(1)("3") == 3
    for bad in ("0", "-3", "x", "1.5"):
        with pytest.raises(argparse.ArgumentTypeError, match="must be an integer >= 1"):
            at_least(1)(bad)
    assert at_least(2, or_zero=True)("0") == 0 and at_least(2, or_zero=True)("2") == 2
    with pytest.raises(argparse.ArgumentTypeError, match=r"must be 0 \(none\) or an integer >= 2, got 1"):
        at_least(2, or_zero=True)("1")
    assert number_in(0, 1)("0") == 0.0 and number_in(0, 1)("1") == 1.0
    for bad in ("-0.1", "1.01", "nan", "inf", "abc"):
        with pytest.raises(argparse.ArgumentTypeError, match="must be a number >= 0 and <= 1"):
            number_in(0, 1)(bad)
    with pytest.raises(argparse.ArgumentTypeError, match="must be a number > 0, got 0"):
        number_in(0, lo_open=True)("0")
    assert int_list(1)("16, 32,48") == [16, 32, 48]
    for bad in ("", "0,16", "a", "16,-1"):
        with pytest.raises(argparse.ArgumentTypeError, match="comma-separated integers >= 1"):
            int_list(1)(bad)


def test_no_numeric_option_takes_any_number():
    """A bare int or float type would accept --workers 0 or --seed -3: every numeric option of
    every command (predict and train aside) names its range."""
    _, commands = _subparsers()
    bare = [(name, a.option_strings[-1]) for name, p in commands.items() if name not in OTHERS | LEAD
            for a in _numeric_options(p) if a.type in (int, float)]
    assert bare == []


def test_score_numeric_options_are_checked():
    _, commands = _subparsers()
    assert [a.option_strings[-1] for a in _numeric_options(commands["score"]) if a.type in (int, float)] == []


BAD = {  # command: [(option, out-of-range value)]; the positional arguments the parser needs
    "score": (["p", "--gt", "g", "--out", "o"],
              [("--bootstrap", "1"), ("--bootstrap", "-2"), ("--seed", "-1"), ("--voxel-size", "0")]),
    "evaluate-run": (["run", "--nusc", "n", "--gt", "g"], [("--bootstrap", "1"), ("--every", "0")]),
    "compare": (["a", "b"], [("--n", "1"), ("--n", "-5"), ("--seed", "-1")]),
    "report": (["r", "--out", "o"], [("--bev-min-score", "1.5"), ("--bev-min-score", "-0.1"),
                                    ("--worst", "-1")]),
    "build-gt": (["--out", "o"], [("--workers", "0")]),
    "ceiling": (["--gt", "g", "--out", "o"], [("--voxel-size", "0"), ("--k", "0"), ("--k", "16,x")]),
    "demo": ([], [("--seed", "-1"), ("--workers", "0")]),
    "synth": ([], [("--seed", "-2"), ("--workers", "0"), ("--density", "0")]),
    "show": (["r", "--sample", "0", "--out", "o"], [("--iou", "1"), ("--iou", "-0.1")]),
}


@pytest.mark.parametrize("command", sorted(BAD))
def test_out_of_range_values_are_refused_before_any_work(command, capsys):
    parser, _ = _subparsers()
    base, cases = BAD[command]
    for option, value in cases:
        with pytest.raises(SystemExit) as e:
            parser.parse_args([command, *base, option, value])
        assert e.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert err.startswith(f"guide-bench {command}: error: argument {option}: must be "), err


def test_every_checked_option_has_a_bad_case():
    _, commands = _subparsers()
    for name, p in commands.items():
        if name in OTHERS | LEAD:
            continue
        options = {a.option_strings[-1] for a in _numeric_options(p)}
        assert options <= {o for o, _ in BAD.get(name, ([], []))[1]}, name


def test_evaluate_run_checks_its_counts(capsys):
    parser, _ = _subparsers()
    for option, value in (("--every", "0"), ("--bootstrap", "1")):
        with pytest.raises(SystemExit):
            parser.parse_args(["evaluate-run", "run", "--nusc", "n", "--gt", "g", option, value])
        assert f"argument {option}: must be" in capsys.readouterr().err
