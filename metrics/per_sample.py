"""Per-sample results (docs/analysis.md): per sample and IoU threshold TP / FP / FN, GT count,
crowding level, the sample's contribution to mIoU and, with the analysis pass, its error types.

A sample's contribution to mIoU is mIoU(split) - mIoU(split without the sample), both
ratio-of-sums over the split as the protocol defines it (positive: the sample raises mIoU).
"""

from __future__ import annotations

import numpy as np

from guide_bench.core.errors import UserError
from metrics import crowding as crowding_mod
from metrics.data_classes import OccupancyStats
from metrics.miou import iou_per_class
from metrics.occupancy import pred_rows

COLUMNS = ("sample", "threshold", "n_gt", "crowding_level", "n_pred", "tp", "fp", "fn",
           "miou_tp", "miou_fp", "miou_fn", "miou_contribution")


def miou_contribution(stats: OccupancyStats, protocol) -> np.ndarray:
    """(S,) mIoU over the protocol's mIoU classes minus the same without each sample."""
    k = [stats.miou_classes.index(c) for c in protocol.miou.classes]
    tp, pred, gt = (getattr(stats, f"miou_{n}")[:, k] for n in ("tp", "pred", "gt"))
    full = _nanmean_rows(iou_per_class(tp.sum(0), pred.sum(0), gt.sum(0))[None, :])[0]
    loo_tp, loo_pred, loo_gt = tp.sum(0) - tp, pred.sum(0) - pred, gt.sum(0) - gt
    denom = loo_pred + loo_gt - loo_tp
    with np.errstate(invalid="ignore", divide="ignore"):
        loo = np.where(denom > 0, loo_tp / np.maximum(denom, 1), np.nan)
    return full - _nanmean_rows(loo)


def _nanmean_rows(x: np.ndarray) -> np.ndarray:
    n = (~np.isnan(x)).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.nansum(x, 1) / np.maximum(n, 1), np.nan)


def per_sample_table(stats: OccupancyStats, protocol, sample_tokens, analysis=None) -> dict[str, np.ndarray]:
    """Columns (:data:`COLUMNS`, plus one per error type with ``analysis``) of S x T rows,
    sample-major. ``sample_tokens``: the store's tokens by position."""
    S, T = stats.n_samples, len(stats.thresholds)
    rows = pred_rows(stats)
    n_gt = stats.n_gt.sum(axis=1)
    tp = np.stack([np.bincount(rows, weights=stats.pred_tp[:, t], minlength=S) for t in range(T)], 1)
    n_pred = np.bincount(rows, minlength=S)
    m_tp = stats.miou_tp.sum(1)
    cols = {
        "sample": np.repeat(np.asarray(sample_tokens)[stats.sample_index].astype(str), T),
        "threshold": np.tile(np.asarray(stats.thresholds, float), S),
        "n_gt": np.repeat(n_gt, T),
        "crowding_level": np.repeat(crowding_mod.sample_levels(n_gt, protocol.crowding), T),
        "n_pred": np.repeat(n_pred, T),
        "tp": tp.astype(np.int64).ravel(),
        "fp": (n_pred[:, None] - tp).astype(np.int64).ravel(),
        "fn": (n_gt[:, None] - tp).astype(np.int64).ravel(),
        "miou_tp": np.repeat(m_tp, T),
        "miou_fp": np.repeat(stats.miou_pred.sum(1) - m_tp, T),
        "miou_fn": np.repeat(stats.miou_gt.sum(1) - m_tp, T),
        "miou_contribution": np.repeat(miou_contribution(stats, protocol), T),
    }
    if analysis is not None:
        cols.update(_error_columns(stats, analysis, protocol))
    return cols


def _error_columns(stats: OccupancyStats, a, protocol) -> dict[str, np.ndarray]:
    from metrics.errors import FP_TYPES, fp_types

    if not np.array_equal(a.sample_index, stats.sample_index):
        raise UserError("analysis and occupancy statistics cover different samples")
    S, T = stats.n_samples, len(stats.thresholds)
    row_of = np.full(int(stats.sample_index.max()) + 1 if S else 0, -1, np.int64)
    row_of[stats.sample_index] = np.arange(S)
    codes = fp_types(a, protocol.analysis.background_iou)
    prow, grow = row_of[a.pred_sample], row_of[a.gt_sample]
    out = {}
    for i, typ in enumerate(FP_TYPES):
        out[typ] = np.stack([np.bincount(prow, weights=codes[:, t] == i, minlength=S) for t in range(T)],
                            1).astype(np.int64).ravel()
    matched = a.gt_matched
    out["missed"] = np.stack([np.bincount(grow, weights=~matched[:, t], minlength=S) for t in range(T)],
                             1).astype(np.int64).ravel()
    return out


def worst_samples(table: dict, n: int, threshold: float) -> list[int]:
    """Row indices (at ``threshold``) of the n samples with the most errors (FP + FN), ties by
    the lowest mIoU contribution, then by token."""
    sel = np.flatnonzero(np.isclose(table["threshold"], threshold))
    err = table["fp"][sel] + table["fn"][sel]
    order = np.lexsort((table["sample"][sel], table["miou_contribution"][sel], -err))
    return sel[order[:n]].tolist()
