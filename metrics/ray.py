"""RayIoU and RayPQ (SparseOcc's ray-based metrics, docs/ray_metrics.md) as sufficient statistics.

Per sample, the prediction and the GT are cast from the same origins (metrics.ray_cast);
rays whose GT label is free are dropped. :func:`cast_sample` casts one sample,
:meth:`RayStats.add` turns its rays into counts summed over samples (``merge`` combines
shards) and :func:`compute` gives every number, also per BEV distance ring of the rays' GT
hits. Class indices are the Occ3D ones (0 others ... 16 vegetation, 17 free); the tables cover
the 17 non-free classes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cache

import numpy as np

from guide_bench.core.errors import UserError
from metrics import ray_kernels
from metrics.bins import assign_bins, bev_distance, bin_ranges
from metrics.means import nanmean
from metrics.ray_cast import check_rays, lidar_end_points, lidar_rays, occupancy_bits, to_voxel_units, walk

THRESHOLDS = (1.0, 2.0, 4.0)  # metres, on |d_pred - d_gt|
# PQ "things": each GT instance of these is a segment; every other class is one segment per sample
THING_CLASSES = ("car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle", "bicycle",
                 "pedestrian")
MAX_ORIGIN_M = 1e4  # the lidar rays' origins, metres from the ego (they are within 39 m)
MIN_SEGMENT_RAYS = 10  # an unmatched segment with fewer rays is neither FP nor FN
PQ_EPS = 1e-5
_EMPTY = np.zeros(0, np.int64)  # no instance grid


@dataclass(frozen=True)
class RayConfig:
    """What the metrics need to know about the grid and the classes."""

    class_names: tuple[str, ...]  # Occ3D classes, free last
    shape: tuple[int, int, int] = (200, 200, 16)
    range_min: tuple[float, float, float] = (-40.0, -40.0, -1.0)
    voxel_size: float = 0.4
    thresholds: tuple[float, ...] = THRESHOLDS
    # ring edges of the GT hit's BEV distance (m), as the semantic metrics' (protocol.semantic)
    distance_bins_m: tuple[float, ...] = (0.0, 20.0, 30.0, 40.0)

    def __post_init__(self):
        e = self.distance_bins_m
        if not e or e[0] < 0 or any(b <= a for a, b in zip(e, e[1:])):
            raise UserError(f"ray distance_bins_m {e}: expected increasing edges >= 0")

    @property
    def free(self) -> int:
        return len(self.class_names) - 1

    @property
    def n_bins(self) -> int:
        return len(self.distance_bins_m)

    def bin_ranges(self) -> list[tuple[float, float | None]]:
        """[lo, hi) per ring in metres; the last ring has no upper edge (None)."""
        return bin_ranges(self.distance_bins_m)

    @property
    def things(self) -> np.ndarray:
        """Per class: is it a PQ thing."""
        return np.array([c in THING_CLASSES for c in self.class_names], bool)


@dataclass
class SampleRays:
    """The kept rays of one sample (GT label not free): labels, instance ids, distances (m)."""

    gt_label: np.ndarray
    pred_label: np.ndarray
    gt_dist: np.ndarray  # float32
    pred_dist: np.ndarray  # float32
    gt_inst: np.ndarray | None = None
    pred_inst: np.ndarray | None = None
    n_cast: int = 0  # rays cast before dropping the free-GT ones
    gt_voxel: np.ndarray | None = None  # flat index of the GT hit voxel (None: the rays are in no ring)


def cast_sample(cfg: RayConfig, origins_m: np.ndarray, gt_sem: np.ndarray, pred_sem: np.ndarray,
                gt_inst: np.ndarray | None = None, pred_inst: np.ndarray | None = None,
                rays: np.ndarray | None = None, parallel: bool = True) -> SampleRays:
    """Cast ``rays`` (default: the 14,040 lidar rays) from every origin (T, 3) in the ego frame
    (metres) through the GT and the predicted grids; keep the rays whose GT label is not free.
    ``parallel``: as for metrics.ray_cast.cast_rays."""
    lidar = rays is None
    rays = lidar_rays() if lidar else np.asarray(rays, np.float32)
    origins_m = np.asarray(origins_m, np.float64).reshape(-1, 3)
    shape = tuple(cfg.shape)
    for name, g in (("GT semantics", gt_sem), ("predicted semantics", pred_sem), ("GT instances", gt_inst),
                    ("predicted instances", pred_inst)):
        if g is not None and tuple(np.shape(g)) != shape:
            raise UserError(f"{name} have shape {tuple(np.shape(g))}, expected {shape}")
    ov = to_voxel_units(origins_m, cfg.range_min, cfg.voxel_size)
    ev = lidar_end_points(origins_m, rays, cfg.range_min, cfg.voxel_size)
    if not lidar:
        check_rays(ov, ev)
    elif not (np.isfinite(origins_m).all() and (np.abs(origins_m) <= MAX_ORIGIN_M).all()):
        # within this, an origin plus a unit direction differs from the origin in float32
        raise UserError(f"ray origins must be finite and within {MAX_ORIGIN_M:g} m of the ego")
    gt_flat, pred_flat = np.asarray(gt_sem).reshape(-1), np.asarray(pred_sem).reshape(-1)
    n = ev.shape[0] * ev.shape[1]
    dist, vox = np.empty((2, n), np.float32), np.empty((2, n), np.int64)
    walk(occupancy_bits(gt_flat, pred_flat, cfg.free), 2, shape, ov, ev, cfg.voxel_size, dist, vox, parallel)
    inst = [_EMPTY if a is None else np.asarray(a).reshape(-1) for a in (gt_inst, pred_inst)]
    g, p, gd, pd, gi, pi, gv = ray_kernels.kept_rays(gt_flat, pred_flat, inst[0], inst[1], vox, dist,
                                                     cfg.free)
    return SampleRays(gt_label=g, pred_label=p, gt_dist=gd, pred_dist=pd,
                      gt_inst=None if gt_inst is None else gi, pred_inst=None if pred_inst is None else pi,
                      n_cast=vox.shape[1], gt_voxel=gv)


@cache
def _column_rings(cfg: RayConfig) -> np.ndarray:
    """Per BEV column (x * Y + y) of the grid: the ring of its centre's distance from the ego
    (-1: below the first edge), by the semantic metrics' functions (a voxel is in one ring for
    both)."""
    d = bev_distance(cfg.shape, cfg.range_min, cfg.voxel_size).reshape(-1)
    rings = assign_bins(d, cfg.distance_bins_m)
    rings.flags.writeable = False
    return rings


def ray_rings(cfg: RayConfig, gt_voxel: np.ndarray) -> np.ndarray:
    """Per ray: the distance ring of its GT hit voxel (flat index), -1 below the first edge."""
    return _column_rings(cfg)[np.asarray(gt_voxel, np.int64) // cfg.shape[2]]


# ----------------------------------------------------------------------------- statistics


@dataclass
class SampleCounts:
    """One sample's share of :class:`RayStats` (computed on a worker thread, added in order)."""

    gt_cnt: np.ndarray  # (C,)
    pred_cnt: np.ndarray  # (C,)
    tp: np.ndarray  # (J, C)
    pq: tuple | None  # pq_counts' (TP, IoU sum, FP, FN), None without instances
    n_rays: int
    n_cast: int
    ring_rays: np.ndarray  # (B,) kept rays per distance ring
    ring_gt_cnt: np.ndarray  # (B, C)
    ring_pred_cnt: np.ndarray  # (B, C)
    ring_tp: np.ndarray  # (B, J, C)


def sample_counts(cfg: RayConfig, rays: SampleRays) -> SampleCounts:
    """RayIoU ray counts, whole and per distance ring (and RayPQ segment counts when both
    instance arrays are present)."""
    g, p = np.asarray(rays.gt_label, np.int64), np.asarray(rays.pred_label, np.int64)
    l1 = ray_kernels.l1_errors(np.asarray(rays.gt_dist, np.float32), np.asarray(rays.pred_dist, np.float32))
    # counted per group, group 0 the rays in no ring, groups 1.. the rings: the whole is their sum
    ring = np.full(len(g), -1, np.int64) if rays.gt_voxel is None else ray_rings(cfg, rays.gt_voxel)
    n, gt_cnt, pred_cnt, tp = ray_kernels.iou_counts(g, p, l1, ring + 1, cfg.n_bins + 1, _thresholds(cfg),
                                                     len(cfg.class_names))
    pq = None
    if rays.gt_inst is not None and rays.pred_inst is not None:
        pq = pq_counts(cfg, g, rays.gt_inst, p, rays.pred_inst, l1)
    return SampleCounts(gt_cnt=gt_cnt.sum(0), pred_cnt=pred_cnt.sum(0), tp=tp.sum(0), pq=pq, n_rays=len(g),
                        n_cast=rays.n_cast, ring_rays=n[1:], ring_gt_cnt=gt_cnt[1:],
                        ring_pred_cnt=pred_cnt[1:], ring_tp=tp[1:])


def _thresholds(cfg: RayConfig) -> np.ndarray:
    # float32: the released code compares its float32 errors with Python floats, in float32
    return np.asarray(cfg.thresholds, np.float32)


def _zeros(cfg: RayConfig, dtype=np.int64) -> np.ndarray:
    return np.zeros((len(cfg.thresholds), len(cfg.class_names)), dtype)


_RING_COUNTS = ("ring_rays", "ring_gt_cnt", "ring_pred_cnt", "ring_tp")


@dataclass
class RayStats:
    """Sums over samples: RayIoU ray counts (also per distance ring) and RayPQ segment counts per
    (threshold, class)."""

    cfg: RayConfig
    n_samples: int = 0
    n_rays: int = 0  # kept rays
    n_cast: int = 0
    n_origins: int = 0
    gt_cnt: np.ndarray | None = None  # (C,)
    pred_cnt: np.ndarray | None = None  # (C,)
    tp: np.ndarray | None = None  # (J, C)
    ring_rays: np.ndarray | None = None  # (B,) the same per distance ring of the GT hit
    ring_gt_cnt: np.ndarray | None = None  # (B, C)
    ring_pred_cnt: np.ndarray | None = None  # (B, C)
    ring_tp: np.ndarray | None = None  # (B, J, C)
    pq_samples: int = 0  # samples with instance grids
    pq_tp: np.ndarray | None = None
    pq_fp: np.ndarray | None = None
    pq_fn: np.ndarray | None = None
    sample_tokens: list = field(default_factory=list)
    # per-sample IoU sums: their total is rounded once (math.fsum), so it does not depend on the
    # order samples arrive in: shards on threads or workers merge to the one-pass number exactly
    pq_iou_parts: list = field(default_factory=list, repr=False)

    def __post_init__(self):
        C = len(self.cfg.class_names)
        for k in ("gt_cnt", "pred_cnt"):
            if getattr(self, k) is None:
                setattr(self, k, np.zeros(C, np.int64))
        for k in ("tp", "pq_tp", "pq_fp", "pq_fn"):
            if getattr(self, k) is None:
                setattr(self, k, _zeros(self.cfg))
        B, J = self.cfg.n_bins, len(self.cfg.thresholds)
        for k, shape in (("ring_rays", (B,)), ("ring_gt_cnt", (B, C)), ("ring_pred_cnt", (B, C)),
                         ("ring_tp", (B, J, C))):
            if getattr(self, k) is None:
                setattr(self, k, np.zeros(shape, np.int64))

    def add(self, rays: SampleRays, n_origins: int, token: str = "") -> None:
        """Add one sample's kept rays (RayPQ too when both instance arrays are present)."""
        self.add_counts(sample_counts(self.cfg, rays), n_origins, token)

    def add_counts(self, c: SampleCounts, n_origins: int, token: str = "") -> None:
        """Add one sample's counts (:func:`sample_counts`)."""
        self.gt_cnt += c.gt_cnt
        self.pred_cnt += c.pred_cnt
        self.tp += c.tp
        for k in _RING_COUNTS:
            setattr(self, k, getattr(self, k) + getattr(c, k))
        if c.pq is not None:
            tp, iou, fp, fn = c.pq
            self.pq_tp += tp
            self.pq_iou_parts.append(np.asarray(iou, np.float64))
            self.pq_fp += fp
            self.pq_fn += fn
            self.pq_samples += 1
        self.n_samples += 1
        self.n_rays += c.n_rays
        self.n_cast += c.n_cast
        self.n_origins += n_origins
        self.sample_tokens.append(token)

    def merge(self, other: RayStats) -> RayStats:
        """The statistics of both shards (each sample must be in only one)."""
        if other.cfg != self.cfg:
            raise UserError("ray statistics of different configurations cannot be merged")
        both = set(self.sample_tokens) & set(other.sample_tokens) - {""}
        if both:
            raise UserError(f"ray statistics overlap in {len(both)} samples, e.g. {sorted(both)[0]}")
        out = RayStats(self.cfg)
        for k in ("n_samples", "n_rays", "n_cast", "n_origins", "pq_samples", "gt_cnt", "pred_cnt", "tp",
                  *_RING_COUNTS, "pq_tp", "pq_fp", "pq_fn"):
            setattr(out, k, getattr(self, k) + getattr(other, k))
        out.sample_tokens = self.sample_tokens + other.sample_tokens
        out.pq_iou_parts = self.pq_iou_parts + other.pq_iou_parts
        return out

    @property
    def pq_iou(self) -> np.ndarray:
        """(J, C) float64: the sum over samples of the matched segments' IoUs, rounded once."""
        parts = self.pq_iou_parts
        if not parts:
            return _zeros(self.cfg, np.float64)
        stacked = np.stack(parts).reshape(len(parts), -1)
        return np.array([math.fsum(col) for col in stacked.T]).reshape(parts[0].shape)


def relabel_gt_segments(cfg: RayConfig, gt_label: np.ndarray, gt_inst: np.ndarray) -> np.ndarray:
    """Per kept ray, its GT segment id within its class: a thing's instance id when that
    instance's rays all carry one class, else 0 (every other class: one segment per sample;
    a thing ray without a pure instance: the class's pseudo-segment)."""
    ids = _instance_ids(gt_inst)
    return ray_kernels.gt_segment_ids(np.asarray(gt_label, np.int64), ids, cfg.things)


def _instance_ids(gt_inst) -> np.ndarray:
    ids = np.asarray(gt_inst, np.int64)
    if len(ids) and ids.min() < 0:
        raise UserError("GT instance ids must be >= 0 (0: none)")
    return ids


def pq_counts(cfg: RayConfig, gt_label, gt_inst, pred_label, pred_inst, l1):
    """One sample's (TP, sum of TP IoUs, FP, FN) per (threshold, class), classes 0..free-1.

    Segments are (class, id) pairs with their ray counts: GT ones from relabel_gt_segments,
    predicted ones from the ids + 1 (the released code's shift; ids + 1 <= 0 are no segment).
    Intersections count the rays of a GT and a predicted segment of the same class within the
    distance threshold; a pair with IoU > 0.5 is a TP, unmatched segments of at least
    MIN_SEGMENT_RAYS rays are FN / FP."""
    return ray_kernels.pq_counts(np.asarray(gt_label, np.int64), _instance_ids(gt_inst),
                                 np.asarray(pred_label, np.int64), np.asarray(pred_inst, np.int64),
                                 np.asarray(l1, np.float32), cfg.things, cfg.free, _thresholds(cfg),
                                 MIN_SEGMENT_RAYS, len(cfg.class_names))


# ----------------------------------------------------------------------------- numbers


def _ray_iou(cfg: RayConfig, gt_cnt, pred_cnt, tp) -> np.ndarray:
    """(J, free) IoU per threshold and non-free class; NaN where a class has no ray."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return (tp / (gt_cnt + pred_cnt - tp))[:, : cfg.free]


def _rayiou_means(iou: np.ndarray, thr_keys: list[str]) -> dict:
    return {"RayIoU": nanmean(iou), **{f"RayIoU@{k}": nanmean(iou[j]) for j, k in enumerate(thr_keys)}}


def compute(stats: RayStats) -> dict:
    """RayIoU (and RayPQ when instance grids were given) as a summary dict (raw fractions, NaN
    where undefined); RayIoU also per distance ring of the GT hits."""
    cfg = stats.cfg
    names = cfg.class_names[: cfg.free]
    F = cfg.free
    iou = _ray_iou(cfg, stats.gt_cnt, stats.pred_cnt, stats.tp)
    thr_keys = [f"{t:g}" for t in cfg.thresholds]
    out = {
        "n_samples": stats.n_samples, "n_origins": stats.n_origins, "n_rays_cast": stats.n_cast,
        "n_rays_kept": stats.n_rays, "thresholds_m": list(cfg.thresholds),
        **_rayiou_means(iou, thr_keys),
        "RayIoU_per_class": {c: {k: float(iou[j, i]) for j, k in enumerate(thr_keys)}
                             for i, c in enumerate(names)},
        "ray_counts": {c: {"gt": int(stats.gt_cnt[i]), "pred": int(stats.pred_cnt[i]),
                           "tp": {k: int(stats.tp[j, i]) for j, k in enumerate(thr_keys)}}
                       for i, c in enumerate(names)},
        "RayIoU_per_distance_bin": [
            {"range_m": [lo, hi], "n_rays": int(stats.ring_rays[b]),
             **_rayiou_means(_ray_iou(cfg, stats.ring_gt_cnt[b], stats.ring_pred_cnt[b], stats.ring_tp[b]),
                             thr_keys)}
            for b, (lo, hi) in enumerate(cfg.bin_ranges())],
    }
    if stats.pq_samples:
        if stats.pq_samples != stats.n_samples:
            raise UserError(f"RayPQ needs instance grids for every sample: {stats.pq_samples} of "
                             f"{stats.n_samples} have them")
        tp, fp, fn = (a[:, :F].astype(np.float64) for a in (stats.pq_tp, stats.pq_fp, stats.pq_fn))
        sq = stats.pq_iou[:, :F] / np.maximum(tp, PQ_EPS)
        rq = tp / np.maximum(tp + 0.5 * fp + 0.5 * fn, PQ_EPS)
        pq = sq * rq
        empty = (tp + fp + fn) == 0
        pq[empty], sq[empty], rq[empty] = np.nan, np.nan, np.nan
        out.update({
            "RayPQ": nanmean(pq),
            **{f"RayPQ@{k}": nanmean(pq[j]) for j, k in enumerate(thr_keys)},
            "RayPQ_per_class": {c: {k: {"PQ": float(pq[j, i]), "SQ": float(sq[j, i]), "RQ": float(rq[j, i]),
                                        "TP": int(tp[j, i]), "FP": int(fp[j, i]), "FN": int(fn[j, i])}
                                    for j, k in enumerate(thr_keys)} for i, c in enumerate(names)},
        })
    return out
