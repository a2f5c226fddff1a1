"""Pins the benchmark harness: ratio = reference median / fast median, output checks, run order."""

import time

from benchmarks.harness import Comparison, Timing, compare


def test_ratio_is_reference_median_over_fast_median():
    c = Comparison("t", Timing("fast", 0.002, [0.002], 0.0), Timing("reference", 0.01, [0.01], 0.0))
    assert c.ratio == 0.01 / 0.002
    assert "speed-up (reference / fast): 5.0x" in c.format()


def test_compare_times_fast_before_the_reference_first_runs_and_checks_the_outputs():
    seen, calls = [], []

    def check(fast, ref):
        seen.append((fast, ref))

    def fast():
        calls.append("f")
        return time.sleep(0.002) or "f"

    def ref():
        calls.append("r")
        return time.sleep(0.02) or "r"

    c = compare("sleep", fast, ref, check, repeat=3)
    assert seen == [("f", "r")]
    # warm-up + 3 timed + the tracemalloc run of fast, then the check's pair, then the reference's
    assert calls[:5] == ["f"] * 5 and calls[5:7] == ["f", "r"] and set(calls[7:]) == {"r"}
    # sleep never returns early, so the medians have hard lower bounds (no timing flakiness)
    assert c.fast.median_s >= 0.002 and c.reference.median_s >= 0.02
    assert len(c.fast.runs) == 3 and len(c.reference.runs) == 3
