"""nuScenes-style average precision (docs/protocol.md section 3), as the released GUIDE code computes it."""

from __future__ import annotations

import numpy as np

from guide_bench.core.errors import UserError


def precision_recall(tp_sorted: np.ndarray, npos: int) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative recall and precision of predictions already in score order.

    ``tp_sorted`` may be bool or a weight-free 0/1 array; ``npos`` > 0.
    """
    tp = np.cumsum(tp_sorted, dtype=np.int64).astype(float)
    fp = np.arange(1, len(tp) + 1, dtype=float) - tp
    prec = tp / (fp + tp)
    rec = tp / float(npos)
    return rec, prec


def interpolated_precision(rec: np.ndarray, prec: np.ndarray, n_points: int) -> np.ndarray:
    """Precision at ``n_points`` evenly spaced recalls in [0, 1]: np.interp, right=0, no envelope.

    No predictions at all gives an all-zero curve (the released code's "no match" case).
    """
    if len(rec) == 0:
        return np.zeros(n_points)
    return np.interp(np.linspace(0, 1, n_points), rec, prec, right=0)


def calc_ap(prec_interp: np.ndarray, min_recall: float, min_precision: float) -> float:
    """Mean of the interpolated precision above ``min_recall``, less ``min_precision``, rescaled.

    The first ``round((n-1) * min_recall) + 1`` points (recall <= min_recall) are dropped.
    """
    if not 0 <= min_precision < 1 or not 0 <= min_recall <= 1:
        raise UserError(f"calc_ap: min_recall {min_recall} / min_precision {min_precision} out of range")
    n = len(prec_interp)
    prec = np.array(prec_interp, dtype=float)[round((n - 1) * min_recall) + 1 :]
    prec -= min_precision
    prec[prec < 0] = 0
    return float(np.mean(prec)) / (1.0 - min_precision)


def average_precision(
    tp_sorted: np.ndarray, npos: int, n_points: int, min_recall: float, min_precision: float
) -> tuple[float, np.ndarray]:
    """(AP, interpolated precision curve); AP is NaN when there is no GT (npos == 0)."""
    if npos == 0:
        return float("nan"), np.full(n_points, np.nan)
    curve = interpolated_precision(*precision_recall(tp_sorted, npos), n_points)  # no predictions: zeros
    return calc_ap(curve, min_recall, min_precision), curve
