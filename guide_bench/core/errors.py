"""The project's error type and exit codes.

``UserError`` is what bad input raises (a file, a sample, a field, an argument): the CLI prints
its message as one line and exits with ``EXIT_USER_ERROR``. Anything else that escapes a command
is a bug in guide-bench: the CLI says so in one line, with how to see the traceback (``-v``).
It subclasses ValueError so callers of the library that catch ValueError keep working.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_USER_ERROR = 1  # bad input or arguments: the message says what to fix
EXIT_USAGE = 2  # argparse's own status for a malformed command line
EXIT_INTERNAL_ERROR = 3  # a bug in guide-bench (please report it, with the -v traceback)
EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for a command stopped by Ctrl-C
EXIT_TERMINATED = 143  # 128 + SIGTERM, stopped as cleanly as by Ctrl-C


class UserError(ValueError):
    """Bad input: one line that names the file, the sample and the field (or the argument)."""
