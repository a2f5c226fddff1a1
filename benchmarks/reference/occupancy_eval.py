"""The released evaluation algorithm restated plainly (PROTOCOL.md sections 3-5), as the tests' reference.

Deliberately slow and obvious: python sets for IoU, one greedy loop per class over the pooled,
sorted predictions, nuScenes-style AP from np.interp. Predictions: ``{token: [(label, score,
voxels), ...]}`` with voxels any iterable of linear indices. No code is shared with metrics/.
"""

from __future__ import annotations

import numpy as np


def _iou(a: set, b: set) -> float:
    union = len(a | b)
    return len(a & b) / union if union > 0 else 0


def _gt_and_preds(store, preds, samples):
    gts, pooled = {}, []
    for s in samples:
        token = str(store.sample_token[s])
        cam = set(np.flatnonzero(store.camera_mask(s)).tolist())
        gts[token] = [{"label": int(store.inst_label[n]), "occ": set(store.voxels(n).tolist())}
                      for n in range(store.inst_offsets[s], store.inst_offsets[s + 1])]
        for label, score, voxels in preds.get(token, []):
            pooled.append({"label": int(label), "score": float(score), "sample": token,
                           "occ": {int(v) for v in voxels} & cam})
    return gts, pooled


def _class_tp(pooled, gts, class_id, thr, later_first=True):
    """TP flags (in pooled score order) and the number of positives of one class."""
    npos = sum(1 for g in gts.values() for x in g if x["label"] == class_id)
    mine = [p for p in pooled if p["label"] == class_id]
    keyed = sorted((p["score"], i) for i, p in enumerate(mine))
    order = [i for _, i in keyed][::-1] if later_first else \
        [i for _, i in sorted(((-p["score"], i) for i, p in enumerate(mine)))]
    taken, tps = set(), []
    for i in order:
        p = mine[i]
        best, best_g = 0, None
        for g_idx, g in enumerate(gts[p["sample"]]):
            if g["label"] == class_id and (p["sample"], g_idx) not in taken:
                iou = _iou(g["occ"], p["occ"])
                if iou > best:
                    best, best_g = iou, g_idx
        if best > thr:
            taken.add((p["sample"], best_g))
            tps.append(1)
        else:
            tps.append(0)
    return tps, npos


def reference_ap(tps, npos) -> float:
    if npos == 0:
        return float("nan")
    if sum(tps) == 0:
        return 0.0
    tp = np.cumsum(tps).astype(float)
    fp = np.cumsum([1 - t for t in tps]).astype(float)
    prec = np.interp(np.linspace(0, 1, 101), tp / npos, tp / (tp + fp), right=0)
    prec = prec[11:] - 0.1
    prec[prec < 0] = 0
    return float(np.mean(prec)) / 0.9


def _mean(values):
    vals = [v for v in values if not np.isnan(v)]
    return sum(vals) / len(vals) if vals else float("nan")


def reference_map(store, preds, protocol, samples=None, thresholds=None):
    """{"AP": {class: {thr: ap}}, "mAP": {set: {thr: x}}, "mAP_occ": {set: x}, "npos", "tp"}."""
    samples = range(store.n_samples) if samples is None else samples
    thresholds = protocol.occupancy_map.iou_thresholds if thresholds is None else thresholds
    later_first = protocol.occupancy_map.tie_order == "later_first"
    gts, pooled = _gt_and_preds(store, preds, samples)
    ap, npos, ntp = {}, {}, {}
    for c, name in enumerate(protocol.detection_classes):
        ap[name], ntp[name] = {}, {}
        for t in thresholds:
            tps, npos[name] = _class_tp(pooled, gts, c, t, later_first)
            ap[name][t] = reference_ap(tps, npos[name])
            ntp[name][t] = sum(tps)
    mAP = {k: {t: _mean([ap[c][t] for c in names]) for t in thresholds}
           for k, names in protocol.occupancy_map.class_sets.items()}
    mAP_occ = {k: sum(d.values()) / len(d) for k, d in mAP.items()}
    return {"AP": ap, "mAP": mAP, "mAP_occ": mAP_occ, "npos": npos, "tp": ntp}


def reference_miou(store, preds, protocol, samples=None):
    """Per-class IoU (ratio of sums) with the highest-scoring instance owning each voxel."""
    samples = range(store.n_samples) if samples is None else samples
    names = list(protocol.miou.classes)
    sign = 1 if protocol.occupancy_map.tie_order == "later_first" else -1  # ties: who ranks first owns
    tp = dict.fromkeys(names, 0)
    fp = dict.fromkeys(names, 0)
    fn = dict.fromkeys(names, 0)
    for s in samples:
        token = str(store.sample_token[s])
        cam = set(np.flatnonzero(store.camera_mask(s)).tolist())
        owner = {}
        for i, (label, score, voxels) in enumerate(preds.get(token, [])):
            for v in set(int(x) for x in voxels) & cam:
                if v not in owner or (float(score), sign * i) > owner[v][:2]:
                    owner[v] = (float(score), sign * i, protocol.detection_classes[int(label)])
        fg_idx, fg_cls = store.foreground(s)
        gt = {int(v): protocol.occ3d_classes[int(c)] for v, c in zip(fg_idx, fg_cls)}
        for v in set(owner) | set(gt):
            p = owner[v][2] if v in owner else None
            g = gt.get(v)
            if p == g and p in tp:
                tp[p] += 1
            else:
                if p in fp:
                    fp[p] += 1
                if g in fn:
                    fn[g] += 1
    iou = {c: tp[c] / (tp[c] + fp[c] + fn[c]) if tp[c] + fp[c] + fn[c] else float("nan") for c in names}
    return {"per_class": iou, "mIoU": _mean([iou[c] for c in names]),
            "general": _mean([iou[c] for c in protocol.miou.general_classes]),
            "counts": {c: (tp[c], fp[c], fn[c]) for c in names}}


def reference_crowding(store, preds, protocol):
    cr = protocol.crowding
    n = np.diff(store.inst_offsets)
    out = {}
    for lvl in ("low", "medium", "high"):
        keep = [s for s in range(store.n_samples) if cr.level(int(n[s])) == lvl]
        res = reference_map(store, preds, protocol, keep, thresholds=[cr.iou_threshold])
        names = protocol.class_set(cr.class_set)
        out[lvl] = {"n_samples": len(keep), "mAP": _mean([res["AP"][c][cr.iou_threshold] for c in names])}
    return out
