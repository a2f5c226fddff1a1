"""``predict`` on a busy machine: the tiny preset, idle and beside two busy processes.

    python -m benchmarks threads [--quick]

Each run is ``python -m guide_bench predict`` in a fresh process (the OpenMP wait policy is read
when torch loads), timed by the frames/s it prints (the predict loop, without imports and model
building). Settings:

- ``defaults``: what a user gets (threads from the free CPUs, idle OpenMP threads sleep);
- ``before``: the settings before the fix, a thread per usable CPU and libgomp's default spinning
  (``GOMP_SPINCOUNT=300000``, what libgomp spins when no ``OMP_WAIT_POLICY`` is set);
- ``--threads 1``.

"Busy" runs beside two Python processes spinning on a core each, started before the predict
and killed after it. The ratio busy / idle is the number to read (target <= ~3 with two busy
processes on any machine); run it on an otherwise quiet machine: other load changes both.
"""

from __future__ import annotations

import os
import re
import statistics
import subprocess
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

from benchmarks.harness import Comparison, Timing
from guide_bench.model.threads import usable_cpus

ROOT = Path(__file__).resolve().parents[1]
BUSY = 2
# the settings a child process must not inherit from the caller (they are what is measured)
CLEARED = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def _settings() -> list[tuple[str, list[str], dict]]:
    return [("defaults", [], {}),
            (f"before: --threads {usable_cpus()}, libgomp spinning", ["--threads", str(usable_cpus())],
             {"GOMP_SPINCOUNT": "300000"}),
            ("--threads 1", ["--threads", "1"], {})]


@contextmanager
def busy(n: int):
    """``n`` processes spinning a core each, for the duration of the block."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def _predict_seconds(data: Path, out: Path, samples: int, args: list[str], env: dict) -> float:
    """Seconds of the predict loop (frames / the frames/s predict prints)."""
    cmd = [sys.executable, "-m", "guide_bench", "predict", "--nusc", str(data), "--split", "val",
           "--out", str(out), "--samples", str(samples), "--no-progress", *args]
    base = {k: v for k, v in os.environ.items() if k not in CLEARED}
    done = subprocess.run(cmd, cwd=ROOT, env={**base, **env}, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {done.stderr.strip().splitlines()[-1:]}")
    out.unlink()
    m = re.search(r"wrote (\d+) samples .* ([0-9.]+) frames/s", done.stdout)
    if m is None:
        raise RuntimeError(f"no frames/s in predict's output: {done.stdout!r}")
    return int(m.group(1)) / float(m.group(2))


def _timing(name, fn, repeat) -> Timing:
    runs = [fn() for _ in range(repeat)]
    return Timing(name, statistics.median(runs), runs, 0.0)


def run(quick: bool = False) -> list[Comparison]:
    from guide_bench.cli import main

    samples, repeat = (2, 1) if quick else (12, 3)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        data, out = Path(tmp) / "data", Path(tmp) / "preds.pkl"
        if main(["synth", "--out", str(data), "--preset", "tiny"]) != 0:
            raise RuntimeError("synth --preset tiny failed")
        _predict_seconds(data, out, samples, [], {})  # warm: numba's cache, the files in the page cache
        for name, args, env in _settings():
            def once(args=args, env=env):
                return _predict_seconds(data, out, samples, args, env)

            idle = _timing("idle", once, repeat)
            with busy(BUSY):
                loaded = _timing(f"beside {BUSY} busy", once, repeat)
            title = (f"predict, tiny preset, {samples} frames, {name}: idle {idle.median_s:.2f} s, beside "
                     f"{BUSY} busy processes {loaded.median_s:.2f} s: {loaded.median_s / idle.median_s:.1f}x "
                     f"the idle time ({usable_cpus()} usable CPUs)")
            results.append(Comparison(title, loaded, None))
    return results
