"""Confidence intervals by resampling scenes (samples of a scene are correlated, so scenes are the unit).

A replicate draws scenes with replacement; a scene drawn k times contributes its predictions
and GTs k times. Each AP is recomputed from the pooled order of the full run with every
prediction repeated by its scene's count (copies adjacent), which is the pooled list of the
resampled split. Numbers are the headline numbers of metrics_summary.json, keyed by their
dotted path there (``occupancy.mAP_occ.10``).
"""

from __future__ import annotations

import numpy as np

from guide_bench.core.interrupt import Progress
from metrics import crowding as crowding_mod
from metrics.ap import average_precision
from metrics.data_classes import OccupancyStats
from metrics.miou import iou_per_class
from metrics.occupancy import nanmean, pooled_orders, pred_rows


class _Prepared:
    """Per class: prediction rows in pooled order; per threshold: their TP flags."""

    def __init__(self, stats: OccupancyStats, protocol):
        self.stats, self.protocol = stats, protocol
        rows = pred_rows(stats)
        orders = pooled_orders(stats, protocol.occupancy_map.tie_order == "later_first")
        # gathered once: per class, the sample row and TP flags (per threshold) in pooled order
        self.rows = [rows[o] for o in orders]
        self.tp = [[np.ascontiguousarray(stats.pred_tp[o, t]) for t in range(len(stats.thresholds))]
                   for o in orders]
        self.scenes, self.scene_of_row = np.unique(stats.sample_scene, return_inverse=True)
        self.levels = crowding_mod.sample_levels(stats.n_gt.sum(axis=1), protocol.crowding)

    def values(self, w_row: np.ndarray) -> dict[str, float]:
        """Headline numbers with sample rows weighted by ``w_row`` (integer counts)."""
        st, pr = self.stats, self.protocol
        occ = pr.occupancy_map
        ap = {}
        for c, name in enumerate(st.class_names):
            reps = w_row[self.rows[c]]
            npos = int((st.n_gt[:, c] * w_row).sum())
            for t, thr in enumerate(st.thresholds):
                tp = np.repeat(self.tp[c][t], reps)
                ap[name, thr] = average_precision(tp, npos, occ.ap_recall_points, occ.ap_min_recall,
                                                  occ.ap_min_precision)[0]
        out = {f"occupancy.AP.{name}.{thr:g}": v for (name, thr), v in ap.items()}  # per-class bars
        for key, names in occ.class_sets.items():
            per_t = [nanmean(ap[c, thr] for c in names) for thr in st.thresholds]
            for thr, v in zip(st.thresholds, per_t):
                out[f"occupancy.mAP.{key}.{thr:g}"] = v
            out[f"occupancy.mAP_occ.{key}"] = float(np.mean(per_t))
        ious = iou_per_class(*((a * w_row[:, None]).sum(0) for a in (st.miou_tp, st.miou_pred, st.miou_gt)))
        iou = dict(zip(st.miou_classes, ious))
        out[f"occupancy.miou.mIoU_{len(pr.miou.classes)}"] = nanmean(iou[c] for c in pr.miou.classes)
        out["occupancy.miou.general"] = nanmean(iou[c] for c in pr.miou.general_classes)
        cr = pr.crowding
        t_idx = st.thresholds.index(cr.iou_threshold)
        names = pr.class_set(cr.class_set)
        for lvl in crowding_mod.LEVELS:
            w = np.where(self.levels == lvl, w_row, 0)
            aps = []
            for c, name in enumerate(st.class_names):
                if name not in names:
                    continue
                tp = np.repeat(self.tp[c][t_idx], w[self.rows[c]])
                npos = int((st.n_gt[:, c] * w).sum())
                aps.append(average_precision(tp, npos, occ.ap_recall_points, occ.ap_min_recall,
                                             occ.ap_min_precision)[0])
            out[f"occupancy.crowding.{lvl}.mAP_{cr.iou_threshold:g}"] = nanmean(aps)
        return out

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """Per-row weights of one replicate: how often each row's scene was drawn."""
        n = len(self.scenes)
        counts = rng.multinomial(n, np.full(n, 1.0 / n))
        return counts[self.scene_of_row].astype(np.int64)


def bootstrap(stats: OccupancyStats, protocol, n: int, seed: int = 0, progress: bool = False) -> dict:
    """95% percentile intervals of the headline numbers over ``n`` scene resamples."""
    if n < 2:
        raise ValueError(f"--bootstrap needs at least 2 replicates, got {n}")
    prep = _Prepared(stats, protocol)
    rng = np.random.default_rng(seed)
    replicates = Progress(range(n), unit="resamples", desc="bootstrap", disable=not progress)
    draws = [prep.values(prep.draw(rng)) for _ in replicates]
    ci = {}
    for key in draws[0]:
        vals = np.array([d[key] for d in draws], dtype=float)
        vals = vals[~np.isnan(vals)]
        ci[key] = [float(np.percentile(vals, 2.5)), float(np.percentile(vals, 97.5))] if len(vals) else None
    return {"n": n, "seed": seed, "unit": "scene", "n_scenes": int(len(prep.scenes)), "ci95": ci}


def paired_bootstrap(stats_a: OccupancyStats, stats_b: OccupancyStats, protocol, key: str, n: int,
                     seed: int = 0, progress: bool = False) -> dict:
    """Does run A beat run B on ``key``? Both resampled with the same scenes in every replicate."""
    if not np.array_equal(stats_a.sample_index, stats_b.sample_index):
        raise ValueError("paired bootstrap needs both runs scored on the same samples")
    pa, pb = _Prepared(stats_a, protocol), _Prepared(stats_b, protocol)
    ones = np.ones(stats_a.n_samples, np.int64)
    va, vb = pa.values(ones)[key], pb.values(ones)[key]
    rng = np.random.default_rng(seed)
    diffs = []
    for _ in Progress(range(n), unit="resamples", desc="paired bootstrap", disable=not progress):
        w = pa.draw(rng)
        diffs.append(pa.values(w)[key] - pb.values(w)[key])
    d = np.array(diffs, dtype=float)
    d = d[~np.isnan(d)]
    lo, hi = (float(np.percentile(d, 2.5)), float(np.percentile(d, 97.5))) if len(d) else (np.nan, np.nan)
    return {"key": key, "a": va, "b": vb, "diff": va - vb, "ci95": [lo, hi], "n": n, "seed": seed,
            "p_a_not_better": float(np.mean(d <= 0)) if len(d) else float("nan"),
            "n_scenes": int(len(pa.scenes))}
