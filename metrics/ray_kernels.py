"""numba kernels of metrics.ray: a sample's kept rays and its RayIoU / RayPQ counts.

They run without the GIL, so that evaluate_rays' sample threads overlap all of a sample's
work, not only its casting. The plain numpy versions they replace are the test references
(benchmarks/reference/ray.py); every kernel gives their exact numbers.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_DENSE = 1 << 22  # value ranges up to this are compacted through a lookup table, larger by sorting
TABLE = 1 << 20  # RayPQ's segment and pair tables up to this size; beyond, segments are sorted


@njit(cache=True, nogil=True)
def kept_rays(gt, pred, gt_inst, pred_inst, vox, dist, free):
    """The rays whose GT hit is not free: (GT label, predicted label, GT distance, predicted
    distance, GT instance, predicted instance, GT hit voxel's flat index: its distance ring);
    an empty instance grid gives an empty array."""
    n = vox.shape[1]
    keep = np.empty(n, np.bool_)
    m = 0
    for i in range(n):
        keep[i] = gt[vox[0, i]] != free
        m += keep[i]
    g_lab, p_lab = np.empty(m, np.int64), np.empty(m, np.int64)
    g_d, p_d = np.empty(m, np.float32), np.empty(m, np.float32)
    g_vox = np.empty(m, np.int64)
    with_g, with_p = len(gt_inst) > 0, len(pred_inst) > 0
    g_in, p_in = np.empty(m if with_g else 0, np.int64), np.empty(m if with_p else 0, np.int64)
    j = 0
    for i in range(n):
        if keep[i]:
            gv, pv = vox[0, i], vox[1, i]
            g_lab[j], p_lab[j] = gt[gv], pred[pv]
            g_d[j], p_d[j] = dist[0, i], dist[1, i]
            g_vox[j] = gv
            if with_g:
                g_in[j] = gt_inst[gv]
            if with_p:
                p_in[j] = pred_inst[pv]
            j += 1
    return g_lab, p_lab, g_d, p_d, g_in, p_in, g_vox


@njit(cache=True, nogil=True)
def l1_errors(gt_dist, pred_dist):
    """|d_pred - d_gt| in float32, as the released code subtracts."""
    out = np.empty(len(gt_dist), np.float32)
    for i in range(len(out)):
        out[i] = abs(pred_dist[i] - gt_dist[i])
    return out


@njit(cache=True, nogil=True)
def iou_counts(g, p, l1, group, n_groups, thr, n_classes):
    """Per group of rays (``group[i]`` in [0, n_groups): the distance rings) and class: GT rays,
    predicted rays, and per threshold (float32) the true positives (same class, ``l1 < thr``);
    labels outside [0, n_classes) are not counted. Also each group's number of rays."""
    n = np.zeros(n_groups, np.int64)
    gt_cnt, pred_cnt = np.zeros((n_groups, n_classes), np.int64), np.zeros((n_groups, n_classes), np.int64)
    tp = np.zeros((n_groups, len(thr), n_classes), np.int64)
    for i in range(len(g)):
        r, gi, pi = group[i], g[i], p[i]
        n[r] += 1
        if 0 <= pi < n_classes:
            pred_cnt[r, pi] += 1
        if 0 <= gi < n_classes:
            gt_cnt[r, gi] += 1
            if gi == pi:
                for j in range(len(thr)):
                    if l1[i] < thr[j]:
                        tp[r, j, gi] += 1
    return n, gt_cnt, pred_cnt, tp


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
    n = len(g_label)
    g_ok, p_ok = np.empty(n, np.bool_), np.empty(n, np.bool_)
    p_id = np.empty(n, np.int64)
    g_max, p_max = 0, 0
    for i in range(n):
        p_id[i] = p_inst[i] + 1  # the released code shifts ids by one; <= 0: no segment
        g_ok[i] = 0 <= g_label[i] < free
        p_ok[i] = 0 <= p_label[i] < free and p_id[i] > 0
        g_max = max(g_max, g_inst[i])
        if p_ok[i]:
            p_max = max(p_max, p_id[i])
    if free * (g_max + 1) <= TABLE and free * (p_max + 1) <= TABLE:
        out = _pq_tables(g_label, g_inst, p_label, p_id, g_ok, p_ok, l1, things, free, thr, min_rays,
                         n_classes, g_max + 1, p_max + 1)
        if out[0]:
            return out[1:]
    return _pq_sorted(g_label, g_inst, p_label, p_id, g_ok, p_ok, l1, things, free, thr, min_rays, n_classes)


@njit(cache=True, nogil=True)
def _pq_sorted(g_label, g_inst, p_label, p_id, g_ok, p_ok, l1, things, free, thr, min_rays, n_classes):
    """pq_counts for any ids: segments and pairs compacted (by sorting when their codes spread)."""
    J = len(thr)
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
        _unmatched(g_area, g_cls, g_hit, min_rays, fn[j])
        _unmatched(p_area, p_cls, p_hit, min_rays, fp[j])
    return tp, iou_sum, fp, fn


@njit(cache=True, nogil=True)
def _unmatched(area, cls, hit, min_rays, out):
    for s in range(len(area)):
        if area[s] >= min_rays and not hit[s]:
            out[cls[s]] += 1


@njit(cache=True, nogil=True)
def _dense_segments(area_of_key, K, free):
    """The segments of a (class * K + id) ray-count table, in increasing key order: per key its
    segment (-1: none), per segment its rays and class, per class its first segment (free + 1)."""
    index = np.full(len(area_of_key), -1, np.int64)
    n = 0
    for key in range(len(area_of_key)):
        if area_of_key[key]:
            index[key] = n
            n += 1
    area, cls = np.empty(n, np.int64), np.empty(n, np.int64)
    start = np.zeros(free + 1, np.int64)
    for key in range(len(area_of_key)):
        s = index[key]
        if s >= 0:
            area[s], cls[s] = area_of_key[key], key // K
    for c in range(free):
        start[c + 1] = start[c]
    for s in range(n):
        start[cls[s] + 1] = s + 1
    for c in range(free):  # classes without segments start where the previous one ended
        start[c + 1] = max(start[c + 1], start[c])
    return index, area, cls, start


@njit(cache=True, nogil=True)
def _pq_tables(g_label, g_inst, p_label, p_id, g_ok, p_ok, l1, things, free, thr, min_rays, n_classes,
               KG, KP):
    """pq_counts when the ids are small: segments keyed class * K + id in tables, the pairs of
    each class in a (GT x predicted segments) block. The same numbers as _pq_sorted: segments
    in increasing (class, id) order, so TP IoUs add up in the same order. First item False when
    the blocks would be too large."""
    n, J = len(g_label), len(thr)
    label_of_id = np.full(KG, -1, np.int64)  # a GT id's class, -2 once it has two
    for i in range(n):
        c, gid = g_label[i], g_inst[i]
        if label_of_id[gid] == -1:
            label_of_id[gid] = c
        elif label_of_id[gid] != c:
            label_of_id[gid] = -2
    g_key, p_key = np.empty(n, np.int64), np.empty(n, np.int64)
    g_area_of, p_area_of = np.zeros(free * KG, np.int64), np.zeros(free * KP, np.int64)
    for i in range(n):
        c, gid = g_label[i], g_inst[i]
        if g_ok[i]:
            pure = things[c] and gid > 0 and label_of_id[gid] != -2  # else the class's pseudo-segment
            g_key[i] = c * KG + (gid if pure else 0)
            g_area_of[g_key[i]] += 1
        if p_ok[i]:
            p_key[i] = p_label[i] * KP + p_id[i]
            p_area_of[p_key[i]] += 1
    g_index, g_area, g_cls, g_start = _dense_segments(g_area_of, KG, free)
    p_index, p_area, p_cls, p_start = _dense_segments(p_area_of, KP, free)
    offset = np.zeros(free + 1, np.int64)  # class c's block of pairs
    for c in range(free):
        offset[c + 1] = offset[c] + (g_start[c + 1] - g_start[c]) * (p_start[c + 1] - p_start[c])
    tp = np.zeros((J, n_classes), np.int64)
    fp, fn = np.zeros_like(tp), np.zeros_like(tp)
    iou_sum = np.zeros((J, n_classes), np.float64)
    if offset[free] > TABLE:
        return False, tp, iou_sum, fp, fn
    inter = np.zeros((J, offset[free]), np.int64)
    for i in range(n):
        c = g_label[i]
        if g_ok[i] and p_ok[i] and c == p_label[i]:
            g, p = g_index[g_key[i]] - g_start[c], p_index[p_key[i]] - p_start[c]
            k = offset[c] + g * (p_start[c + 1] - p_start[c]) + p
            for j in range(J):
                if l1[i] < thr[j]:
                    inter[j, k] += 1
    for j in range(J):
        g_hit, p_hit = np.zeros(len(g_area), np.bool_), np.zeros(len(p_area), np.bool_)
        for c in range(free):
            n_p = p_start[c + 1] - p_start[c]
            for g in range(g_start[c], g_start[c + 1]):
                row = offset[c] + (g - g_start[c]) * n_p
                for q in range(n_p):
                    shared = inter[j, row + q]
                    if shared == 0:
                        continue
                    p = p_start[c] + q
                    iou = shared / (g_area[g] + p_area[p] - shared)
                    if iou > 0.5:
                        tp[j, c] += 1
                        iou_sum[j, c] += iou
                        g_hit[g], p_hit[p] = True, True
        _unmatched(g_area, g_cls, g_hit, min_rays, fn[j])
        _unmatched(p_area, p_cls, p_hit, min_rays, fp[j])
    return True, tp, iou_sum, fp, fn
