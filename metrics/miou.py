"""Foreground semantic occupancy mIoU (docs/protocol.md section 4): a ratio of sums over the split."""

from __future__ import annotations

import numpy as np


def iou_per_class(tp: np.ndarray, pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """IoU_k = TP / (TP + FP + FN) from split-wide counts; NaN where the class is never seen.

    ``tp``, ``pred`` (voxels predicted k), ``gt`` (voxels of GT k) are (K,) sums over samples;
    FP = pred - TP, FN = gt - TP.
    """
    tp, pred, gt = (np.asarray(a, dtype=np.int64) for a in (tp, pred, gt))
    denom = pred + gt - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denom > 0, tp / np.maximum(denom, 1), np.nan)

