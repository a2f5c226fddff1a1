"""Voxel panoptic quality (PQ, SQ, RQ per class), exactly as SparseOcc's ``Metric_Panoptic``
(docs/occ3d_metrics.md).

Per sample, over the scored voxels (the mask), for every class c of 0..16 (free is not counted):

- GT segments of c: for a thing class (the protocol's ``panoptic_thing_classes``), one per GT
  instance id >= 1 whose scored voxels all carry one class, that class being c; the scored
  voxels of c left over (no instance, or an instance mixing classes) form one more segment.
  Every other class is one segment.
- predicted segments of c: the voxels predicted c, split by predicted instance id (id 0 is a
  segment like any other, a negative id is none), as the released code adds 1 and drops 0.
- a (GT, predicted) pair with IoU > 0.5 (voxels of c) is a TP and adds its IoU; an unmatched
  segment with at least ``panoptic_min_segment_voxels`` voxels is an FN (GT) or FP (predicted).

Summed over the split: SQ = IoU sum / max(TP, eps), RQ = TP / max(TP + FP / 2 + FN / 2, eps),
PQ = SQ RQ; a class without TP, FP or FN is NaN and left out of the means.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from guide_bench.core.errors import UserError
from metrics.means import nanmean
from metrics.occ3d_semantic import SemanticConfig, check_labels, check_mask, voxel_geometry


def _check_instances(a, cfg: SemanticConfig, what: str) -> np.ndarray:
    a = np.asarray(a)
    if tuple(a.shape) != tuple(cfg.shape):
        raise UserError(f"{what}: shape {a.shape}, expected {tuple(cfg.shape)}")
    if a.dtype.kind not in "ui":
        raise UserError(f"{what}: dtype {a.dtype}, expected integer instance ids")
    if a.dtype.kind == "u" and a.dtype.itemsize == 8 and a.size and a.max() > np.iinfo(np.int64).max:
        raise UserError(f"{what}: instance id {int(a.max())} does not fit in int64")
    return a.astype(np.int64, copy=False)


@dataclass
class PanopticStats:
    """Per class (C = 18, free last and never counted): TP, FP, FN segment counts and the sum of
    the TP pairs' IoUs, summed over samples; ``tokens`` the samples in the order added."""

    cfg: SemanticConfig
    tp: np.ndarray | None = None
    fp: np.ndarray | None = None
    fn: np.ndarray | None = None
    tokens: list = field(default_factory=list)
    # per-sample IoU sums, totalled with one rounding (math.fsum) so that shards merged in any
    # order give the one-pass number exactly
    iou_parts: list = field(default_factory=list, repr=False)

    def __post_init__(self):
        C = self.cfg.n_classes
        for k in ("tp", "fp", "fn"):
            if getattr(self, k) is None:
                setattr(self, k, np.zeros(C, np.int64))

    @property
    def iou_sum(self) -> np.ndarray:
        """(C,) float64: the sum over samples of the TP pairs' IoUs, rounded once."""
        if not self.iou_parts:
            return np.zeros(self.cfg.n_classes, np.float64)
        return np.array([math.fsum(col) for col in np.stack(self.iou_parts).T])

    @property
    def n_samples(self) -> int:
        return len(self.tokens)

    def update(self, gt_sem, gt_inst, pred_sem, pred_inst, mask, token: str = "") -> None:
        """Add one sample: label and instance grids of GT and prediction, bool grid of scored voxels."""
        cfg = self.cfg
        w = f"sample {token}" if token else "sample"
        keep, _ = voxel_geometry(cfg)
        m = check_mask(mask, cfg, f"{w}: mask").reshape(-1) & keep
        gs = check_labels(gt_sem, cfg, f"{w}: GT semantics").reshape(-1)[m].astype(np.int64)
        ps = check_labels(pred_sem, cfg, f"{w}: predicted semantics").reshape(-1)[m].astype(np.int64)
        gi = _check_instances(gt_inst, cfg, f"{w}: GT instances").reshape(-1)[m]
        pi = _check_instances(pred_inst, cfg, f"{w}: predicted instances").reshape(-1)[m]
        tp, iou, fp, fn = sample_counts(cfg, gs, gi, ps, pi)
        self.tp += tp
        self.iou_parts.append(np.asarray(iou, np.float64))
        self.fp += fp
        self.fn += fn
        self.tokens.append(token)

    def merge(self, other: PanopticStats) -> PanopticStats:
        if other.cfg != self.cfg:
            raise UserError("panoptic statistics of different configurations cannot be merged")
        both = (set(self.tokens) & set(other.tokens)) - {""}
        if both:
            raise UserError(f"panoptic statistics overlap in {len(both)} samples, e.g. {sorted(both)[0]}")
        out = PanopticStats(self.cfg, self.tp + other.tp, self.fp + other.fp, self.fn + other.fn,
                            self.tokens + other.tokens)
        out.iou_parts = self.iou_parts + other.iou_parts
        return out

    def compute(self) -> dict:
        """PQ, SQ, RQ (means over the classes 0..16 that have a TP, FP or FN) and per class."""
        cfg, F = self.cfg, self.cfg.free
        tp, fp, fn = (a[:F].astype(np.float64) for a in (self.tp, self.fp, self.fn))
        sq = self.iou_sum[:F] / np.maximum(tp, cfg.panoptic_eps)
        rq = tp / np.maximum(tp + 0.5 * fp + 0.5 * fn, cfg.panoptic_eps)
        pq = sq * rq
        empty = (tp + fp + fn) == 0
        pq[empty], sq[empty], rq[empty] = np.nan, np.nan, np.nan
        names = cfg.class_names[:F]
        return {
            "protocol": {"classes": list(names), "things": list(cfg.panoptic_things), "mask": cfg.mask,
                         "iou_above": cfg.panoptic_iou_above, "min_segment_voxels": cfg.panoptic_min_segment,
                         "eps": cfg.panoptic_eps},
            "n_samples": self.n_samples, "PQ": nanmean(pq), "SQ": nanmean(sq), "RQ": nanmean(rq),
            "nan_classes": [names[c] for c in range(F) if empty[c]],
            "per_class": {names[c]: {"PQ": float(pq[c]), "SQ": float(sq[c]), "RQ": float(rq[c]),
                                     "TP": int(tp[c]), "FP": int(fp[c]), "FN": int(fn[c])} for c in range(F)},
        }


def gt_segments(cfg: SemanticConfig, gs: np.ndarray, gi: np.ndarray) -> np.ndarray:
    """Per scored voxel, its GT segment id within its class: a thing's pure instance id (>= 1),
    else 0 (a thing's left-over voxels; every voxel of any other class)."""
    pure = np.zeros(0, bool)
    pos = gi >= 1
    if pos.any():
        pairs = np.unique(gi[pos] * 256 + gs[pos])  # distinct (instance, class) pairs
        n_cls = np.bincount(pairs // 256)  # classes per instance id
        pure = n_cls == 1
    things = np.array([c in cfg.panoptic_things for c in cfg.class_names] + [False] * (256 - cfg.n_classes))
    ok = pos & things[gs]
    ok[ok] = pure[gi[ok]]
    return np.where(ok, gi, 0)


def _segments(cls: np.ndarray, ids: np.ndarray):
    """Dense segment numbers of (class, id) pairs: (class of each segment, index per voxel, areas)."""
    k = int(ids.max()) + 1 if ids.size else 1
    keys, inv, area = np.unique(cls * k + ids, return_inverse=True, return_counts=True)
    return keys // k, inv.reshape(-1), area


def sample_counts(cfg: SemanticConfig, gs, gi, ps, pi):
    """One sample's (TP, IoU sum, FP, FN) per class from its scored voxels' labels and ids."""
    C, F = cfg.n_classes, cfg.free
    tp, fp, fn = (np.zeros(C, np.int64) for _ in range(3))
    iou_sum = np.zeros(C, np.float64)
    g_ok = gs < F
    p_ok = (ps < F) & (pi >= 0)
    g_cls, g_inv, g_area = _segments(gs[g_ok], gt_segments(cfg, gs, gi)[g_ok])
    p_cls, p_inv, p_area = _segments(ps[p_ok], pi[p_ok])
    g_of = np.full(len(gs), -1, np.int64)
    p_of = np.full(len(gs), -1, np.int64)
    g_of[g_ok] = g_inv
    p_of[p_ok] = p_inv
    both = (g_of >= 0) & (p_of >= 0) & (gs == ps)  # the voxels of a GT and a predicted segment of one class
    n_p = max(len(p_cls), 1)
    pairs, inter = np.unique(g_of[both] * n_p + p_of[both], return_counts=True)
    g, p = pairs // n_p, pairs % n_p
    iou = inter / (g_area[g] + p_area[p] - inter).astype(np.float64)
    hit = iou > cfg.panoptic_iou_above
    tp += np.bincount(g_cls[g[hit]], minlength=C)
    iou_sum += np.bincount(g_cls[g[hit]], weights=iou[hit], minlength=C)
    g_hit = np.zeros(len(g_cls), bool)
    p_hit = np.zeros(len(p_cls), bool)
    g_hit[g[hit]] = True
    p_hit[p[hit]] = True
    big = cfg.panoptic_min_segment
    fn += np.bincount(g_cls[(g_area >= big) & ~g_hit], minlength=C)
    fp += np.bincount(p_cls[(p_area >= big) & ~p_hit], minlength=C)
    return tp, iou_sum, fp, fn


class PanopticAccumulator:
    """Voxel PQ of the samples it is given (metrics/sample.py): GT semantics and instances from the
    sample's ``pano_gt`` grids (a sparseocc build-gt tree), the masks from ``occ3d_gt``, the
    prediction's semantics and instances from ``pred_grids``."""

    name = "panoptic"

    def __init__(self, cfg: SemanticConfig):
        self.cfg, self.stats = cfg, PanopticStats(cfg)

    def update(self, sample) -> None:
        from metrics.occ3d_semantic import combine_masks

        masks = sample.grid("occ3d_gt")
        g_sem, g_inst = sample.grid("pano_gt")
        p_sem, p_inst = sample.grid("pred_grids")
        if p_inst is None:
            raise UserError(f"sample {sample.token}: the prediction has no instance grid (pano_inst or "
                            "instances), but voxel PQ runs on this split")
        mask = combine_masks(masks.mask_camera, masks.mask_lidar, self.cfg.mask)
        self.stats.update(g_sem, g_inst, p_sem, p_inst, mask, sample.token)

    def merge(self, other: PanopticAccumulator) -> PanopticAccumulator:
        out = PanopticAccumulator(self.cfg)
        out.stats = self.stats.merge(other.stats)
        return out

    def result(self) -> PanopticStats:
        return self.stats
