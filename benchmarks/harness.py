"""Timing harness: a function against a reference, in the same process, same inputs.

The machine is shared and noisy, so absolute times mean little; the ratio of medians
measured in one run is what benchmarks report. Peak memory is the tracemalloc peak of one
call (numpy allocations included), next to the process's max RSS.
"""

from __future__ import annotations

import gc
import resource
import statistics
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass
class Timing:
    name: str
    median_s: float
    runs: list[float]
    peak_mb: float


@dataclass
class Comparison:
    title: str
    fast: Timing
    reference: Timing | None

    @property
    def ratio(self) -> float:
        return self.reference.median_s / self.fast.median_s if self.reference else float("nan")

    def format(self) -> str:
        lines = [f"== {self.title}"]
        for t in (self.fast, self.reference):
            if t is not None:
                lines.append(
                    f"  {t.name:<28} median {t.median_s * 1e3:10.2f} ms over {len(t.runs)} runs"
                    f"   peak {t.peak_mb:8.1f} MB"
                )
        if self.reference:
            lines.append(f"  speed-up (reference / fast): {self.ratio:.1f}x")
        lines.append(f"  process max RSS: {max_rss_mb():.0f} MB")
        return "\n".join(lines)


def max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def time_call(name: str, fn: Callable[[], Any], repeat: int = 5, warmup: int = 1) -> Timing:
    """Median wall time of ``fn()`` over ``repeat`` runs after ``warmup`` (JIT) runs."""
    for _ in range(warmup):
        fn()
    runs = []
    for _ in range(repeat):
        gc.collect()
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    gc.collect()
    tracemalloc.start()
    try:
        fn()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return Timing(name, statistics.median(runs), runs, peak / 2**20)


def compare(
    title: str,
    fast: Callable[[], Any],
    reference: Callable[[], Any] | None = None,
    check: Callable[[Any, Any], None] | None = None,
    repeat: int = 5,
    reference_repeat: int | None = None,
) -> Comparison:
    """Time ``fast`` and ``reference`` on the same inputs, and ``check(fast(), ref())``.

    ``fast`` is timed before the reference first runs: a slow reference (seconds of one busy
    core and a large heap) left the second vCPU of this VM slow to wake for a while after, so
    multi-threaded ``fast`` timings taken right after it measured the host, not the code."""
    t_fast = time_call("fast", fast, repeat=repeat)
    if reference is not None and check is not None:
        check(fast(), reference())
    t_ref = None
    if reference is not None:
        t_ref = time_call("reference", reference, repeat=reference_repeat or repeat, warmup=0)
    return Comparison(title, t_fast, t_ref)
