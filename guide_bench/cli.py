"""The ``guide-bench`` command line: one subcommand per module in guide_bench/commands/.

Each command module defines ``HELP`` (one line), ``DESCRIPTION``, ``add_arguments(parser)``
and ``run(args) -> int``. This is the only place that wires the stages together; library
code logs, the commands print.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from guide_bench import __version__
from guide_bench.core.cluster import ClusterError
from guide_bench.core.errors import (
    EXIT_INTERNAL_ERROR,
    EXIT_USAGE,
    EXIT_USER_ERROR,
    UserError,
)
from guide_bench.core.fileio import DiskFull
from guide_bench.core.interrupt import WorkerDied

# command name -> module under guide_bench.commands
COMMANDS: dict[str, str] = {
    "synth": "synth",
    "build-gt": "build_gt",
    "score": "score",
    "compare": "compare",
    "ceiling": "ceiling",
    "report": "report",
    "show": "show",
    "demo": "demo",
    "predict": "predict",
    "train": "train",
    "ship": "ship",
    "evaluate-run": "evaluate_run",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="guide-bench",
        description="Build instance occupancy GT, score predictions (mAP_occ, mIoU, "
        "nuScenes detection and tracking), and report them in the GUIDE paper's layout.",
    )
    parser.add_argument("--version", action="version", version=f"guide-bench {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages, show tracebacks")
    # -v is also accepted after the subcommand (SUPPRESS: absent there, it keeps the top-level value)
    verbose = argparse.ArgumentParser(add_help=False)
    verbose.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                         help="log debug messages, show tracebacks")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(f"guide_bench.commands.{module_name}")
        p = sub.add_parser(
            name,
            help=module.HELP,
            description=getattr(module, "DESCRIPTION", module.HELP),
            formatter_class=argparse.RawDescriptionHelpFormatter,
            parents=[verbose],
        )
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    from guide_bench.core import interrupt

    interrupt.reset()
    command = None
    try:
        with interrupt.sigterm_as_interrupt():  # SIGTERM stops as cleanly as Ctrl-C
            parser = build_parser()
            args = parser.parse_args(argv)
            command = args.command
            code = _run(parser, args)
    except KeyboardInterrupt:
        # Ctrl-C: one line saying how far the work got, the status shells expect (130; 143 for SIGTERM).
        print(f"guide-bench{' ' + command if command else ''}: {interrupt.message()}", file=sys.stderr)
        code = interrupt.EXIT_INTERRUPTED
    if code == interrupt.EXIT_INTERRUPTED and interrupt.terminated():
        return interrupt.EXIT_TERMINATED
    return code


def run(argv: list[str]) -> int:
    """Run one subcommand in this process exactly as the command line does (its logging,
    one-line errors and exit codes), e.g. ``run(["predict", "--nusc", "D", "--out", "p.pkl"])``;
    returns the exit code."""
    return main(list(argv))


def call(argv: list[str]) -> int:
    """One subcommand in this process with its own checks and outputs, its exceptions (and
    Ctrl-C) propagating to the caller: what a command that runs other commands uses (``demo``),
    so the outer command reports errors and interrupts once."""
    args = build_parser().parse_args(list(argv))
    return int(args._run(args) or 0)


def _run(parser: argparse.ArgumentParser, args) -> int:
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    try:
        return int(args._run(args) or 0)
    except (UserError, OSError, ClusterError, DiskFull, WorkerDied) as e:
        # Bad input, a file system problem (a full disk too), an unreachable --scheduler, a worker
        # killed from outside: one line.
        if args.verbose:
            raise
        print(f"guide-bench {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    except Exception as e:  # anything else is a bug of ours: say so, not as the user's fault
        if args.verbose:
            raise
        print(f"guide-bench {args.command}: internal error: {type(e).__name__}: {e} (a bug in guide-bench; "
              "rerun with -v for the traceback and please report it)", file=sys.stderr)
        return EXIT_INTERNAL_ERROR
