"""One extra pass for error analysis: every prediction's IoU with every GT of its sample, any class.

The scoring pass (metrics/matching.py) only counts voxels shared with GTs of the prediction's
own class and keeps the TP flag. The analysis needs more: which GT each TP took (to bin it by
the GT's distance, size, visibility), the best IoU with a GT of another class (classification
errors), with any GT of its class, taken or not (duplicates), and the prediction's own centre,
size and visibility (to bin false positives). :func:`accumulate_analysis` gathers that in
:class:`AnalysisStats`; metrics/errors.py, metrics/breakdown.py and metrics/per_sample.py turn it
into numbers. The greedy matching here is the protocol's (strict IoU > t, running max from 0,
pooled score order); tests check that its TP flags and APs equal the scoring path's exactly.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numba import njit
from tqdm import tqdm

from guide_bench.core.errors import UserError
from metrics import crowding as crowding_mod
from metrics.matching import sample_order


@dataclass(eq=False)
class AnalysisStats:
    """Per prediction (P), per evaluation GT (N) and per sample (S) facts of one scored split.

    GTs are numbered 0..N-1 in store order of the analysed samples; ``-1`` is "no GT".
    IoUs are after AND-ing the predicted voxels with mask_camera, as the metric sees them.
    """

    class_names: tuple[str, ...]
    thresholds: tuple[float, ...]
    sample_index: np.ndarray  # (S,) store positions
    sample_n_gt: np.ndarray  # (S,) evaluation GT instances (all classes)
    sample_level: np.ndarray  # (S,) crowding level
    pred_sample: np.ndarray  # (P,) store position
    pred_inst: np.ndarray  # (P,) instance index within its sample
    pred_label: np.ndarray  # (P,)
    pred_score: np.ndarray  # (P,)
    pred_match: np.ndarray  # (P, T) GT taken by the prediction at threshold t, -1 if a false positive
    pred_iou: np.ndarray  # (P, T) best IoU among same-class GTs not yet taken at its turn
    pred_same_iou: np.ndarray  # (P,) best IoU with any GT of its class (taken or not)
    pred_same_gt: np.ndarray  # (P,) that GT (-1 if no overlap)
    pred_other_iou: np.ndarray  # (P,) best IoU with a GT of another class
    pred_other_gt: np.ndarray  # (P,) that GT (-1 if no overlap)
    pred_dist: np.ndarray  # (P,) BEV distance of the centre of its voxels (NaN: no voxel)
    pred_size: np.ndarray  # (P,) voxels inside mask_camera
    pred_visibility: np.ndarray  # (P,) fraction of its voxels inside mask_camera (NaN: no voxel)
    gt_sample: np.ndarray  # (N,) store position
    gt_label: np.ndarray  # (N,)
    gt_dist: np.ndarray  # (N,) BEV distance of the box centre
    gt_size: np.ndarray  # (N,) camera-visible voxels
    gt_visibility: np.ndarray  # (N,) fraction of the box's voxels inside mask_camera

    @property
    def gt_matched(self) -> np.ndarray:
        """(N, T) bool: the GT was taken at threshold t."""
        out = np.zeros((len(self.gt_label), len(self.thresholds)), bool)
        for t in range(len(self.thresholds)):
            m = self.pred_match[:, t]
            out[m[m >= 0], t] = True
        return out


def pooled_ranks(a: AnalysisStats, later_first: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All prediction rows in pooled score order (one sort, computed once per statistics), each
    row's position in it, and each row's dense rank of its (score, sample, instance) key (equal
    keys share a rank). A class's pooled order is this order restricted to the class: the sort
    is stable, so a subset keeps the order a sort of the subset alone would give it."""
    from metrics.occupancy import pooled_order

    cache = a.__dict__.setdefault("_ranks", {})
    if later_first not in cache:
        order = pooled_order(a.pred_score, a.pred_sample, a.pred_inst, later_first)
        n = len(order)
        pos, dense = np.empty(n, np.int64), np.empty(n, np.int64)
        pos[order] = np.arange(n)
        new_key = np.zeros(n, bool)
        for col in (a.pred_score, a.pred_sample, a.pred_inst):
            v = col[order]
            new_key[1:] |= v[1:] != v[:-1]
        dense[order] = np.cumsum(new_key)
        cache[later_first] = order, pos, dense
    return cache[later_first]


def class_orders(a: AnalysisStats, later_first: bool) -> list[np.ndarray]:
    """Per class, the prediction rows in pooled score order (computed once per statistics)."""
    cache = a.__dict__.setdefault("_orders", {})
    if later_first not in cache:
        order = pooled_ranks(a, later_first)[0]
        label = a.pred_label[order]
        cache[later_first] = [order[label == c] for c in range(len(a.class_names))]
    return cache[later_first]


@njit(cache=True, nogil=True)  # nogil: runs beside the scoring pass (guide_bench/commands/score.py)
def _sample_pass(p_label, order, p_off, p_vox, g_label, g_off, g_vox, cam_bits, thresholds, owner, ny, nz,
                 out_match, out_iou, out_same, out_other, out_psize, out_raw, out_ij):
    """IoU of every (prediction, GT) pair, any class; then greedy matching per threshold.

    ``owner`` comes filled with -1 and is left so. ``out_same`` / ``out_other`` are (P, 2):
    best IoU and its GT (local index, -1 none). ``out_ij`` (P, 2): mean x, y voxel index of the
    prediction's camera-visible voxels (all its voxels if none is visible; NaN if it has none).
    """
    P, G = len(p_label), len(g_label)
    gsize = np.zeros(G, np.int64)
    inter = np.zeros((P, G), np.int64)
    overlap = False
    for g in range(G):
        gsize[g] = g_off[g + 1] - g_off[g]
        for k in range(g_off[g], g_off[g + 1]):
            if owner[g_vox[k]] >= 0:
                overlap = True
            else:
                owner[g_vox[k]] = g
    # x, y of a flat index by float products: (v + 0.5) / d stays >= 0.5 / d away from an
    # integer, far beyond the rounding, so the floors are exact; a 64-bit integer division
    # per voxel cost more than the rest of the pass
    inv_yz, inv_z = 1.0 / (ny * nz), 1.0 / nz
    for p in range(P):
        sx, sy, rx, ry = 0.0, 0.0, 0.0, 0.0
        for k in range(p_off[p], p_off[p + 1]):
            v = p_vox[k]
            ix = int((v + 0.5) * inv_yz)
            iy = int((v + 0.5) * inv_z) - ix * ny
            out_raw[p] += 1
            rx += ix
            ry += iy
            if (cam_bits[v >> 3] >> (7 - (v & 7))) & 1:
                out_psize[p] += 1
                sx += ix
                sy += iy
                g = owner[v]
                if g >= 0:
                    inter[p, g] += 1
        if out_psize[p] > 0:
            out_ij[p, 0], out_ij[p, 1] = sx / out_psize[p], sy / out_psize[p]
        elif out_raw[p] > 0:
            out_ij[p, 0], out_ij[p, 1] = rx / out_raw[p], ry / out_raw[p]
        else:
            out_ij[p, 0], out_ij[p, 1] = np.nan, np.nan
    for k in range(len(g_vox)):
        owner[g_vox[k]] = -1
    if overlap:  # GT sets share voxels (not in a well-formed store): exact counts, GT by GT
        inter[:, :] = 0
        for g in range(G):
            for k in range(g_off[g], g_off[g + 1]):
                owner[g_vox[k]] = 1
            for p in range(P):
                for k in range(p_off[p], p_off[p + 1]):
                    v = p_vox[k]
                    if owner[v] == 1 and (cam_bits[v >> 3] >> (7 - (v & 7))) & 1:
                        inter[p, g] += 1
            for k in range(g_off[g], g_off[g + 1]):
                owner[g_vox[k]] = -1
    iou = np.zeros((P, G))
    for p in range(P):
        out_same[p, 0], out_same[p, 1], out_other[p, 0], out_other[p, 1] = 0.0, -1.0, 0.0, -1.0
        for g in range(G):
            u = out_psize[p] + gsize[g] - inter[p, g]
            iou[p, g] = inter[p, g] / u if u > 0 else 0.0
            best = out_same if g_label[g] == p_label[p] else out_other
            if iou[p, g] > best[p, 0]:
                best[p, 0], best[p, 1] = iou[p, g], g
    for t in range(len(thresholds)):
        taken = np.zeros(G, np.bool_)
        for k in range(len(order)):
            p = order[k]
            best, best_g = 0.0, -1
            for g in range(G):
                if g_label[g] == p_label[p] and not taken[g] and iou[p, g] > best:
                    best, best_g = iou[p, g], g
            out_iou[p, t] = best
            out_match[p, t] = -1
            if best > thresholds[t]:
                taken[best_g] = True
                out_match[p, t] = best_g


@njit(cache=True, nogil=True)
def _box_visibility(boxes, sample_row, cam_bits, lo, vs, shape):
    """Per box: fraction of the voxel centres inside it (inclusive) that are in mask_camera.

    A box holding no voxel centre takes the camera bit of the voxel holding its centre; a
    centre outside the grid gives NaN.
    """
    out = np.full(len(boxes), np.nan)
    nx, ny, nz = shape[0], shape[1], shape[2]
    for n in range(len(boxes)):
        cx, cy, cz, ln, w, h, yaw = boxes[n]
        bits = cam_bits[sample_row[n]]
        r = 0.5 * np.hypot(ln, w)
        c, s = np.cos(yaw), np.sin(yaw)
        inside, seen = 0, 0
        x0 = max(0, int(np.floor((cx - r - lo[0]) / vs)))
        x1 = min(nx, int(np.floor((cx + r - lo[0]) / vs)) + 1)
        y0 = max(0, int(np.floor((cy - r - lo[1]) / vs)))
        y1 = min(ny, int(np.floor((cy + r - lo[1]) / vs)) + 1)
        z0 = max(0, int(np.floor((cz - 0.5 * h - lo[2]) / vs)))
        z1 = min(nz, int(np.floor((cz + 0.5 * h - lo[2]) / vs)) + 1)
        for i in range(x0, x1):
            dx = lo[0] + (i + 0.5) * vs - cx
            for j in range(y0, y1):
                dy = lo[1] + (j + 0.5) * vs - cy
                if abs(c * dx + s * dy) > 0.5 * ln or abs(-s * dx + c * dy) > 0.5 * w:
                    continue
                for k in range(z0, z1):
                    if abs(lo[2] + (k + 0.5) * vs - cz) > 0.5 * h:
                        continue
                    v = (i * ny + j) * nz + k
                    inside += 1
                    seen += (bits[v >> 3] >> (7 - (v & 7))) & 1
        if inside > 0:
            out[n] = seen / inside
        else:
            i, j, k = int(np.floor((cx - lo[0]) / vs)), int(np.floor((cy - lo[1]) / vs)), \
                int(np.floor((cz - lo[2]) / vs))
            if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz:
                v = (i * ny + j) * nz + k
                out[n] = float((bits[v >> 3] >> (7 - (v & 7))) & 1)
    return out


def _xy_distance(ij: np.ndarray, grid) -> np.ndarray:
    """BEV distance from the ego origin of mean voxel indices (NaN stays NaN)."""
    lo, vs = np.asarray(grid.range_min[:2]), grid.voxel_size
    return np.hypot(*(lo + (ij + 0.5) * vs).T) if len(ij) else np.zeros(0)


class AnalysisAccumulator:
    """The analysis facts (:class:`AnalysisStats`) of the samples it is given (metrics/sample.py).

    GT rows are numbered when ``result()`` is called, in the order the samples were added, so
    merged shards number them as one pass over the same order would."""

    name = "analysis"

    def __init__(self, store, protocol, scorer=None):
        from metrics.occupancy import SampleScorer  # the scoring pass's checks and GT slices

        if protocol is not None and not protocol.occupancy_map.tp_iou_strictly_greater:
            raise UserError(f"protocol {protocol.name}: analysis implements the strict IoU > t rule only")
        self.scorer = scorer or SampleScorer(store, protocol)
        self.protocol = protocol
        self._rows: list[tuple] = []
        self._owner: np.ndarray | None = None

    def update(self, sample) -> None:
        sc = self.scorer
        store, grid = sc.store, self.protocol.grid
        s = int(sample.position)
        pred = sc.check(sample.pred, sample.token)
        g_label, g_off, g_vox = sc.gt(s)
        _, ny, nz = grid.shape
        P, T = len(pred), len(sc.thresholds)
        match, iou = np.zeros((P, T), np.int64), np.zeros((P, T))
        same, other = np.zeros((P, 2)), np.zeros((P, 2))
        psize, raw, ij = np.zeros(P, np.int64), np.zeros(P, np.int64), np.zeros((P, 2))
        order = sample_order(pred.scores, sc.later_first)
        cam = store.camera_bits[s]  # one sample's packed mask (the fine grid builds it on demand)
        if self._owner is None:  # the kernel leaves it all -1 again: one per accumulator
            self._owner = np.full(sc.V, -1, np.int64)
        _sample_pass(pred.labels, order, pred.vox_offsets, pred.vox_index, g_label, g_off, g_vox,
                     cam, sc.thresholds, self._owner, ny, nz, match, iou, same, other, psize, raw, ij)
        local = np.column_stack([match, same[:, 1].astype(np.int64), other[:, 1].astype(np.int64)])
        gt_rows = np.arange(int(store.inst_offsets[s]), int(store.inst_offsets[s + 1]))
        lo, shape = np.asarray(grid.range_min, np.float64), np.asarray(grid.shape, np.int64)
        vis = _box_visibility(np.ascontiguousarray(store.inst_box[gt_rows], np.float64),
                              np.zeros(len(g_label), np.int64), cam[None, :], lo, float(grid.voxel_size),
                              shape)
        self._rows.append((s, pred.labels, pred.scores, local, iou, same[:, 0], other[:, 0], ij, psize, raw,
                           gt_rows, vis))

    def merge(self, other: AnalysisAccumulator) -> AnalysisAccumulator:
        out = AnalysisAccumulator(None, self.protocol, self.scorer)
        out._rows = self._rows + other._rows
        return out

    def shard(self) -> list[tuple]:
        """The per-sample records, plain arrays (what a cluster worker sends back; no GT store)."""
        return self._rows

    def add_shard(self, records: list[tuple]) -> AnalysisAccumulator:
        """Add the records of another process's :meth:`shard` (its samples must be new here)."""
        self._rows.extend(records)
        return self

    def in_position_order(self) -> AnalysisAccumulator:
        """The same samples sorted by position (shards of scenes put back in store order)."""
        self._rows.sort(key=lambda r: r[0])
        return self

    def result(self) -> AnalysisStats:
        sc, protocol, store = self.scorer, self.protocol, self.scorer.store
        T = len(sc.thresholds)
        idx = np.array([r[0] for r in self._rows], np.int64)
        n_inst = np.diff(store.inst_offsets)[idx]
        first_gt = np.concatenate([[0], np.cumsum(n_inst)[:-1]]).astype(np.int64)
        parts = []
        for (s, label, score, local, iou, same, other, ij, psize, raw, _, _), g0 in zip(self._rows, first_gt):
            P = len(label)
            glob = np.where(local >= 0, local + g0, -1)  # local GT index -> analysed-GT row
            parts.append((np.full(P, s, np.int64), np.arange(P, dtype=np.int64), label, score, glob, iou,
                          same, other, ij, psize, raw))
        if parts:
            cols = [np.concatenate(c) for c in zip(*parts)]
        else:
            i64, f64 = np.zeros(0, np.int64), np.zeros(0)
            cols = [i64, i64, i64, f64, np.zeros((0, T + 2), np.int64), np.zeros((0, T)), f64, f64,
                    np.zeros((0, 2)), i64, i64]
        sample_of, inst, label, score, glob, iou, same_iou, other_iou, ij, psize, raw = cols
        rows = np.concatenate([r[10] for r in self._rows]).astype(np.int64) if self._rows else \
            np.zeros(0, np.int64)
        vis = [r[11] for r in self._rows]
        gt_sample = np.repeat(idx, n_inst)
        gsize = np.diff(store.vox_offsets)[rows]
        boxes = store.inst_box[rows]
        with np.errstate(invalid="ignore", divide="ignore"):
            pred_vis = np.where(raw > 0, psize / np.maximum(raw, 1), np.nan)
        return AnalysisStats(
            class_names=sc.classes, thresholds=tuple(float(t) for t in sc.thresholds),
            sample_index=idx, sample_n_gt=n_inst,
            sample_level=crowding_mod.sample_levels(n_inst, protocol.crowding),
            pred_sample=sample_of.astype(np.int64), pred_inst=inst.astype(np.int64),
            pred_label=label.astype(np.int64),
            pred_score=score.astype(np.float64), pred_match=glob[:, :T].reshape(-1, T),
            pred_iou=iou.reshape(-1, T), pred_same_iou=same_iou, pred_same_gt=glob[:, T],
            pred_other_iou=other_iou, pred_other_gt=glob[:, T + 1],
            pred_dist=_xy_distance(ij.reshape(-1, 2), protocol.grid),
            pred_size=psize.astype(np.int64), pred_visibility=pred_vis,
            gt_sample=gt_sample, gt_label=store.inst_label[rows].astype(np.int64),
            gt_dist=np.hypot(boxes[:, 0], boxes[:, 1]), gt_size=gsize.astype(np.int64),
            gt_visibility=np.concatenate(vis) if vis else np.zeros(0),
        )


def accumulate_analysis(store, predictions, protocol, samples: Iterable[int] | None = None,
                        progress: bool = False) -> AnalysisStats:
    """The analysis pass over ``samples`` (store positions, default all); predictions as for scoring."""
    from metrics.sample import EvalSample

    acc = AnalysisAccumulator(store, protocol)
    idx = np.arange(store.n_samples) if samples is None else np.asarray(list(samples), dtype=np.int64)
    if len(idx) and (idx.min() < 0 or idx.max() >= store.n_samples or len(np.unique(idx)) != len(idx)):
        raise UserError(f"samples must be distinct store positions in 0..{store.n_samples - 1}")
    for s in tqdm(idx.tolist(), desc="analysis", unit="sample", disable=not progress):
        token = str(store.sample_token[s])
        acc.update(EvalSample(s, token, str(store.scene_name[s]), predictions.get(token)))
    return acc.result()
