"""One output directory, one run: a lock, a private temp directory, results replaced at the end.

Every command that writes an output directory OUT goes through ``own_out_dir``:

    with own_out_dir(out, "score") as od:
        tmp = private_temp_dir(out)                  # OUT/.tmp-score-<pid>-<rand>/, removed on exit
        with stage_and_replace(out, ["results_*.json", "metrics_summary.json"]) as stage:
            ... write every result file into ``stage`` ...
        # here, and only here, the new results replace the old ones

Guarantees (for a process that is killed, interrupted or fails; a power loss or an OS crash can
lose more, since nothing is fsync'ed):

* **One run per OUT.** ``OUT/.guide-bench.lock`` is held with ``flock`` while the run lasts and
  names the owner (pid, host, command, start time). A second run into OUT is refused at once
  with one line naming the owner. The kernel drops the ``flock`` when its process dies however
  it dies (SIGKILL included), so a lock left by a dead run never blocks: the next run takes it
  over and logs that it did. Runs on two hosts sharing OUT over NFS exclude each other as far
  as the file system honours ``flock`` (Linux NFS clients do).
* **No litter.** Intermediate files live in ``OUT/.tmp-<command>-<pid>-<rand>/`` (removed when
  the block ends, also on an exception or Ctrl-C). A killed run leaves such a directory, a
  staging directory or atomic-write temps (``.NAME.<rand>.tmp``, guide_bench.core.fileio) behind;
  the next run that takes the lock removes all of them and logs what it removed. Because every
  writer into OUT holds the lock, whatever temp the new owner finds belongs to a dead run.
* **Old results or new results, never a mix.** ``stage_and_replace`` collects the new results in
  ``OUT/.staging-<pid>/``. A run that fails or is interrupted before the end of the block leaves
  the old results untouched (its staging directory is removed, or swept by the next run). At the
  end the run writes ``OUT/.guide-bench.commit.json`` (one atomic rename: the commit point) listing
  the new files and the old files of the same family that the new run did not produce, then
  renames each new file over the old one (each rename is atomic per file), removes the obsolete
  old files and finally the commit record. A kill between two of these renames leaves OUT mixed
  *with the commit record present*; the next run that takes the lock finishes the replacement from
  the record before it does anything else. So after any kill, OUT holds either the old or the new
  results as soon as a run has taken the lock again; while ``.guide-bench.commit.json`` exists, a
  replacement is half done.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import logging
import os
import secrets
import shutil
import socket
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

from guide_bench.core.errors import UserError

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: O_EXCL creation and a pid check instead
    fcntl = None

log = logging.getLogger(__name__)

LOCK_NAME = ".guide-bench.lock"
COMMIT_NAME = ".guide-bench.commit.json"
TMP_PREFIX = ".tmp-"
STAGING_PREFIX = ".staging-"

_HELD: dict[Path, OutDirLock] = {}  # locks this process holds, by resolved OUT (re-entrant)


class OutDirInUse(UserError):
    """OUT is held by another live run (a user error: one line, exit 1)."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def _describe(info: dict | None) -> str:
    if not info:
        return "another guide-bench run"
    where = "" if info.get("host") == socket.gethostname() else f" on {info.get('host')}"
    return f"`guide-bench {info.get('command')}` (pid {info.get('pid')}{where}, since {info.get('since')})"


class OutDirLock:
    """``OUT/.guide-bench.lock`` (or ``lock_path``), held by this process from ``acquire`` to
    ``release``; ``out`` is what the refusal names."""

    def __init__(self, out: str | os.PathLike, command: str, lock_path: str | os.PathLike | None = None):
        self.out, self.command = Path(out), command
        self.path = Path(lock_path) if lock_path is not None else self.out / LOCK_NAME
        self._fd: int | None = None

    @property
    def info(self) -> dict:
        since = _dt.datetime.now().astimezone().isoformat(timespec="seconds")
        return {"pid": os.getpid(), "host": socket.gethostname(), "command": self.command, "since": since}

    def acquire(self) -> OutDirLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if fcntl is None:  # pragma: no cover
            self._acquire_excl()
            return self
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise OutDirInUse(f"{self.out} is in use by {_describe(self._read_owner())}; "
                                  "wait for it or choose another --out") from None
            try:  # the owner may have removed the file between our open and our flock: retry
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        old = _parse(os.read(fd, 4096))
        if old and old.get("pid") != os.getpid():
            log.info("%s: taking over the lock left by %s, which is no longer running",
                     self.out, _describe(old))
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(self.info, sort_keys=True).encode() + b"\n", 0)
        self._fd = fd
        return self

    def _acquire_excl(self) -> None:  # pragma: no cover - used only where fcntl is missing
        while True:
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                old = self._read_owner()
                mine = old is not None and old.get("host") == socket.gethostname()
                if old is not None and (not mine or _pid_alive(old["pid"])):
                    raise OutDirInUse(f"{self.out} is in use by {_describe(old)}; "
                                      "wait for it or choose another --out") from None
                log.info("%s: taking over the lock left by %s", self.out, _describe(old))
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.path)
                continue
            os.write(fd, json.dumps(self.info, sort_keys=True).encode() + b"\n")
            self._fd = fd
            return

    def _read_owner(self, tries: int = 20) -> dict | None:
        """The owner's record; it may be a moment away from being written."""
        for _ in range(tries):
            try:
                info = _parse(self.path.read_bytes())
            except FileNotFoundError:
                info = None
            if info:
                return info
            time.sleep(0.01)
        return None

    def release(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)  # unlink before unlocking: a waiter then retries on a new file
        os.close(self._fd)
        self._fd = None


def _parse(data: bytes) -> dict | None:
    try:
        info = json.loads(data.decode())
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None
    return info if isinstance(info, dict) and isinstance(info.get("pid"), int) else None


@contextlib.contextmanager
def own_out_dir(out: str | os.PathLike, command: str) -> Iterator[OutDirLock]:
    """Create OUT if missing and hold its lock for the block (see the module docstring): refused
    with ``OutDirInUse`` while another live run holds it. On acquisition, a replacement a killed
    run left half done is finished and the temps of dead runs are removed; an OUT created here
    and still empty at the end is removed again. Re-entrant within one process (a command run
    by another command into the same OUT)."""
    created = not Path(out).exists()
    Path(out).mkdir(parents=True, exist_ok=True)
    key = Path(out).resolve()
    held = _HELD.get(key)
    if held is not None:
        yield held
        return
    lock = OutDirLock(out, command).acquire()
    _HELD[key] = lock
    try:
        _finish_commit(lock.out)
        sweep_stale(lock.out)
        yield lock
    finally:
        _HELD.pop(key, None)
        lock.release()
        if created:  # a run that wrote nothing (refused input) leaves no empty OUT behind
            with contextlib.suppress(OSError):
                Path(out).rmdir()


def file_lock_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path.with_name(f".{path.name}{LOCK_NAME}")


@contextlib.contextmanager
def own_out_file(path: str | os.PathLike, command: str) -> Iterator[OutDirLock]:
    """``own_out_dir`` for a command whose output is one file (and what it keeps beside it, e.g.
    ``FILE.parts/``): the lock is ``.FILE.guide-bench.lock`` beside it, and acquiring it removes
    the atomic-write temps of FILE a killed run left (``.FILE.<rand>.tmp``)."""
    from guide_bench.core.fileio import sweep_temps  # noqa: PLC0415 (fileio imports nothing of ours)

    path = Path(path)
    lock = OutDirLock(path, command, file_lock_path(path)).acquire()
    try:
        if removed := sweep_temps(path):
            log.info("%s: removed %d temporary file(s) of an interrupted run: %s", path.parent,
                     len(removed), ", ".join(removed))
        yield lock
    finally:
        lock.release()


def _holder(out: Path) -> OutDirLock:
    lock = _HELD.get(Path(out).resolve())
    if lock is None:
        raise RuntimeError(f"{out}: own_out_dir(out, command) must be held around this")
    return lock


def sweep_stale(out: str | os.PathLike) -> list[str]:
    """Remove every temp of a dead run in OUT (the caller holds OUT's lock, so no live run owns
    any): ``.tmp-*`` and ``.staging-*`` entries directly in OUT, and atomic-write temps ``.*.tmp``
    anywhere below it, except in subdirectories holding a lock of their own (another run's output
    directory, which that run sweeps). Returns their paths relative to OUT."""
    out, removed, size = Path(out), [], 0
    for root, dirs, files in os.walk(out):
        here = Path(root)
        if here != out and LOCK_NAME in files:
            dirs.clear()
            continue
        stale = [f for f in files if f.startswith(".") and f.endswith(".tmp")]
        if here == out:
            stale += [n for n in dirs + files if n.startswith((TMP_PREFIX, STAGING_PREFIX))]
            dirs[:] = [d for d in dirs if d not in stale]
        for name in sorted(set(stale)):
            p = here / name
            size, tail = size + _size(p), "/" if p.is_dir() else ""
            _remove(p)
            removed.append(p.relative_to(out).as_posix() + tail)
    if removed:
        shown = ", ".join(removed[:5]) + (f" and {len(removed) - 5} more" if len(removed) > 5 else "")
        log.info("%s: removed %d temporary file(s) of an interrupted run (%.1f MB): %s",
                 out, len(removed), size / 1e6, shown)
    return removed


def _size(p: Path) -> int:
    with contextlib.suppress(OSError):
        if p.is_dir() and not p.is_symlink():
            return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
        return p.lstat().st_size
    return 0


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()


@contextlib.contextmanager
def private_temp_dir(out: str | os.PathLike, command: str | None = None) -> Iterator[Path]:
    """``OUT/.tmp-<command>-<pid>-<rand>/`` for intermediate work, removed when the block ends
    (whatever ends it). OUT's lock must be held (``own_out_dir``)."""
    lock = _holder(Path(out))
    path = Path(out) / f"{TMP_PREFIX}{command or lock.command}-{os.getpid()}-{secrets.token_hex(4)}"
    path.mkdir()
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


@contextlib.contextmanager
def stage_and_replace(out: str | os.PathLike, names: Iterable[str]) -> Iterator[Path]:
    """Yield a staging directory for the new results; when the block ends without an exception,
    move them into OUT and remove OUT's files matching the glob patterns ``names`` (the result
    family, relative to OUT) that the new run did not produce. On an exception the old results
    stay as they are and the staging directory is removed. OUT's lock must be held."""
    out = Path(out)
    _holder(out)
    staging = out / f"{STAGING_PREFIX}{os.getpid()}"
    _remove(staging)
    staging.mkdir()
    try:
        yield staging
    except BaseException:
        _remove(staging)
        raise
    new = sorted(p.relative_to(staging).as_posix() for p in staging.rglob("*") if p.is_file())
    old = {p.relative_to(out).as_posix() for pat in names for p in out.glob(pat)
           if p.is_file() and not p.relative_to(out).parts[0].startswith(".")}  # not the lock, temps
    record = {"staging": staging.name, "new": new, "remove": sorted(old - set(new))}
    tmp = out / f".{COMMIT_NAME}.{secrets.token_hex(4)}.tmp"
    tmp.write_text(json.dumps(record, indent=1))
    os.replace(tmp, out / COMMIT_NAME)  # the commit point
    _finish_commit(out)


def _finish_commit(out: Path) -> None:
    """Carry out the replacement ``OUT/.guide-bench.commit.json`` records (idempotent: a rename
    already done is skipped), then drop the record and the staging directory."""
    path = out / COMMIT_NAME
    try:
        record = json.loads(path.read_text())
        staging = out / record["staging"]
        new, remove = list(record["new"]), list(record["remove"])
    except FileNotFoundError:
        return
    except (ValueError, KeyError, TypeError):
        log.warning("%s: unreadable commit record (written by a killed run?): removed", path)
        path.unlink()
        return
    if not staging.name.startswith(STAGING_PREFIX) or any(".." in Path(n).parts for n in new + remove):
        raise UserError(f"{path}: not a commit record written by guide-bench; remove it")
    resumed = 0
    for name in new:
        src = staging / name
        if src.exists():
            (out / name).parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, out / name)
            resumed += 1
    for name in remove:
        with contextlib.suppress(FileNotFoundError):
            (out / name).unlink()
    os.unlink(path)
    _remove(staging)
    if resumed < len(new):  # some were moved by a run that was killed before it finished
        log.info("%s: finished replacing the results of an interrupted run (%d of %d files were left)",
                 out, resumed, len(new))
