"""Self-check of the harness: a numpy sum against a python loop over the same list."""

from __future__ import annotations

import numpy as np

from benchmarks.harness import compare


def run(quick: bool = False):
    n = 20_000 if quick else 1_000_000
    values = np.random.default_rng(0).random(n)
    as_list = values.tolist()

    def check(fast, ref):
        if not np.isclose(fast, ref):
            raise AssertionError(f"sums differ: {fast} vs {ref}")

    return [compare(f"sum of {n} floats", lambda: float(values.sum()), lambda: sum(as_list), check)]
