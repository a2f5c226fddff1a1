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
def _intersections(p_label, p_off, p_vox, g_label, g_off, g_vox, cam_bits, owner):
    """|P & cam|, |G| and |P & cam & G| for same-class pairs; ``owner`` is a -1-filled scratch buffer."""
    P, G = len(p_label), len(g_label)
    psize = np.zeros(P, np.int64)
    gsize = np.zeros(G, np.int64)
    inter = np.zeros((P, G), np.int64)
    overlap = _claim(g_off, g_vox, owner, gsize)
    for p in range(P):
        for k in range(p_off[p], p_off[p + 1]):
            v = p_vox[k]
            if _in_camera(cam_bits, v):
                psize[p] += 1
                g = owner[v]
                if g >= 0 and g_label[g] == p_label[p]:
                    inter[p, g] += 1
    _release(g_vox, owner)
    if overlap:
        _pairwise(p_label, p_off, p_vox, g_label, g_off, g_vox, cam_bits, owner, inter)
    return psize, gsize, inter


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
def _greedy(p_label, order, g_label, psize, gsize, inter, thresholds, out_tp, out_iou):
    """Greedy matching in ``order`` for each threshold; running max from 0, strictly greater."""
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
            if best > thresholds[t]:
                taken[best_g] = True
                out_tp[p, t] = True


def sample_order(scores: np.ndarray, later_first: bool) -> np.ndarray:
    """Indices of a sample's predictions in pooled score order (descending; ties by instance order)."""
    n = len(scores)
    if later_first:
        return (n - 1 - np.argsort(-scores[::-1], kind="stable")).astype(np.int64)
    return np.argsort(-scores, kind="stable").astype(np.int64)


def match_sample(p_label, p_score, p_off, p_vox, g_label, g_off, g_vox, cam_bits, thresholds,
                 owner, later_first=True):
    """(tp (P,T) bool, max IoU (P,T), psize, order) of one sample's predictions."""
    P, T = len(p_label), len(thresholds)
    out_tp = np.zeros((P, T), np.bool_)
    out_iou = np.zeros((P, T), np.float64)
    order = sample_order(p_score, later_first)
    psize, gsize, inter = _intersections(p_label, p_off, p_vox, g_label, g_off, g_vox, cam_bits, owner)
    _greedy(p_label, order, g_label, psize, gsize, inter, thresholds, out_tp, out_iou)
    return out_tp, out_iou, psize, order


@njit(cache=True)
def _semantic_counts(p_class, order, p_off, p_vox, cam_bits, fg_idx, fg_class, n_classes,
                     paint, gt_map, out_tp, out_pred, out_gt):
    """Foreground mIoU counts of one sample; the first instance in ``order`` owns a voxel.

    ``p_class``/``fg_class`` are mIoU class indices (n_classes = not an mIoU class);
    ``paint``/``gt_map`` are scratch buffers filled with -1 and left so.
    """
    touched = np.empty(len(p_vox), np.int64)
    n_touched = 0
    for k in range(len(order) - 1, -1, -1):  # lowest priority first, so the owner paints last
        p = order[k]
        for j in range(p_off[p], p_off[p + 1]):
            v = p_vox[j]
            if not _in_camera(cam_bits, v):
                continue
            if paint[v] < 0:
                touched[n_touched] = v
                n_touched += 1
            paint[v] = p_class[p]
    for j in range(len(fg_idx)):
        c = fg_class[j]
        gt_map[fg_idx[j]] = c
        if c < n_classes:
            out_gt[c] += 1
    for j in range(n_touched):
        v = touched[j]
        c = paint[v]
        if c < n_classes:
            out_pred[c] += 1
            if gt_map[v] == c:
                out_tp[c] += 1
        paint[v] = -1
    for j in range(len(fg_idx)):
        gt_map[fg_idx[j]] = -1
