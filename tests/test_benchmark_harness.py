import time

from benchmarks.harness import compare


def test_compare_reports_ratio_of_medians():
    c = compare("sleep", lambda: time.sleep(0.001), lambda: time.sleep(0.005), repeat=3)
    assert c.reference.median_s > c.fast.median_s
    assert c.ratio > 1.5
    assert "speed-up" in c.format()
