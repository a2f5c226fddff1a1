"""CPU threads of the model commands (``predict``, ``train``), set once, in one place.

On a busy machine the model ran 30-80x slower than idle. The cause: torch (and numba's OpenMP
layer, which shares torch's libgomp) start one OpenMP thread per core, and libgomp's default
wait policy spins each idle thread for ~300,000 iterations (a few ms) after every parallel
region. The model runs thousands of small parallel regions a frame; with the cores taken by
other processes, a region's barrier waits for a thread that is not scheduled while its partner
burns the CPU spinning. So:

- the default thread count is the CPUs this process may use (``sched_getaffinity``, a cgroup
  CPU quota, a user's ``OMP_NUM_THREADS``) that the 1-minute load average leaves free, at
  least 1 (:func:`default_threads`); under ``torchrun`` each local process takes its share;
- idle OpenMP threads sleep instead of spinning (``OMP_WAIT_POLICY=PASSIVE`` unless the user set
  a policy; libgomp reads it when torch is imported, so :func:`prepare` runs before that);
- torch's intra-op pool, numba's pool and torch's inter-op pool never hold more threads than
  that count together: numba gets the same count (in ``predict`` the splat runs on the calling
  thread, between torch's regions), the inter-op pool one thread (the model never forks).

torch's float sums depend on the thread count (last bits), so the count a run used is recorded
(``meta.model.threads`` of a prediction file, the options of a training checkpoint) and a
resumed run reuses it; pass ``--threads N`` for the same bytes on another machine or load.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

from guide_bench.core.errors import UserError

WAIT_POLICY = "PASSIVE"


def usable_cpus() -> int:
    """CPUs this process may run on: its affinity mask, capped by a cgroup v2 CPU quota."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        n = os.cpu_count() or 1
    quota = _cgroup_quota()
    return max(1, min(n, quota) if quota else n)


def _cgroup_quota(path: Path = Path("/sys/fs/cgroup/cpu.max")) -> int | None:
    """``ceil(quota / period)`` of cgroup v2's ``cpu.max`` ("max 100000": no quota)."""
    try:
        quota, period = path.read_text().split()[:2]
        return max(1, math.ceil(int(quota) / int(period)))
    except (OSError, ValueError):
        return None


def default_threads(processes: int = 1, load: float | None = None, cpus: int | None = None,
                    online: int | None = None) -> int:
    """Threads per process: the usable CPUs minus what the load average says other processes
    keep busy, shared among ``processes`` local processes, at least 1. ``load``, ``cpus`` (usable)
    and ``online`` (all CPUs the load is spread over) default to this machine's."""
    cpus = usable_cpus() if cpus is None else cpus
    online = (os.cpu_count() or cpus) if online is None else online
    if load is None:
        try:
            load = os.getloadavg()[0]
        except OSError:
            load = 0.0
    free = min(cpus, math.floor(online - load + 0.5), _omp_num_threads() or cpus)
    return max(1, free // max(1, processes))


def _omp_num_threads() -> int | None:
    """A user's ``OMP_NUM_THREADS`` (its first value), which caps the default."""
    try:
        n = int(os.environ.get("OMP_NUM_THREADS", "").split(",")[0])
    except ValueError:
        return None
    return n if n >= 1 else None


def check_threads(threads, option: str = "--threads") -> int | None:
    """``threads`` as a positive int, or None (the default); refuses 0, negatives, non-integers."""
    if threads is None:
        return None
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise UserError(f"{option} must be an integer >= 1, got {threads!r}")
    return threads


def prepare() -> None:
    """Set the OpenMP wait policy for this process and its children. Must run before torch is
    imported to take effect (libgomp reads it once); a user's own setting wins."""
    os.environ.setdefault("OMP_WAIT_POLICY", WAIT_POLICY)


def use_threads(threads: int) -> int:
    """Give torch's intra-op pool ``threads`` threads and numba the same (at most its maximum);
    torch's inter-op pool 1 thread where it can still be set. Returns ``threads``."""
    import torch  # noqa: PLC0415

    threads = check_threads(threads)
    numba = sys.modules.get("numba")
    if numba is not None:
        # numba first: with its OpenMP layer its call also sets the OpenMP count torch reads
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # only allowed once, before any inter-op work
        pass
    return threads


def local_processes() -> int:
    """Processes ``torchrun`` started on this machine (1 outside it)."""
    try:
        return max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    except ValueError:
        return 1
