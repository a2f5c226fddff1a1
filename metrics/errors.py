"""TIDE-style error breakdown on the protocol's own matching (docs/analysis.md).

At each IoU threshold t, with b the protocol's ``analysis.background_iou``, a false positive
is exactly one of (first that applies):

- ``duplicate``: IoU > t with a GT of its class, which a higher-ranked prediction had taken
  (greedy matching never leaves such a GT free);
- ``classification``: IoU > t with a GT of another class;
- ``localisation``: right class, b < IoU <= t with a GT of its class;
- ``both``: wrong class and poorly localised, b < IoU <= t with a GT of another class only;
- ``background``: IoU <= b with every GT of the sample.

A GT that no prediction took at t is ``missed``. IoUs are the best over all GTs of the
sample (taken or not), after mask_camera. At t = b localisation and both are empty.

The oracle of a type fixes all errors of that type and nothing else, then recomputes AP with
the protocol's AP and the protocol's means; dAP = fixed - actual. Fixes:

- duplicate, both, background: the false positive is removed from its class's list;
- localisation: the false positive becomes a TP of its best same-class GT if that GT is
  still untaken (only the highest-ranked such prediction per GT), otherwise it is removed;
- classification: removed from its class's list; if its best other-class GT is untaken, the
  highest-ranked such prediction per GT is added as a TP to that GT's class's list (at its
  score);
- missed: the missed GTs leave the number of positives (npos = TPs); a class with no TP
  keeps AP 0;
- false_positives (not a type, TIDE's FP bound): every false positive removed.

The oracles overlap (a GT can be missed and the target of a localisation error), so the dAPs
do not add up, as in TIDE.
"""

from __future__ import annotations

import numpy as np

from guide_bench.core.errors import UserError
from metrics.analysis import AnalysisStats, class_orders, pooled_ranks
from metrics.ap import average_precision
from metrics.occupancy import nanmean
from metrics.schema import thr_key

FP_TYPES = ("classification", "localisation", "both", "duplicate", "background")
ERROR_TYPES = (*FP_TYPES, "missed")
ORACLES = (*ERROR_TYPES, "false_positives")
TP_CODE = -1


def fp_types(a: AnalysisStats, background_iou: float) -> np.ndarray:
    """(P, T) int8: -1 for a TP, else the index of its type in :data:`FP_TYPES`."""
    P, T = a.pred_match.shape
    out = np.full((P, T), TP_CODE, np.int8)
    same, other = a.pred_same_iou, a.pred_other_iou
    for t, thr in enumerate(a.thresholds):
        fp = a.pred_match[:, t] < 0
        conds = [other > thr, same > background_iou, other > background_iou]  # cls, loc, both
        code = np.full(P, FP_TYPES.index("background"), np.int8)
        for name, cond in reversed(list(zip(("classification", "localisation", "both"), conds))):
            code[cond] = FP_TYPES.index(name)
        code[same > thr] = FP_TYPES.index("duplicate")
        out[fp, t] = code[fp]
    return out


def _ap(tp, npos, occ) -> float:
    return average_precision(np.asarray(tp, bool), npos, occ.ap_recall_points, occ.ap_min_recall,
                             occ.ap_min_precision)[0]


class _ClassLists:
    """Per class: prediction rows in pooled order; GT counts; what every oracle needs."""

    def __init__(self, a: AnalysisStats, protocol):
        self.a, self.occ = a, protocol.occupancy_map
        self.later_first = self.occ.tie_order == "later_first"
        self.codes = fp_types(a, protocol.analysis.background_iou)
        self.gt_matched = a.gt_matched
        self.npos = np.bincount(a.gt_label, minlength=len(a.class_names))
        self.orders = class_orders(a, self.later_first)
        self._lists, self._reclassified = {}, {}

    def lists(self, c: int, t: int) -> tuple[np.ndarray, np.ndarray]:
        """TP flags and FP type codes of class c's list at threshold t, in pooled order."""
        if (c, t) not in self._lists:
            o = self.orders[c]
            self._lists[c, t] = (self.a.pred_match[o, t] >= 0, self.codes[o, t])
        return self._lists[c, t]

    def fixed_ap(self, oracle: str, c: int, t: int) -> float:
        a, occ, npos = self.a, self.occ, int(self.npos[c])
        o = self.orders[c]
        tp, code = self.lists(c, t)
        if oracle in ("duplicate", "both", "background"):
            keep = code != FP_TYPES.index(oracle)
            return _ap(tp[keep], npos, occ)
        if oracle == "false_positives":
            return _ap(tp[tp], npos, occ)
        if oracle == "missed":
            return _ap(tp, int(tp.sum()) if tp.any() else npos, occ)
        if oracle == "localisation":
            loc = np.flatnonzero(code == FP_TYPES.index("localisation"))
            target = a.pred_same_gt[o[loc]]
            free = ~self.gt_matched[target, t]
            _, first = np.unique(target[free], return_index=True)  # loc is in rank order
            winners = loc[free][first]
            tp, keep = tp.copy(), code != FP_TYPES.index("localisation")
            tp[winners] = keep[winners] = True
            return _ap(tp[keep], npos, occ)
        if oracle == "classification":
            keep = code != FP_TYPES.index("classification")
            added = self.reclassified(c, t)
            flags = np.insert(tp[keep], self.insert_positions(o[keep], added), True)
            return _ap(flags, npos, occ)
        raise UserError(f"unknown oracle {oracle!r}")

    def insert_positions(self, kept: np.ndarray, added: np.ndarray) -> np.ndarray:
        """Where each of ``added`` (rows in pooled order) goes in ``kept`` (rows in pooled order):
        the number of kept rows ranked strictly before it (descending score, then the protocol's
        tie order on (sample, instance)), from the dense ranks of the one pooled sort."""
        dense = pooled_ranks(self.a, self.later_first)[2]
        return np.searchsorted(dense[kept], dense[added], "left").astype(np.int64)

    def order_index(self, rows: np.ndarray) -> np.ndarray:
        """The permutation that puts ``rows`` (ascending) in pooled order."""
        return np.argsort(pooled_ranks(self.a, self.later_first)[1][rows], kind="stable")

    def reclassified(self, c: int, t: int) -> np.ndarray:
        """Rows of classification errors (any class) whose untaken best GT is of class c, one per GT
        (the highest-ranked), in pooled order."""
        a = self.a
        if t not in self._reclassified:
            cand = np.flatnonzero(self.codes[:, t] == FP_TYPES.index("classification"))
            cand = cand[~self.gt_matched[a.pred_other_gt[cand], t]]
            cand = cand[self.order_index(cand)]
            _, first = np.unique(a.pred_other_gt[cand], return_index=True)
            self._reclassified[t] = np.sort(first)  # positions in cand, so still in pooled order
            self._reclassified[t] = cand[self._reclassified[t]]
        cand = self._reclassified[t]
        return cand[a.gt_label[a.pred_other_gt[cand]] == c]


def _set_means(ap: dict, protocol, thresholds) -> tuple[dict, dict]:
    """(mAP per set and threshold, mAP_occ per set) of ap[(class, t)], NaN classes left out."""
    mAP, occ = {}, {}
    for key, names in protocol.occupancy_map.class_sets.items():
        mAP[key] = {thr: nanmean(ap[c, thr] for c in names) for thr in thresholds}
        occ[key] = float(np.mean(list(mAP[key].values())))
    return mAP, occ


def error_breakdown(a: AnalysisStats, protocol) -> dict:
    """Counts per threshold, class and type, and every oracle's AP and mAP_occ gain (JSON-ready keys)."""
    lists = _ClassLists(a, protocol)
    names, ths = a.class_names, a.thresholds
    key = thr_key
    counts = {}
    for t, thr in enumerate(ths):
        per = {}
        for c, name in enumerate(names):
            code = lists.codes[lists.orders[c], t]
            row = {"tp": int((code == TP_CODE).sum())}
            row.update({typ: int((code == i).sum()) for i, typ in enumerate(FP_TYPES)})
            row["missed"] = int(((a.gt_label == c) & ~lists.gt_matched[:, t]).sum())
            per[name] = row
        counts[key(thr)] = per
    occ = protocol.occupancy_map
    base = {(name, thr): _ap(a.pred_match[lists.orders[c], t] >= 0, int(lists.npos[c]), occ)
            for c, name in enumerate(names) for t, thr in enumerate(ths)}
    base_mAP, base_occ = _set_means(base, protocol, ths)
    fixed_ap, dmap, docc = {}, {}, {}
    for oracle in ORACLES:
        ap = {(name, thr): lists.fixed_ap(oracle, c, t) for c, name in enumerate(names)
              for t, thr in enumerate(ths)}
        mAP, occ = _set_means(ap, protocol, ths)
        fixed_ap[oracle] = {n: {key(thr): ap[n, thr] for thr in ths} for n in names}
        dmap[oracle] = {s: {key(thr): mAP[s][thr] - base_mAP[s][thr] for thr in ths} for s in mAP}
        docc[oracle] = {s: occ[s] - base_occ[s] for s in occ}
    return {"background_iou": protocol.analysis.background_iou, "types": list(ERROR_TYPES),
            "oracles": list(ORACLES), "counts": counts,
            "AP": {n: {key(thr): base[n, thr] for thr in ths} for n in names},
            "mAP_occ": base_occ, "AP_fixed": fixed_ap, "dmAP": dmap, "dmAP_occ": docc}
