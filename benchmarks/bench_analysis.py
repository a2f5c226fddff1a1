"""Cost of the error analysis in ``score`` and of loading its per-sample table.

Same inputs as bench_score (6000 synthetic samples, ~180k GT, ~1.2M predicted instances;
``--quick``: 300 samples). Reported, each in a fresh process, median of 3: the whole
``guide-bench score`` with the analysis (the default) and with ``--no-analysis``, in the same
run so the ratio is meaningful on a shared machine; then ``results.load(...).per_sample()``
of the written run. Wall time and the child's CPU time (user + sys, which a loaded machine
inflates less) are both printed. Then, in this process, the CPU time of each stage of the
analysis. Before timing, the analysis's per-class APs are checked equal to the summary's.
"""

from __future__ import annotations

import json
import math
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.bench_score import _inputs
from benchmarks.harness import Comparison, Timing

ROOT = Path(__file__).resolve().parents[1]


def _score(preds_path: Path, store_path: Path, out: Path, extra: list[str]) -> tuple[float, float]:
    code = ("import sys; from guide_bench.cli import main; rc = main(sys.argv[1:]); "
            "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0]; "
            "print('PEAK_KB', hwm.split()[1]); sys.exit(rc)")
    cmd = [sys.executable, "-c", code, "score", str(preds_path), "--gt", str(store_path), "--out", str(out),
           "--no-progress", *extra]
    t0, c0 = time.perf_counter(), _child_cpu()
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall, cpu = time.perf_counter() - t0, _child_cpu() - c0
    if r.returncode != 0:
        raise RuntimeError(f"score failed: {r.stderr[-2000:]}")
    print(f"  score {' '.join(extra) or '(with analysis)'}: wall {wall:.1f} s, CPU {cpu:.1f} s", flush=True)
    return wall, int(r.stdout.split("PEAK_KB")[1].split()[0]) / 1024


def _child_cpu() -> float:
    u = resource.getrusage(resource.RUSAGE_CHILDREN)
    return u.ru_utime + u.ru_stime


def _timed(title, name, fn) -> Comparison:
    runs, peaks = zip(*(fn() for _ in range(3)))
    return Comparison(title, Timing(name, statistics.median(runs), list(runs), max(peaks)), None)


def _check(out: Path) -> None:
    summary = json.loads((out / "metrics_summary.json").read_text())["occupancy"]["AP"]
    analysis = json.loads((out / "metrics_analysis.json").read_text())["errors"]["AP"]
    for c, per_t in summary.items():
        for t, v in per_t.items():
            w = analysis[c][t]
            if not ((v is None and w is None) or (v is not None and w is not None and math.isclose(v, w,
                                                                                               abs_tol=0))):
                raise AssertionError(f"AP {c}@{t}: summary {v} != analysis {w}")


def _load_per_sample(out: Path) -> tuple[float, float]:
    code = ("import sys, time; t0 = time.perf_counter(); from guide_bench import results; "
            "df = results.load(sys.argv[1]).per_sample(); "
            "print('LOAD_S', time.perf_counter() - t0, len(df))")
    r = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        raise RuntimeError(r.stderr[-2000:])
    s = float(r.stdout.split("LOAD_S")[1].split()[0])
    return s, 0.0


def run(quick: bool = False) -> list[Comparison]:
    n = 300 if quick else 6000
    store_path, preds_path = _inputs(n)
    out_a = Path(tempfile.mkdtemp(prefix="bench_analysis_"))
    out_b = Path(tempfile.mkdtemp(prefix="bench_noanalysis_"))
    _score(preds_path, store_path, out_a, [])  # warm the numba cache, and the files to check
    _check(out_a)
    with_a = _timed(f"score with the analysis, {n} samples", "score (subprocess)",
                    lambda: _score(preds_path, store_path, out_a, []))
    without = _timed(f"score --no-analysis, {n} samples", "score --no-analysis (subprocess)",
                     lambda: _score(preds_path, store_path, out_b, ["--no-analysis"]))
    load = _timed(f"results.load(run).per_sample(), {n} samples, including imports (subprocess)",
                  "per_sample() load", lambda: _load_per_sample(out_a))
    print(f"analysis adds {with_a.fast.median_s - without.fast.median_s:.1f} s wall "
          f"({with_a.fast.median_s / without.fast.median_s:.2f}x the score command)", flush=True)
    _stages(store_path, preds_path)
    return [with_a, without, load]


def _stages(store_path: Path, preds_path: Path) -> None:
    """CPU seconds of each stage, in this process (numba already compiled by the runs above)."""
    from guide_bench.core.protocol import load_protocol
    from guide_bench.formats.gt_store import read_gt_store
    from guide_bench.formats.predictions import read_predictions
    from metrics import accumulate, compute
    from metrics.analysis import accumulate_analysis
    from metrics.breakdown import all_breakdowns
    from metrics.errors import error_breakdown
    from metrics.per_sample import per_sample_table

    p = load_protocol()
    store, preds = read_gt_store(store_path), read_predictions(preds_path, p)
    out = {}

    def timed(name, fn):
        t0 = time.process_time()
        res = fn()
        out[name] = time.process_time() - t0
        return res

    stats = timed("accumulate (scoring pass)", lambda: accumulate(store, preds, p))
    timed("compute", lambda: compute(stats, p))
    a = timed("accumulate_analysis (analysis pass)", lambda: accumulate_analysis(store, preds, p))
    timed("error_breakdown", lambda: error_breakdown(a, p))
    timed("all_breakdowns", lambda: all_breakdowns(a, p))
    timed("per_sample_table", lambda: per_sample_table(stats, p, store.sample_token, a))
    for k, v in out.items():
        print(f"  CPU {k:<38} {v:6.2f} s", flush=True)
