"""Plain restatements of the released Occ3D semantic metrics, the references of metrics.occ3d_*.

Written from the released files' definitions (not their code):

- :class:`KitMIoU`: the CVPR 2023 occupancy challenge kit's ``Metric_mIoU`` (also in Occ3D,
  FB-OCC, SparseOcc's ``loaders/old_metrics.py``): per sample, the voxels selected by the mask,
  GT labels 0..17 only; a (GT, prediction) count matrix summed over samples; IoU per class as
  diagonal / (row + column - diagonal), 0 / 0 = NaN; the mean over the first 17 classes, NaN left out.
- :class:`KitFScore`: ``Metric_FScore``: voxels outside the mask become 255 in both grids; the
  centres of the voxels not 17 and not 255 are the points; nearest-neighbour distances both ways
  (here by brute force, exact); accuracy / completeness = fraction of distances below the
  threshold; F = 2 / (1 / (acc + eps) + 1 / (cmpl + eps)); no predicted point: all 0; the mean
  over samples. No GT point: the released code raises, so does this.
- :class:`SparseOccPanoptic`: SparseOcc's ``Metric_Panoptic``, with Python dicts and loops.

Masks are given already chosen (a bool grid, or None for every voxel): the released classes pick
mask_camera or mask_lidar from their flags, which is the same selection.
"""

from __future__ import annotations

import numpy as np

OCC3D_NAMES = ("others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle",
               "pedestrian", "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat",
               "sidewalk", "terrain", "manmade", "vegetation", "free")
# Metric_Panoptic's things, looked up by name in the list above
THINGS = ("car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle", "bicycle", "pedestrian")


def _select(a: np.ndarray, mask) -> np.ndarray:
    a = np.asarray(a)
    return a.reshape(-1) if mask is None else a[np.asarray(mask, bool)]


class KitMIoU:
    def __init__(self, n_classes: int = 18):
        self.n = n_classes
        self.hist = np.zeros((n_classes, n_classes))  # float, as released
        self.cnt = 0

    def add_batch(self, pred, gt, mask=None):
        self.cnt += 1
        g = _select(gt, mask).astype(np.int64)
        p = _select(pred, mask).astype(np.int64)
        keep = (g >= 0) & (g < self.n)
        if (p[keep] >= self.n).any():
            raise ValueError("the released matrix has no column for a prediction >= n_classes")
        np.add.at(self.hist, (g[keep], p[keep]), 1)  # one count per voxel

    def per_class_iou(self) -> np.ndarray:
        h = self.hist
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.diag(h) / (h.sum(axis=1) + h.sum(axis=0) - np.diag(h))

    def miou(self) -> float:
        iou = self.per_class_iou()[: self.n - 1]
        iou = iou[~np.isnan(iou)]
        return float(iou.mean()) if iou.size else float("nan")


def brute_nearest(points: np.ndarray, queries: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """Distance from each query to its nearest point, by trying every point (exact differences)."""
    out = np.empty(len(queries))
    for s in range(0, len(queries), chunk):
        q = queries[s : s + chunk]
        # |q - p|^2 from the coordinate differences (no |q|^2 + |p|^2 - 2 q.p cancellation)
        d2 = np.zeros((len(q), len(points)))
        for a in range(3):
            d2 += (q[:, a : a + 1] - points[None, :, a]) ** 2
        out[s : s + chunk] = np.sqrt(d2.min(axis=1))
    return out


class KitFScore:
    def __init__(self, threshold_acc=0.6, threshold_complete=0.6, voxel_size=0.4, lo=(-40.0, -40.0, -1.0),
                 void=(17, 255), eps=1e-8, nearest=brute_nearest):
        self.t_acc, self.t_cmpl, self.voxel, self.lo = threshold_acc, threshold_complete, voxel_size, lo
        self.void, self.eps, self.nearest = void, eps, nearest
        self.cnt, self.tot_acc, self.tot_cmpl, self.tot_f = 0, 0.0, 0.0, 0.0
        self.per_sample = []

    def _points(self, grid) -> np.ndarray:
        i, j, k = np.where(~np.isin(grid, self.void))
        v = self.voxel
        lo = self.lo
        return np.stack([i * v + v / 2 + lo[0], j * v + v / 2 + lo[1], k * v + v / 2 + lo[2]], 1)

    def add_batch(self, pred, gt, mask=None):
        self.cnt += 1
        pred, gt = np.array(pred, np.int64), np.array(gt, np.int64)
        if mask is not None:
            pred[~np.asarray(mask, bool)] = 255
            gt[~np.asarray(mask, bool)] = 255
        gp, pp = self._points(gt), self._points(pred)
        if len(pp) == 0:
            acc = cmpl = f = 0.0
        else:
            if len(gp) == 0:
                raise ValueError("no GT point (the released KD-tree of no points raises)")
            cmpl = float(np.mean(self.nearest(pp, gp) < self.t_cmpl))
            acc = float(np.mean(self.nearest(gp, pp) < self.t_acc))
            f = 2.0 / (1 / (acc + self.eps) + 1 / (cmpl + self.eps))
        self.tot_acc += acc
        self.tot_cmpl += cmpl
        self.tot_f += f
        self.per_sample.append((f, acc, cmpl))

    def fscore(self) -> float:
        return self.tot_f / self.cnt


class SparseOccPanoptic:
    """Metric_Panoptic: classes 0..16 counted, instance ids of the prediction as given (+1, so
    id 0 is a segment and -1 none), GT instances re-made per sample from the masked voxels."""

    def __init__(self, min_points=20, iou_above=0.5, eps=1e-5, names=OCC3D_NAMES, things=THINGS):
        self.names, self.things = names, things
        self.free = len(names) - 1
        self.min_points, self.iou_above, self.eps = min_points, iou_above, eps
        C = len(names)
        self.tp, self.fp, self.fn = (np.zeros(C, np.int64) for _ in range(3))
        self.iou = np.zeros(C)
        self.cnt = 0

    def _gt_segments(self, sem, inst) -> np.ndarray:
        """Per voxel, the GT segment id (0: none within its class)."""
        cls_of = {0: self.free}  # instance id -> its one class, or free when mixed / absent
        top = int(inst.max()) if inst.size else 0
        for i in range(1, top + 1):
            cs = set(sem[inst == i].tolist())
            cls_of[i] = cs.pop() if len(cs) == 1 else self.free
        seg = np.zeros(len(sem), np.int64)
        nxt = 1
        for c in range(self.free):
            if not (sem == c).any():
                continue
            if self.names[c] in self.things:
                for i in range(top + 1):
                    if cls_of.get(i, self.free) == c:
                        seg[inst == i] = nxt
                        nxt += 1
            else:
                seg[sem == c] = nxt
                nxt += 1
        return seg

    def add_batch(self, pred_sem, gt_sem, pred_inst, gt_inst, mask=None):
        self.cnt += 1
        ps, gs = _select(pred_sem, mask).astype(np.int64), _select(gt_sem, mask).astype(np.int64)
        pi, gi = _select(pred_inst, mask).astype(np.int64), _select(gt_inst, mask).astype(np.int64)
        gseg = self._gt_segments(gs, gi) + 1
        pseg = pi + 1
        for c in range(self.free):
            g_area, p_area, inter = {}, {}, {}
            for v in range(len(gs)):
                g = gseg[v] if gs[v] == c else 0
                p = pseg[v] if ps[v] == c else 0
                if g > 0:
                    g_area[g] = g_area.get(g, 0) + 1
                if p > 0:
                    p_area[p] = p_area.get(p, 0) + 1
                if g > 0 and p > 0:
                    inter[(g, p)] = inter.get((g, p), 0) + 1
            g_hit, p_hit = set(), set()
            for (g, p), n in inter.items():
                iou = n / (g_area[g] + p_area[p] - n)
                if iou > self.iou_above:
                    self.tp[c] += 1
                    self.iou[c] += iou
                    g_hit.add(g)
                    p_hit.add(p)
            self.fn[c] += sum(1 for g, a in g_area.items() if a >= self.min_points and g not in g_hit)
            self.fp[c] += sum(1 for p, a in p_area.items() if a >= self.min_points and p not in p_hit)

    def per_class(self):
        """(PQ, SQ, RQ) per class 0..16, NaN where the class has no TP, FP or FN."""
        tp, fp, fn = (a[: self.free].astype(float) for a in (self.tp, self.fp, self.fn))
        sq = self.iou[: self.free] / np.maximum(tp, self.eps)
        rq = tp / np.maximum(tp + 0.5 * fp + 0.5 * fn, self.eps)
        pq = sq * rq
        empty = (tp + fp + fn) == 0
        for a in (pq, sq, rq):
            a[empty] = np.nan
        return pq, sq, rq

    def means(self):
        return tuple(float(np.nanmean(a)) if (~np.isnan(a)).any() else float("nan") for a in self.per_class())
