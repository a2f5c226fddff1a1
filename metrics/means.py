"""The mean the metrics report over classes (or thresholds): NaN entries, classes without GT
or predictions, are left out; NaN when nothing is left."""

from __future__ import annotations

import numpy as np


def nanmean(values) -> float:
    """Mean of the non-NaN entries of ``values`` (any shape, float64), NaN if there are none."""
    vals = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, dtype=np.float64)
    vals = vals[~np.isnan(vals)]
    return float(vals.mean()) if vals.size else float("nan")
