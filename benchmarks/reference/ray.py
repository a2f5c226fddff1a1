"""A plain numpy ray caster: the slow, obviously-correct reference for metrics.ray_cast.

Written from docs/ray_metrics.md and the released CUDA kernel's structure: every ray walks its
whole path (all rays one voxel per iteration, vectorised over rays), the voxels inside the
grid and their exit parameters are recorded, and only afterwards is the first occupied one
picked (the fast caster instead stops at the first occupied voxel).
"""

from __future__ import annotations

import numpy as np

MAX_STEP = 1000


def reference_cast(occ: np.ndarray, shape, origins_vox: np.ndarray, ends_vox: np.ndarray, voxel_size: float):
    """Same contract as metrics.ray_cast.cast_rays: (T * R,) float32 metres, (T * R,) int64 voxels."""
    nx, ny, nz = shape
    occ = np.asarray(occ).reshape(-1)
    T, R = ends_vox.shape[:2]
    o = np.repeat(origins_vox.astype(np.float64), R, axis=0)  # (N, 3)
    e = ends_vox.reshape(-1, 3).astype(np.float64)
    r = e - o
    norm = np.sqrt(r[:, 0] * r[:, 0] + r[:, 1] * r[:, 1] + r[:, 2] * r[:, 2])
    d = r / norm[:, None]
    v = np.trunc(o).astype(np.int64)  # int(): toward zero
    step = np.where(d >= 0, 1, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_max = np.where(d != 0, (v + (step > 0) - o) / d, np.finfo(np.float64).max)
        t_delta = np.where(d != 0, step / d, np.finfo(np.float64).max)
    n = len(o)
    was_inside = np.zeros(n, bool)
    hit = np.zeros(n, bool)
    out_d = np.full(n, -1.0)
    out_f = np.zeros(n, np.int64)
    live = np.arange(n)  # rays still walking
    for _ in range(MAX_STEP + 1):
        vl = v[live]
        inside = ((vl >= 0) & (vl < [nx, ny, nz])).all(axis=1)
        keep = inside | ~was_inside[live]  # left the grid after being in it: the walk is over
        live, vl, inside = live[keep], vl[keep], inside[keep]
        if not len(live):
            break
        f = (vl[:, 0] * ny + vl[:, 1]) * nz + vl[:, 2]
        tx, ty, tz = t_max[live, 0], t_max[live, 1], t_max[live, 2]
        axis = np.where(tx < ty, np.where(tx < tz, 0, 2), np.where(ty < tz, 1, 2))
        exit_d = t_max[live, axis]
        v[live, axis] += step[live, axis]
        t_max[live, axis] += t_delta[live, axis]
        rec = live[inside]
        was_inside[rec] = True
        # the recorded path: the last inside voxel so far, unless an occupied one came first
        take = inside & ~hit[live]
        out_d[live[take]] = exit_d[take]
        out_f[live[take]] = f[take]
        hit[live[take]] = occ[f[take]] != 0
    dist = (out_d.astype(np.float32) * np.float32(voxel_size)).astype(np.float32)
    return dist, out_f


# ----------------------------------------------------------------------------- counts
# The numpy counting metrics.ray used before its numba kernels (metrics.ray_kernels): whole-array
# bincounts and np.unique, the reference the kernels are tested against.

_CODE = 1 << 32  # (id, class) pair code = id * _CODE + class


def reference_kept_rays(gt, pred, gt_inst, pred_inst, vox, dist, free):
    """(GT label, predicted label, GT distance, predicted distance, GT instance, predicted
    instance, GT hit voxel) of the rays whose GT hit is not free; instances None when their grid
    is None."""
    gt, pred = np.asarray(gt).reshape(-1), np.asarray(pred).reshape(-1)
    g_lab = gt[vox[0]].astype(np.int64)
    keep = g_lab != free
    gv, pv = vox[0][keep], vox[1][keep]

    def inst(grid, v):
        return None if grid is None else np.asarray(grid).reshape(-1)[v].astype(np.int64)

    return (g_lab[keep], pred[pv].astype(np.int64), dist[0][keep], dist[1][keep], inst(gt_inst, gv),
            inst(pred_inst, pv), gv)


def reference_iou_counts(g, p, l1, thresholds, n_classes):
    """Per class GT rays, predicted rays and per threshold true positives."""
    same = g == p
    tp = np.stack([np.bincount(g[same & (l1 < np.float32(t))], minlength=n_classes)[:n_classes]
                   for t in thresholds])
    return (np.bincount(g[g < n_classes], minlength=n_classes)[:n_classes],
            np.bincount(p[(p >= 0) & (p < n_classes)], minlength=n_classes)[:n_classes], tp)


def reference_gt_segments(things, gt_label, gt_inst):
    """metrics.ray.relabel_gt_segments by np.unique over (id, class) codes."""
    ids = np.asarray(gt_inst, np.int64)
    if not len(ids):
        return ids.copy()
    C = len(things)
    known = (gt_label >= 0) & (gt_label < C)
    n_classes = np.bincount(np.unique(ids * _CODE + gt_label) // _CODE)  # distinct classes per id
    thing = np.zeros(len(ids), bool)
    thing[known] = things[gt_label[known]]
    return np.where(thing & (ids > 0) & (n_classes[ids] == 1), ids, 0)


def reference_pq_counts(things, free, thresholds, min_rays, gt_label, gt_inst, pred_label, pred_inst, l1):
    """metrics.ray.pq_counts with np.unique segments and pairs."""
    C = len(things)
    J = len(thresholds)
    tp, fp, fn = (np.zeros((J, C), np.int64) for _ in range(3))
    iou_sum = np.zeros((J, C))
    g_seg = reference_gt_segments(things, gt_label, gt_inst)
    p_id = np.asarray(pred_inst, np.int64) + 1
    g_ok = (gt_label >= 0) & (gt_label < free)
    p_ok = (pred_label >= 0) & (pred_label < free) & (p_id > 0)
    kg = int(g_seg.max()) + 1 if len(g_seg) else 1
    kp = int(p_id[p_ok].max()) + 1 if p_ok.any() else 1
    g_code, g_idx, g_area = np.unique(gt_label[g_ok] * kg + g_seg[g_ok], return_inverse=True,
                                      return_counts=True)
    p_code, p_idx, p_area = np.unique(pred_label[p_ok] * kp + p_id[p_ok], return_inverse=True,
                                      return_counts=True)
    g_cls, p_cls = g_code // kg, p_code // kp
    g_of_ray = np.full(len(gt_label), -1, np.int64)
    g_of_ray[g_ok] = g_idx.reshape(-1)
    p_of_ray = np.full(len(pred_label), -1, np.int64)
    p_of_ray[p_ok] = p_idx.reshape(-1)
    both = (g_of_ray >= 0) & (p_of_ray >= 0) & (gt_label == pred_label)
    n_p = max(len(p_code), 1)
    for j, thr in enumerate(thresholds):
        m = both & (l1 < np.float32(thr))
        pair, inter = np.unique(g_of_ray[m] * n_p + p_of_ray[m], return_counts=True)
        gi, pi = pair // n_p, pair % n_p
        iou = inter / (g_area[gi] + p_area[pi] - inter)
        hit = iou > 0.5
        tp[j] = np.bincount(g_cls[gi[hit]], minlength=C)[:C]
        iou_sum[j] = np.bincount(g_cls[gi[hit]], weights=iou[hit], minlength=C)[:C]
        g_matched = np.zeros(len(g_code), bool)
        g_matched[gi[hit]] = True
        p_matched = np.zeros(len(p_code), bool)
        p_matched[pi[hit]] = True
        fn[j] = np.bincount(g_cls[(g_area >= min_rays) & ~g_matched], minlength=C)[:C]
        fp[j] = np.bincount(p_cls[(p_area >= min_rays) & ~p_matched], minlength=C)[:C]
    return tp, iou_sum, fp, fn
