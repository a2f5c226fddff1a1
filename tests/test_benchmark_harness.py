import time

from benchmarks.harness import Comparison, Timing, compare


def test_ratio_is_reference_median_over_fast_median():
    c = Comparison("t", Timing("fast", 0.002, [0.002], 0.0), Timing("reference", 0.01, [0.01], 0.0))
    assert c.ratio == 0.01 / 0.002
    assert "speed-up (reference / fast): 5.0x" in c.format()


def test_compare_times_both_and_runs_the_check_first():
    seen = []

    def check(fast, ref):
        seen.append((fast, ref))

    c = compare("sleep", lambda: time.sleep(0.002) or "f", lambda: time.sleep(0.02) or "r", check, repeat=3)
    assert seen == [("f", "r")]
    # sleep never returns early, so the medians have hard lower bounds (no timing flakiness)
    assert c.fast.median_s >= 0.002 and c.reference.median_s >= 0.02
    assert len(c.fast.runs) == 3 and len(c.reference.runs) == 3
