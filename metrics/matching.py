"""Numba kernels for one sample: IoU of sparse voxel sets and greedy matching.

Matching is per class, pooled over samples in score order, but a GT can only be taken by a
prediction of its own sample, so the greedy outcome of a prediction depends only on the
predictions of its sample that come before it. Matching each sample on its own, in the
pooled order restricted to that sample, therefore gives exactly the pooled result.

Voxel sets are linear C-order indices, sorted and unique (the prediction reader guarantees
it; the GT store is written so). ``cam_bits`` is ``np.packbits`` of the flat mask_camera.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _in_camera(cam_bits, v):
    return (cam_bits[v >> 3] >> (7 - (v & 7))) & 1


@njit(cache=True)
def _claim(g_off, g_vox, owner, gsize):
    """owner[v] = the GT holding v; True if two GT sets share a voxel (then counts need _pairwise)."""
    overlap = False
    for g in range(len(g_off) - 1):
        gsize[g] = g_off[g + 1] - g_off[g]
        for k in range(g_off[g], g_off[g + 1]):
            v = g_vox[k]
            if owner[v] >= 0:
                overlap = True
            else:
                owner[v] = g
    return overlap


@njit(cache=True)
def _release(g_vox, owner):
    for k in range(len(g_vox)):
        owner[g_vox[k]] = -1


@njit(cache=True)
def _pairwise(p_label, p_off, p_vox, g_label, g_off, g_vox, cam_bits, owner, inter):
    """Exact counts when GT sets overlap (not in a well-formed store): GT by GT."""
    inter[:, :] = 0
    for g in range(len(g_label)):
        for k in range(g_off[g], g_off[g + 1]):
            owner[g_vox[k]] = 1
        for p in range(len(p_label)):
            if p_label[p] != g_label[g]:
                continue
            for k in range(p_off[p], p_off[p + 1]):
                v = p_vox[k]
                if owner[v] == 1 and _in_camera(cam_bits, v):
                    inter[p, g] += 1
        for k in range(g_off[g], g_off[g + 1]):
            owner[g_vox[k]] = -1


@njit(cache=True)
def _greedy(p_label, order, g_label, psize, gsize, inter, thresholds, strict, out_tp, out_iou):
    """Greedy matching in ``order`` for each threshold: the best free GT by IoU (running max
    from 0, so IoU 0 never matches) is a TP if its IoU > threshold (``strict``) or >= it."""
    G = len(g_label)
    for t in range(len(thresholds)):
        taken = np.zeros(G, np.bool_)
        for k in range(len(order)):
            p = order[k]
            best = 0.0
            best_g = -1
            for g in range(G):
                if g_label[g] != p_label[p] or taken[g]:
                    continue
                i = inter[p, g]
                u = psize[p] + gsize[g] - i
                iou = i / u if u > 0 else 0.0
                if iou > best:
                    best = iou
                    best_g = g
            out_iou[p, t] = best
            if best_g >= 0 and (best > thresholds[t] if strict else best >= thresholds[t]):
                taken[best_g] = True
                out_tp[p, t] = True


def sample_order(scores: np.ndarray, later_first: bool) -> np.ndarray:
    """Indices of a sample's predictions in pooled score order (descending; ties by instance order)."""
    n = len(scores)
    if later_first:
        return (n - 1 - np.argsort(-scores[::-1], kind="stable")).astype(np.int64)
    return np.argsort(-scores, kind="stable").astype(np.int64)


@njit(cache=True, nogil=True)  # nogil: score runs the analysis pass in a second thread meanwhile
def _score_sample(p_label, p_class, order, p_off, p_vox, g_label, g_off, g_vox, cam_bits, fg_idx, fg_class,
                  n_classes, thresholds, strict, owner, paint, gt_map, out_tp, out_iou, m_tp, m_pred, m_gt):
    """One pass over the predicted voxels: IoU counts, then greedy matching; and the mIoU counts.

    Scratch buffers ``owner`` (GT of a voxel), ``paint`` (mIoU class of the voxel's owning
    prediction) and ``gt_map`` come filled with -1 and are left so. Predictions are visited in
    reverse ``order`` so the first-ranked instance paints a voxel last and owns it.
    """
    P, G = len(p_label), len(g_label)
    psize = np.zeros(P, np.int64)
    gsize = np.zeros(G, np.int64)
    inter = np.zeros((P, G), np.int64)
    overlap = _claim(g_off, g_vox, owner, gsize)
    touched = np.empty(len(p_vox), np.int64)
    n_touched = 0
    for k in range(P - 1, -1, -1):
        p = order[k]
        label, cls = p_label[p], p_class[p]
        for j in range(p_off[p], p_off[p + 1]):
            v = p_vox[j]
            if not _in_camera(cam_bits, v):
                continue
            psize[p] += 1
            g = owner[v]
            if g >= 0 and g_label[g] == label:
                inter[p, g] += 1
            if paint[v] < 0:
                touched[n_touched] = v
                n_touched += 1
            paint[v] = cls
    _release(g_vox, owner)
    if overlap:  # GT sets share voxels (not in a well-formed store): exact counts, pair by pair
        _pairwise(p_label, p_off, p_vox, g_label, g_off, g_vox, cam_bits, owner, inter)
    _greedy(p_label, order, g_label, psize, gsize, inter, thresholds, strict, out_tp, out_iou)
    for j in range(len(fg_idx)):
        c = fg_class[j]
        gt_map[fg_idx[j]] = c
        if c < n_classes:
            m_gt[c] += 1
    for j in range(n_touched):
        v = touched[j]
        c = paint[v]
        if c < n_classes:
            m_pred[c] += 1
            if gt_map[v] == c:
                m_tp[c] += 1
        paint[v] = -1
    for j in range(len(fg_idx)):
        gt_map[fg_idx[j]] = -1


def score_sample(p_label, p_class, p_score, p_off, p_vox, g_label, g_off, g_vox, cam_bits, fg_idx, fg_class,
                 n_classes, thresholds, buffers, miou_rows, later_first: bool, strict: bool):
    """(tp (P,T) bool, best IoU (P,T)) of one sample's predictions; adds its mIoU counts to ``miou_rows``.

    ``later_first``: score ties ranked later instance first; ``strict``: TP needs IoU > threshold
    (else >=); both from the protocol's occupancy_map.

    ``p_class``/``fg_class``: mIoU class indices (``n_classes`` = not an mIoU class);
    ``buffers``: (owner, paint, gt_map) scratch arrays of the grid size, filled with -1.
    """
    P, T = len(p_label), len(thresholds)
    out_tp = np.zeros((P, T), np.bool_)
    out_iou = np.zeros((P, T), np.float64)
    order = sample_order(p_score, later_first)
    _score_sample(p_label, p_class, order, p_off, p_vox, g_label, g_off, g_vox, cam_bits, fg_idx, fg_class,
                  n_classes, thresholds, bool(strict), *buffers, out_tp, out_iou, *miou_rows)
    return out_tp, out_iou
