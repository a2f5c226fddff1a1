"""AP broken down by a GT property, COCO-style, on one shared matching (docs/analysis.md).

For a bin of a property (distance, size, visibility, class, crowding level): the positives
are the GTs in the bin; a TP counts if the GT it took is in the bin and is ignored otherwise;
a false positive counts if its own property (the centre, size, visibility of its voxels, its
class, its sample's level) is in the bin. The matching is the full run's (no re-matching per
bin), so every bin sees the same TP/FP decisions and the bins of a property partition the
predictions. AP and the means are the protocol's.
"""

from __future__ import annotations

import numpy as np

from metrics import crowding as crowding_mod
from metrics.analysis import AnalysisStats, class_orders
from metrics.ap import average_precision
from metrics.bins import assign_bins, bin_labels
from metrics.occupancy import nanmean
from metrics.schema import thr_key

PROPERTIES = ("distance", "size", "visibility", "class", "crowding")


def property_bins(a: AnalysisStats, prop: str, protocol) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(bin labels, bin of every GT, bin of every prediction by its own property)."""
    an = protocol.analysis
    if prop == "class":
        return list(a.class_names), a.gt_label.copy(), a.pred_label.copy()
    if prop == "crowding":
        levels = list(crowding_mod.LEVELS)
        lvl_of = dict(zip(a.sample_index.tolist(), a.sample_level.tolist()))
        code = {lv: i for i, lv in enumerate(levels)}
        by_pos = np.full(int(a.sample_index.max()) + 1 if len(a.sample_index) else 0, -1, np.int64)
        for s, lv in lvl_of.items():
            by_pos[s] = code[lv]
        return levels, by_pos[a.gt_sample], by_pos[a.pred_sample]
    edges, gt_v, pred_v, unit = {
        "distance": (an.distance_bins_m, a.gt_dist, a.pred_dist, " m"),
        "size": (an.size_bins_voxels, a.gt_size, a.pred_size, ""),
        "visibility": (an.visibility_bins, a.gt_visibility, a.pred_visibility, ""),
    }[prop]
    return bin_labels(edges, unit), assign_bins(gt_v, edges), assign_bins(pred_v, edges)


def breakdown(a: AnalysisStats, protocol, prop: str) -> dict:
    """Per bin: npos, per class and threshold AP / counts, mAP per class set, mean PR curve."""
    occ = protocol.occupancy_map
    later_first = occ.tie_order == "later_first"
    labels, gt_bin, pred_bin = property_bins(a, prop, protocol)
    n_pts = occ.ap_recall_points
    key = thr_key
    orders = class_orders(a, later_first)
    B = len(labels)
    gt_bin_or_none = np.append(gt_bin, -1)  # index -1 (no GT) -> no bin
    bin_dtype = np.int8 if B < 127 else np.int64
    npos = np.zeros((B, len(a.class_names)), np.int64)
    inside = gt_bin >= 0
    np.add.at(npos, (gt_bin[inside], a.gt_label[inside]), 1)
    # per class and threshold, every prediction's bin (its GT's for a TP, its own for a FP), then the
    # bins' lists in pooled order by one stable sort: each bin is a subsequence of the class's list
    lists = {}
    for c in range(len(a.class_names)):
        o = orders[c]
        for t in range(len(a.thresholds)):
            m = a.pred_match[o, t]
            b = np.where(m >= 0, gt_bin_or_none[m], pred_bin[o]).astype(bin_dtype)
            perm = np.argsort(b, kind="stable")  # a radix sort for 8-bit bins
            bounds = np.searchsorted(b[perm], np.arange(B + 1))
            tp = (m >= 0)[perm]
            lists[c, t] = [tp[bounds[k]:bounds[k + 1]] for k in range(B)]
    out = {"labels": labels, "bins": {}}
    for k, lab in enumerate(labels):
        per_class, curves = {}, {}
        for c, name in enumerate(a.class_names):
            per_class[name] = {}
            for t, thr in enumerate(a.thresholds):
                tp = lists[c, t][k]
                ap, curve = average_precision(tp, int(npos[k, c]), n_pts, occ.ap_min_recall,
                                              occ.ap_min_precision)
                per_class[name][key(thr)] = {"AP": ap, "npos": int(npos[k, c]), "n_pred": int(len(tp)),
                                             "tp": int(tp.sum())}
                curves[name, thr] = curve
        mAP, mAP_occ, mean_pr = {}, {}, {}
        for s, names in occ.class_sets.items():
            mAP[s] = {key(thr): nanmean(per_class[n][key(thr)]["AP"] for n in names) for thr in a.thresholds}
            mAP_occ[s] = float(np.mean(list(mAP[s].values())))
            mean_pr[s] = {key(thr): _mean_curve([curves[n, thr] for n in names]) for thr in a.thresholds}
        out["bins"][lab] = {"npos": int((gt_bin == k).sum()), "n_pred": int((pred_bin == k).sum()),
                            "per_class": per_class, "mAP": mAP, "mAP_occ": mAP_occ, "mean_precision": mean_pr}
    out["recall"] = np.linspace(0, 1, n_pts).tolist()
    out["gt_outside_bins"] = int((gt_bin < 0).sum())
    return out


def _mean_curve(curves) -> list:
    """Mean interpolated precision over the classes that have GT in the bin (NaN curves left out)."""
    arr = np.array([c for c in curves if not np.all(np.isnan(c))])
    return arr.mean(axis=0).tolist() if len(arr) else [float("nan")] * len(curves[0])


def all_breakdowns(a: AnalysisStats, protocol) -> dict:
    return {prop: breakdown(a, protocol, prop) for prop in PROPERTIES}
