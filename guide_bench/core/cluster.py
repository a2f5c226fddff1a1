"""Scene-sharded work on a Dask cluster (``--scheduler ADDRESS``; the optional ``cluster`` extra).

The one module that knows about Dask, imported by build-gt, score and predict only when
``--scheduler`` is given (``distributed`` itself is imported inside the functions). The hook
every command uses is :func:`map_scenes`::

    for i, result in map_scenes(fn, shards, scheduler="local:2", common=(out_dir, config)):
        ...  # result = fn(shards[i].items, *common), in completion order

``fn`` runs on a worker process: it must be a module-level function of an installed package
(workers import it by name), take one scene's items (in the order the serial run visits
them) and small common arguments (paths, configs as dicts), read big inputs from storage the
workers see, and write its outputs atomically, so that a run of it twice (Dask re-runs the
tasks of a worker that died) writes the same bytes. The caller merges the per-scene results
in a fixed order, so the outputs never depend on the number of workers.

Errors: the run fails with the exception of the first failing scene (in shard order), re-raised
unchanged, so a bad input gives the same one-line message as the serial run. Later scenes are
cancelled; scenes before it are still gathered.
"""

from __future__ import annotations

import logging
import re
import uuid
from collections.abc import Callable, Hashable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

from guide_bench.core.errors import UserError

log = logging.getLogger(__name__)

_LOCAL = re.compile(r"local:(\d+)")
_REMOTE = re.compile(r"(tcp|tls|ws|wss|ucx)://\S+")
CONNECT_TIMEOUT_S = 30


class ClusterError(RuntimeError):
    """The cluster, not the input, failed: unreachable scheduler, workers dying on a scene."""


@dataclass(frozen=True)
class Shard:
    """One scene's work: its name (task names, messages) and its items in serial order."""

    name: str
    items: list


def parse_scheduler(address: str) -> tuple[str, int | str]:
    """``("local", n_workers)``, ``("remote", address)`` or ``("file", scheduler file)``;
    ValueError naming the bad value."""
    m = _LOCAL.fullmatch(address)
    if m:
        n = int(m.group(1))
        if n < 1:
            raise UserError(f"--scheduler {address}: local:N needs N >= 1 worker processes")
        return "local", n
    if _REMOTE.fullmatch(address):
        return "remote", address
    if address.endswith(".json"):
        return "file", address
    raise UserError(f"--scheduler {address!r}: expected tcp://HOST:PORT (a running dask scheduler), "
                     "its --scheduler-file FILE.json, or local:N (N worker processes on this machine)")


def scene_shards(items: Iterable, scene_of: Callable[[object], Hashable]) -> list[Shard]:
    """Group ``items`` (already in serial order) by scene; scenes in order of first item."""
    groups: dict = {}
    for item in items:
        groups.setdefault(scene_of(item), []).append(item)
    return [Shard(str(name), members) for name, members in groups.items()]


def _distributed():
    try:
        import distributed  # noqa: PLC0415 (lazy: only with --scheduler)
    except ImportError:
        raise UserError("--scheduler needs Dask distributed: pip install -e '.[cluster]' in the guide-bench "
                         "clone") from None
    return distributed


class _NoShutdownKills(logging.Filter):
    """Drops the nanny's "Worker process still alive after 4.0 seconds, killing": a local:N
    cluster is closed after every result is in, and a worker slow to exit on a busy machine is
    then killed by design; the warning only alarms (two of them ended every busy run)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("Worker process still alive")


@contextmanager
def _quiet_distributed():
    """Dask's INFO lines (and its shutdown chatter) only with -v; its warnings always, but for
    the kill of a worker slow to exit at the end (:class:`_NoShutdownKills`)."""
    logger = logging.getLogger("distributed")
    nanny, kills = logging.getLogger("distributed.nanny"), _NoShutdownKills()
    level = logger.level
    if not logging.getLogger().isEnabledFor(logging.DEBUG):
        logger.setLevel(logging.WARNING)
    nanny.addFilter(kills)
    try:
        yield
    finally:
        nanny.removeFilter(kills)
        logger.setLevel(level)


@contextmanager
def connect(address: str):
    """A ``distributed.Client`` for ``address``; ``local:N`` starts (and stops) a LocalCluster."""
    kind, value = parse_scheduler(address)
    distributed = _distributed()
    with _quiet_distributed(), _connect(distributed, kind, value) as client:
        yield client


@contextmanager
def _connect(distributed, kind: str, value):
    if kind == "local":
        with distributed.LocalCluster(n_workers=value, threads_per_worker=1, processes=True,
                                      dashboard_address=":0", silence_logs=logging.WARNING) as cluster, \
                distributed.Client(cluster) as client:
            yield client
        return
    where = {"scheduler_file": value} if kind == "file" else {"address": value}
    try:
        client = distributed.Client(**where, timeout=CONNECT_TIMEOUT_S)
    except OSError as e:  # TimeoutError, refused connection, no such scheduler file
        raise ClusterError(f"--scheduler {value}: cannot reach the scheduler ({e})") from None
    with client:
        yield client


def _toolkit_version() -> str:
    from guide_bench import __version__  # noqa: PLC0415

    return __version__


def check_workers(client) -> int:
    """Number of workers; refuse workers running another guide-bench (their numbers would differ)."""
    mine = _toolkit_version()
    versions = client.run(_toolkit_version)
    other = {w: v for w, v in versions.items() if v != mine}
    if other:
        w, v = next(iter(other.items()))
        raise ClusterError(f"worker {w} runs guide-bench {v}, this client {mine}; install the same version")
    if not versions:
        log.warning("no workers connected to the scheduler yet; the tasks wait for them")
    return len(versions)


def map_scenes(fn: Callable, shards: Sequence[Shard], *, scheduler: str, common: tuple = (),
               desc: str = "scene") -> Iterator[tuple[int, object]]:
    """Run ``fn(shard.items, *common)`` per shard on the cluster; yield ``(index, result)`` as they finish.

    Every index is yielded once, whatever happens to the workers: Dask re-runs the tasks of a
    worker that dies (up to ``distributed.scheduler.allowed-failures`` times, then ClusterError).
    The exception of the first failing shard (lowest index) is raised once the shards before it
    are in; the ones after it are cancelled. Leaving the loop early (Ctrl-C) cancels what is left.
    """
    if not shards:
        return
    distributed = _distributed()
    with connect(scheduler) as client:
        check_workers(client)
        run = uuid.uuid4().hex[:8]
        futures = [client.submit(fn, s.items, *common, key=f"{desc}-{run}-{i:05d}-{s.name}", pure=False)
                   for i, s in enumerate(shards)]
        index = {f.key: i for i, f in enumerate(futures)}
        failed: dict[int, BaseException] = {}
        try:
            for fut in distributed.as_completed(futures):
                i = index[fut.key]
                if fut.status == "cancelled":
                    continue
                if fut.status == "error":
                    failed[i] = _scene_error(fut.exception(), shards[i], distributed)
                    client.cancel([f for f in futures[i + 1:] if not f.done()])
                    continue
                if failed and i > min(failed):
                    continue  # finished before the cancel reached it: the run fails anyway
                result = fut.result()
                fut.release()
                yield i, result
        finally:
            client.cancel([f for f in futures if not f.done()])
        if failed:
            raise failed[min(failed)]


def _scene_error(exc: BaseException, shard: Shard, distributed) -> BaseException:
    """The task's own exception (same message as serial); worker deaths become ClusterError."""
    if isinstance(exc, distributed.KilledWorker):
        return ClusterError(f"scene {shard.name}: workers died while running it too often (out of "
                            f"memory? see the worker logs): {exc}")
    return exc
