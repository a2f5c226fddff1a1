"""The one walk over the samples: each sample is read once and handed to every accumulator.

Samples are cut into contiguous chunks; each chunk gets fresh accumulators (their scratch
buffers are their own, so chunks may run on several threads: the kernels release the GIL) and
the chunks' accumulators are merged in chunk order, which is what one pass in sample order
builds (metrics/sample.py: merged shards equal one pass).
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

from tqdm import tqdm

from guide_bench.core.interrupt import Counter

CHUNKS_PER_THREAD = 4  # enough chunks to even out slow samples, few enough to keep set-up cheap


def walk(n_samples: int, read: Callable[[int], object], factories: Sequence[Callable[[], object]],
         threads: int = 1, progress: bool = True, desc: str = "evaluate") -> list:
    """One accumulator per factory, fed every sample ``read(i)`` for i in 0..n_samples-1, merged."""
    if not factories:
        return []
    threads = max(1, min(int(threads), n_samples or 1))
    size = max(1, -(-n_samples // (threads * CHUNKS_PER_THREAD)))
    chunks = [range(a, min(a + size, n_samples)) for a in range(0, n_samples, size)] or [range(0)]
    bar = tqdm(total=n_samples, desc=desc, unit="sample", disable=not progress, file=sys.stderr,
               dynamic_ncols=True)
    counter = Counter(n_samples).start()
    stop = threading.Event()
    lock = threading.Lock()

    def run(chunk: range) -> list:
        accs = [f() for f in factories]
        for i in chunk:
            if stop.is_set():  # Ctrl-C or an error elsewhere: leave at once
                break
            sample = read(i)
            for acc in accs:
                acc.update(sample)
            with lock:
                counter.advance()
                bar.update()
        return accs

    try:
        if threads == 1:
            parts = [run(c) for c in chunks]
        else:
            pool = ThreadPoolExecutor(threads, thread_name_prefix="walk")
            try:
                parts = list(pool.map(run, chunks))
            except BaseException:
                stop.set()  # the other chunks stop at their next sample
                raise
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
    except BaseException:
        stop.set()
        bar.close()
        raise
    bar.close()
    counter.finish()
    return [merge_all([p[k] for p in parts]) for k in range(len(factories))]


def merge_all(accs: list):
    out = accs[0]
    for a in accs[1:]:
        out = out.merge(a)
    return out
