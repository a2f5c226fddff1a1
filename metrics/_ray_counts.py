"""numba kernels of metrics.ray: a sample's kept rays and its RayIoU / RayPQ counts.

They run without the GIL, so that evaluate_rays' sample threads overlap all of a sample's
work, not only its casting. The plain numpy versions they replace are the test references
(benchmarks/reference/ray.py); every kernel gives their exact numbers.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_DENSE = 1 << 22  # value ranges up to this are compacted through a lookup table, larger by sorting


@njit(cache=True, nogil=True)
def kept_rays(gt, pred, gt_inst, pred_inst, vox, dist, free):
    """The rays whose GT hit is not free: (GT label, predicted label, GT distance, predicted
    distance, GT instance, predicted instance); an empty instance grid gives an empty array."""
    n = vox.shape[1]
    keep = np.empty(n, np.bool_)
    m = 0
    for i in range(n):
        keep[i] = gt[vox[0, i]] != free
        m += keep[i]
    g_lab, p_lab = np.empty(m, np.int64), np.empty(m, np.int64)
    g_d, p_d = np.empty(m, np.float32), np.empty(m, np.float32)
    with_g, with_p = len(gt_inst) > 0, len(pred_inst) > 0
    g_in, p_in = np.empty(m if with_g else 0, np.int64), np.empty(m if with_p else 0, np.int64)
    j = 0
    for i in range(n):
        if keep[i]:
            gv, pv = vox[0, i], vox[1, i]
            g_lab[j], p_lab[j] = gt[gv], pred[pv]
            g_d[j], p_d[j] = dist[0, i], dist[1, i]
            if with_g:
                g_in[j] = gt_inst[gv]
            if with_p:
                p_in[j] = pred_inst[pv]
            j += 1
    return g_lab, p_lab, g_d, p_d, g_in, p_in


@njit(cache=True, nogil=True)
def l1_errors(gt_dist, pred_dist):
    """|d_pred - d_gt| in float32, as the released code subtracts."""
    out = np.empty(len(gt_dist), np.float32)
    for i in range(len(out)):
        out[i] = abs(pred_dist[i] - gt_dist[i])
    return out


@njit(cache=True, nogil=True)
def iou_counts(g, p, l1, thr, n_classes):
    """Per class: GT rays, predicted rays, and per threshold (float32) the true positives
    (same class, ``l1 < thr``); labels outside [0, n_classes) are not counted."""
    gt_cnt, pred_cnt = np.zeros(n_classes, np.int64), np.zeros(n_classes, np.int64)
    tp = np.zeros((len(thr), n_classes), np.int64)
    for i in range(len(g)):
        gi, pi = g[i], p[i]
        if 0 <= pi < n_classes:
            pred_cnt[pi] += 1
        if 0 <= gi < n_classes:
            gt_cnt[gi] += 1
            if gi == pi:
                for j in range(len(thr)):
                    if l1[i] < thr[j]:
                        tp[j, gi] += 1
    return gt_cnt, pred_cnt, tp


@njit(cache=True, nogil=True)
def _compact(values, ok):
    """Dense ranks of ``values[ok]`` in increasing order (-1 where not ok) and their count."""
    idx = np.full(len(values), -1, np.int64)
    lo, hi, any_ok = 0, 0, False
    for i in range(len(values)):
        if ok[i]:
            if not any_ok or values[i] < lo:
                lo = values[i]
            if not any_ok or values[i] > hi:
                hi = values[i]
            any_ok = True
    if not any_ok:
        return idx, 0
    if hi - lo < _DENSE:
        lut = np.zeros(hi - lo + 1, np.int64)
        for i in range(len(values)):
            if ok[i]:
                lut[values[i] - lo] = 1
        n = 0
        for v in range(len(lut)):
            if lut[v]:
                lut[v] = n
                n += 1
        for i in range(len(values)):
            if ok[i]:
                idx[i] = lut[values[i] - lo]
        return idx, n
    u = np.unique(values[ok])
    for i in range(len(values)):
        if ok[i]:
            idx[i] = np.searchsorted(u, values[i])
    return idx, len(u)


@njit(cache=True, nogil=True)
def gt_segment_ids(labels, ids, things):
    """Per ray, its GT segment id within its class: the instance id when the ray's class is a
    thing and every ray of that id carries one class, else 0."""
    idc, n_ids = _compact(ids, np.ones(len(ids), np.bool_))
    seen, mixed = np.zeros(n_ids, np.bool_), np.zeros(n_ids, np.bool_)
    first = np.zeros(n_ids, np.int64)
    for i in range(len(ids)):
        c = idc[i]
        if not seen[c]:
            seen[c], first[c] = True, labels[i]
        elif first[c] != labels[i]:
            mixed[c] = True
    out = np.zeros(len(ids), np.int64)
    for i in range(len(ids)):
        lab = labels[i]
        if 0 <= lab < len(things) and things[lab] and ids[i] > 0 and not mixed[idc[i]]:
            out[i] = ids[i]
    return out


@njit(cache=True, nogil=True)
def _segments(labels, ids, ok):
    """Segments = distinct (label, id) pairs of the ok rays, in increasing order: per ray its
    segment (-1 where not ok), per segment its ray count and class."""
    idc, n_ids = _compact(ids, ok)
    code = np.zeros(len(labels), np.int64)
    for i in range(len(labels)):
        if ok[i]:
            code[i] = labels[i] * n_ids + idc[i]
    seg, n = _compact(code, ok)
    area, cls = np.zeros(n, np.int64), np.zeros(n, np.int64)
    for i in range(len(labels)):
        if ok[i]:
            area[seg[i]] += 1
            cls[seg[i]] = labels[i]
    return seg, area, cls


@njit(cache=True, nogil=True)
def _intersections(g_seg, p_seg, same, l1, thr, n_p):
    """The distinct (GT, predicted) segment pairs sharing rays, in increasing order: their
    codes g * n_p + p and per threshold the shared rays within it, (J, pairs)."""
    code = np.zeros(len(same), np.int64)
    for i in range(len(same)):
        if same[i]:
            code[i] = g_seg[i] * n_p + p_seg[i]
    pair, n_pairs = _compact(code, same)
    codes = np.zeros(n_pairs, np.int64)
    inter = np.zeros((len(thr), n_pairs), np.int64)
    for i in range(len(same)):
        if same[i]:
            codes[pair[i]] = code[i]
            for j in range(len(thr)):
                if l1[i] < thr[j]:
                    inter[j, pair[i]] += 1
    return codes, inter


@njit(cache=True, nogil=True)
def pq_counts(g_label, g_inst, p_label, p_inst, l1, things, free, thr, min_rays, n_classes):
    """One sample's RayPQ (TP, sum of TP IoUs, FP, FN) per (threshold, class), see
    metrics.ray.pq_counts."""
    J, n = len(thr), len(g_label)
    g_ok, p_ok = np.empty(n, np.bool_), np.empty(n, np.bool_)
    p_id = np.empty(n, np.int64)
    for i in range(n):
        p_id[i] = p_inst[i] + 1  # the released code shifts ids by one; <= 0: no segment
        g_ok[i] = 0 <= g_label[i] < free
        p_ok[i] = 0 <= p_label[i] < free and p_id[i] > 0
    g_seg, g_area, g_cls = _segments(g_label, gt_segment_ids(g_label, g_inst, things), g_ok)
    p_seg, p_area, p_cls = _segments(p_label, p_id, p_ok)
    same = g_ok & p_ok & (g_label == p_label)
    n_p = max(len(p_area), 1)
    codes, inters = _intersections(g_seg, p_seg, same, l1, thr, n_p)
    tp = np.zeros((J, n_classes), np.int64)
    fp, fn = np.zeros_like(tp), np.zeros_like(tp)
    iou_sum = np.zeros((J, n_classes), np.float64)
    for j in range(J):
        g_hit, p_hit = np.zeros(len(g_area), np.bool_), np.zeros(len(p_area), np.bool_)
        for k in range(len(codes)):
            inter = inters[j, k]
            if inter == 0:
                continue
            g, p = codes[k] // n_p, codes[k] % n_p
            iou = inter / (g_area[g] + p_area[p] - inter)
            if iou > 0.5:
                tp[j, g_cls[g]] += 1
                iou_sum[j, g_cls[g]] += iou
                g_hit[g], p_hit[p] = True, True
        for g in range(len(g_area)):
            if g_area[g] >= min_rays and not g_hit[g]:
                fn[j, g_cls[g]] += 1
        for p in range(len(p_area)):
            if p_area[p] >= min_rays and not p_hit[p]:
                fp[j, p_cls[p]] += 1
    return tp, iou_sum, fp, fn
