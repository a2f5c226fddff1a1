"""A child process that holds an output directory's (or file's) lock, as a concurrent run would."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

HOLDER = textwrap.dedent("""
    import sys
    from guide_bench.core import outdir
    own = outdir.own_out_file if sys.argv[2] == "file" else outdir.own_out_dir
    with own(sys.argv[1], sys.argv[3]):
        print("held", flush=True)
        sys.stdin.read()
""")


def start_holder(out: Path, command: str = "score", kind: str = "dir") -> subprocess.Popen:
    """Returns once the child holds the lock; it releases it when its stdin closes."""
    p = subprocess.Popen([sys.executable, "-c", HOLDER, str(out), kind, command], cwd=REPO, text=True,
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    assert p.stdout.readline() == "held\n"
    return p


@contextlib.contextmanager
def held(out: Path, command: str = "score", kind: str = "dir"):
    p = start_holder(out, command, kind)
    try:
        yield p
    finally:
        p.stdin.close()
        p.wait(10)
