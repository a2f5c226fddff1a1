"""Clean Ctrl-C for every command: progress counters and worker pools that stop at once.

A long loop counts its finished items with ``Progress`` (a tqdm bar that also records how
far it got) or a manual ``Counter``. When the user presses Ctrl-C, the CLI catches the
``KeyboardInterrupt``, asks ``message()`` for the innermost unfinished counter and prints
one line, e.g. ``interrupted after 3 of 160 samples; rerun to resume``, exit status 130.

Worker processes come from ``worker_pool``: the workers ignore SIGINT (a terminal's Ctrl-C
goes to the whole process group; only the main process should react), and when the main
process leaves the pool by an exception the workers are terminated first and the pool is
torn down with a time limit, so a stuck result handler cannot hang the exit.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import signal
import sys
import threading

EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for a command stopped by Ctrl-C
STOP_TIMEOUT_S = 5.0

_ACTIVE: list[Counter] = []  # unfinished counters, innermost last


class Counter:
    """How many of ``total`` units of work are finished. ``resumable``: a rerun keeps them."""

    def __init__(self, total: int, unit: str = "samples", resumable: bool = False):
        self.total, self.unit, self.resumable, self.done = int(total), unit, resumable, 0

    def start(self) -> Counter:
        _ACTIVE.append(self)
        return self

    def advance(self, n: int = 1) -> None:
        self.done += n

    def finish(self) -> None:
        with contextlib.suppress(ValueError):
            _ACTIVE.remove(self)

    def close(self) -> None:
        """Called when the command is interrupted (end the progress bar's line)."""

    def __enter__(self) -> Counter:
        return self.start()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None or not issubclass(exc_type, KeyboardInterrupt):
            self.finish()  # an interrupt keeps the counter for message()


class Progress(Counter):
    """``for x in Progress(items, desc="score"):`` a tqdm bar (unless ``disable``) that counts
    an item as finished when the loop asks for the next one."""

    def __init__(self, iterable, total: int | None = None, *, unit: str = "samples",
                 resumable: bool = False, desc: str | None = None, disable: bool = False):
        from tqdm import tqdm

        super().__init__(len(iterable) if total is None else total, unit, resumable)
        self._bar = tqdm(iterable, total=self.total, desc=desc, unit=unit.rstrip("s") or unit,
                         disable=disable, file=sys.stderr, dynamic_ncols=True)
        self._it, self._pending = None, False

    def __iter__(self):
        self._it, self._pending = iter(self._bar), False
        self.start()
        return self

    def __next__(self):
        if self._pending:
            self.advance()
        try:
            item = next(self._it)
        except StopIteration:
            self._pending = False
            self.finish()
            raise
        self._pending = True
        return item

    def close(self) -> None:
        self._bar.close()


def reset() -> None:
    """Forget counters left by earlier commands in this process (the CLI calls it first)."""
    _ACTIVE.clear()


def message() -> str:
    """The one line to print after a KeyboardInterrupt; closes the open progress bars."""
    for c in reversed(_ACTIVE):
        c.close()
    if not _ACTIVE:
        return "interrupted"
    c = _ACTIVE[-1]
    tail = "rerun to resume" if c.resumable else "nothing written"
    return f"interrupted after {c.done} of {c.total} {c.unit}; {tail}"


# ------------------------------------------------------------------------------------ workers


def _init_worker(initializer, initargs) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's business
    if initializer is not None:
        initializer(*initargs)


@contextlib.contextmanager
def worker_pool(workers: int, initializer=None, initargs: tuple = (), start_method: str | None = None):
    """A multiprocessing Pool (``start_method``, default fork where available) whose workers
    ignore SIGINT; leaving the block by an exception (Ctrl-C included) stops the workers within
    seconds."""
    method = start_method or ("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    pool = mp.get_context(method).Pool(workers, initializer=_init_worker, initargs=(initializer, initargs))
    try:
        yield pool
    except BaseException:
        stop_pool(pool)
        raise
    pool.close()
    pool.join()


def stop_pool(pool, timeout: float = STOP_TIMEOUT_S) -> None:
    """Terminate the workers, then tear the pool down in a thread given ``timeout`` seconds
    (Pool.terminate can wait forever on a result handler whose workers died mid-message)."""
    in_main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGINT, signal.SIG_IGN) if in_main else None  # a 2nd Ctrl-C waits
    try:
        procs = list(getattr(pool, "_pool", []))
        for p in procs:
            with contextlib.suppress(Exception):
                p.terminate()
        t = threading.Thread(target=pool.terminate, daemon=True, name="guide-bench-stop-pool")
        t.start()
        t.join(timeout)
        for p in procs + list(getattr(pool, "_pool", [])):  # incl. any the pool respawned meanwhile
            with contextlib.suppress(Exception):
                p.join(0.1)
                if p.is_alive():
                    p.kill()
    finally:
        if in_main:
            signal.signal(signal.SIGINT, old)
