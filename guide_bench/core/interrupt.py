"""Clean Ctrl-C for every command: progress counters and worker pools that stop at once.

A long loop counts its finished items with ``Progress`` (a tqdm bar that also records how
far it got) or a manual ``Counter``. When the user presses Ctrl-C, the CLI catches the
``KeyboardInterrupt``, asks ``message()`` for the innermost unfinished counter and prints
one line, e.g. ``interrupted after 3 of 160 samples; rerun to resume``, exit status 130.

SIGTERM (what ``kill``, systemd and batch schedulers send) is handled like Ctrl-C while the CLI
runs (``sigterm_as_interrupt``): the same clean stop and one line, exit status 143 (128 + SIGTERM).

Worker processes come from ``worker_pool``: the workers ignore SIGINT (a terminal's Ctrl-C
goes to the whole process group; only the main process should react), and when the main
process leaves the pool by an exception the workers are terminated first and the pool is
torn down with a time limit, so a stuck result handler cannot hang the exit. Workers die with
their parent however it dies (SIGKILL included): on Linux the kernel kills them
(``PR_SET_PDEATHSIG``), elsewhere a watchdog thread ends them when the pipe multiprocessing keeps
to the parent closes; either way they exit without a traceback. The other way round, a worker
that dies while its parent lives (the out-of-memory killer) raises ``WorkerDied`` in the parent
instead of leaving it waiting forever for the lost task.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import signal
import sys
import threading

from guide_bench.core.errors import EXIT_INTERRUPTED, EXIT_TERMINATED  # noqa: F401 (named here too)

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
    _TERMINATED.clear()


class Terminated(KeyboardInterrupt):
    """Raised in the main thread by SIGTERM while ``sigterm_as_interrupt`` is active: every
    ``except KeyboardInterrupt`` (clean stops, resumable counters, pool teardown) handles it."""


_TERMINATED: list[bool] = []  # set once SIGTERM arrived in this CLI run


def terminated() -> bool:
    """SIGTERM arrived (a command that turned the interrupt into its own return code still
    reports status 143)."""
    return bool(_TERMINATED)


_OWNER: list[int] = []  # the pid whose SIGTERM handler is ours (forked children inherit it)


def _raise_terminated(signum, frame):
    if _OWNER and os.getpid() != _OWNER[-1]:
        # a worker forked from the CLI, before its initializer reset the handler (a pool's
        # terminate can reach it there): end as SIGTERM's default would, without a traceback
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGTERM)
        return
    _TERMINATED.append(True)
    raise Terminated


@contextlib.contextmanager
def sigterm_as_interrupt():
    """Within the block, SIGTERM stops the main thread as Ctrl-C does (raises ``Terminated``).
    A no-op outside the main thread (signal handlers can only be set there)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _OWNER.append(os.getpid())
    old = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)
        _OWNER.pop()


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


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent_pid: int) -> None:
    """Make this (worker) process end when its parent ends, quietly: SIGKILL from the kernel
    on Linux, else a watchdog thread on the pipe multiprocessing keeps to the parent."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0:
                if os.getppid() != parent_pid:  # the parent died before prctl took effect
                    os._exit(1)
                return
    sentinel = getattr(mp.parent_process(), "sentinel", None)
    if sentinel is None:
        return

    def watch():
        from multiprocessing.connection import wait  # noqa: PLC0415

        wait([sentinel])
        os._exit(1)  # no cleanup, no traceback: nobody is left to read either

    threading.Thread(target=watch, daemon=True, name="guide-bench-parent-watchdog").start()


def _init_worker(parent_pid, initializer, initargs) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's business
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # Pool.terminate's SIGTERM ends a worker at once
    if hasattr(signal, "SIGUSR1"):
        signal.signal(signal.SIGUSR1, signal.SIG_DFL)  # the parent's worker watch is not the worker's
    die_with_parent(parent_pid)
    if initializer is not None:
        initializer(*initargs)


class WorkerDied(RuntimeError):
    """A worker process ended in the middle of the work (e.g. the out-of-memory killer's
    SIGKILL); multiprocessing would wait forever for its lost task."""


@contextlib.contextmanager
def worker_pool(workers: int, initializer=None, initargs: tuple = (), start_method: str | None = None):
    """A multiprocessing Pool (``start_method``, default fork where available) whose workers
    ignore SIGINT; leaving the block by an exception (Ctrl-C included) stops the workers within
    seconds. A worker that dies inside the block (in the main thread) raises ``WorkerDied``
    there instead of leaving the pool waiting forever for its task."""
    method = start_method or ("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    pool = mp.get_context(method).Pool(workers, initializer=_init_worker,
                                       initargs=(os.getpid(), initializer, initargs))
    done = threading.Event()
    watch = threading.current_thread() is threading.main_thread() and hasattr(signal, "SIGUSR1")
    if watch:  # the watcher wakes the main thread with SIGUSR1, whose handler raises WorkerDied
        died: list[str] = []
        old = signal.signal(signal.SIGUSR1, lambda *_: _raise_worker_died(died))
        watcher = threading.Thread(target=_watch_workers, args=(list(pool._pool), done, died), daemon=True,
                                   name="guide-bench-watch-workers")
        watcher.start()
    try:
        yield pool
    except BaseException:
        done.set()
        stop_pool(pool)
        raise
    finally:
        done.set()
        if watch:
            watcher.join()  # no SIGUSR1 can come once the handler is gone (its default ends the process)
            signal.signal(signal.SIGUSR1, old)
    pool.close()
    pool.join()


def _raise_worker_died(died: list[str]):
    raise WorkerDied(f"a worker process ended in the middle of its work ({died[0]}); stopped, rerun "
                     "the command")


def _watch_workers(procs, done: threading.Event, died: list) -> None:
    """Signal the main thread (SIGUSR1) when one of ``procs`` ends unasked."""
    while not done.wait(0.2):
        code = next((p.exitcode for p in procs if p.exitcode not in (None, 0)), None)
        if code is not None and not done.is_set():
            died.append(f"killed by {signal.Signals(-code).name}" if code < 0 else f"exit status {code}")
            os.kill(os.getpid(), signal.SIGUSR1)
            return


def stop_pool(pool, timeout: float = STOP_TIMEOUT_S) -> None:
    """Terminate the workers, then tear the pool down in a thread given ``timeout`` seconds
    (Pool.terminate can wait forever on a result handler whose workers died mid-message)."""
    in_main = threading.current_thread() is threading.main_thread()
    # a 2nd Ctrl-C or SIGTERM waits for the teardown
    old = [signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)] if in_main else None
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
            signal.signal(signal.SIGINT, old[0])
            signal.signal(signal.SIGTERM, old[1])
