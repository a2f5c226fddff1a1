"""RayIoU and RayPQ (SparseOcc's ray-based metrics, RAYMETRICS.md) as sufficient statistics.

Per sample, the prediction and the GT are cast from the same origins (metrics.ray_cast);
rays whose GT label is free are dropped. :func:`cast_sample` casts one sample,
:meth:`RayStats.add` turns its rays into counts summed over samples (``merge`` combines
shards) and :func:`compute` gives every number. Class indices are the Occ3D ones (0 others ... 16
vegetation, 17 free); the tables cover the 17 non-free classes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from metrics.ray_cast import cast_rays, lidar_rays, ray_endpoints, to_voxel_units

THRESHOLDS = (1.0, 2.0, 4.0)  # metres, on |d_pred - d_gt|
# PQ "things": each GT instance of these is a segment; every other class is one segment per sample
THING_CLASSES = ("car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle", "bicycle",
                 "pedestrian")
MIN_SEGMENT_RAYS = 10  # an unmatched segment with fewer rays is neither FP nor FN
PQ_EPS = 1e-5
_CODE = 1 << 32  # (id, class) pair code = id * _CODE + class
_DENSE = 1 << 22  # codes below this are counted with a bincount


@dataclass(frozen=True)
class RayConfig:
    """What the metrics need to know about the grid and the classes."""

    class_names: tuple[str, ...]  # Occ3D classes, free last
    shape: tuple[int, int, int] = (200, 200, 16)
    range_min: tuple[float, float, float] = (-40.0, -40.0, -1.0)
    voxel_size: float = 0.4
    thresholds: tuple[float, ...] = THRESHOLDS

    @property
    def free(self) -> int:
        return len(self.class_names) - 1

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


def cast_sample(cfg: RayConfig, origins_m: np.ndarray, gt_sem: np.ndarray, pred_sem: np.ndarray,
                gt_inst: np.ndarray | None = None, pred_inst: np.ndarray | None = None,
                rays: np.ndarray | None = None, parallel: bool = True) -> SampleRays:
    """Cast ``rays`` (default: the 14,040 lidar rays) from every origin (T, 3) in the ego frame
    (metres) through the GT and the predicted grids; keep the rays whose GT label is not free.
    ``parallel``: as for metrics.ray_cast.cast_rays."""
    rays = lidar_rays() if rays is None else np.asarray(rays, np.float32)
    origins_m = np.asarray(origins_m, np.float64).reshape(-1, 3)
    shape = tuple(cfg.shape)
    for name, g in (("GT semantics", gt_sem), ("predicted semantics", pred_sem), ("GT instances", gt_inst),
                    ("predicted instances", pred_inst)):
        if g is not None and tuple(np.shape(g)) != shape:
            raise ValueError(f"{name} have shape {tuple(np.shape(g))}, expected {shape}")
    ov = to_voxel_units(origins_m, cfg.range_min, cfg.voxel_size)
    ev = to_voxel_units(ray_endpoints(origins_m, rays), cfg.range_min, cfg.voxel_size)
    gt_flat, pred_flat = np.asarray(gt_sem).reshape(-1), np.asarray(pred_sem).reshape(-1)
    dist, vox = cast_rays([gt_flat != cfg.free, pred_flat != cfg.free], shape, ov, ev, cfg.voxel_size,
                           parallel)
    g_lab = gt_flat[vox[0]].astype(np.int64)
    keep = g_lab != cfg.free
    gv, pv = vox[0][keep], vox[1][keep]

    def inst(grid, v):
        return None if grid is None else np.asarray(grid).reshape(-1)[v].astype(np.int64)

    return SampleRays(gt_label=g_lab[keep], pred_label=pred_flat[pv].astype(np.int64),
                      gt_dist=dist[0][keep], pred_dist=dist[1][keep], gt_inst=inst(gt_inst, gv),
                      pred_inst=inst(pred_inst, pv), n_cast=len(g_lab))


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


def sample_counts(cfg: RayConfig, rays: SampleRays) -> SampleCounts:
    """RayIoU ray counts (and RayPQ segment counts when both instance arrays are present)."""
    C = len(cfg.class_names)
    g, p = rays.gt_label, rays.pred_label
    l1 = np.abs(rays.pred_dist - rays.gt_dist)  # float32, as the released code subtracts
    same = g == p
    tp = np.stack([np.bincount(g[same & (l1 < thr)], minlength=C)[:C] for thr in cfg.thresholds])
    pq = None
    if rays.gt_inst is not None and rays.pred_inst is not None:
        pq = pq_counts(cfg, g, rays.gt_inst, p, rays.pred_inst, l1)
    return SampleCounts(gt_cnt=np.bincount(g[g < C], minlength=C)[:C],
                        pred_cnt=np.bincount(p[(p >= 0) & (p < C)], minlength=C)[:C], tp=tp, pq=pq,
                        n_rays=len(g), n_cast=rays.n_cast)


def _zeros(cfg: RayConfig, dtype=np.int64) -> np.ndarray:
    return np.zeros((len(cfg.thresholds), len(cfg.class_names)), dtype)


@dataclass
class RayStats:
    """Sums over samples: RayIoU ray counts and RayPQ segment counts per (threshold, class)."""

    cfg: RayConfig
    n_samples: int = 0
    n_rays: int = 0  # kept rays
    n_cast: int = 0
    n_origins: int = 0
    gt_cnt: np.ndarray | None = None  # (C,)
    pred_cnt: np.ndarray | None = None  # (C,)
    tp: np.ndarray | None = None  # (J, C)
    pq_samples: int = 0  # samples with instance grids
    pq_tp: np.ndarray | None = None
    pq_iou: np.ndarray | None = None  # float64
    pq_fp: np.ndarray | None = None
    pq_fn: np.ndarray | None = None
    sample_tokens: list = field(default_factory=list)

    def __post_init__(self):
        C = len(self.cfg.class_names)
        for k in ("gt_cnt", "pred_cnt"):
            if getattr(self, k) is None:
                setattr(self, k, np.zeros(C, np.int64))
        for k in ("tp", "pq_tp", "pq_fp", "pq_fn"):
            if getattr(self, k) is None:
                setattr(self, k, _zeros(self.cfg))
        if self.pq_iou is None:
            self.pq_iou = _zeros(self.cfg, np.float64)

    def add(self, rays: SampleRays, n_origins: int, token: str = "") -> None:
        """Add one sample's kept rays (RayPQ too when both instance arrays are present)."""
        self.add_counts(sample_counts(self.cfg, rays), n_origins, token)

    def add_counts(self, c: SampleCounts, n_origins: int, token: str = "") -> None:
        """Add one sample's counts (:func:`sample_counts`)."""
        self.gt_cnt += c.gt_cnt
        self.pred_cnt += c.pred_cnt
        self.tp += c.tp
        if c.pq is not None:
            tp, iou, fp, fn = c.pq
            self.pq_tp += tp
            self.pq_iou += iou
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
            raise ValueError("ray statistics of different configurations cannot be merged")
        both = set(self.sample_tokens) & set(other.sample_tokens) - {""}
        if both:
            raise ValueError(f"ray statistics overlap in {len(both)} samples, e.g. {sorted(both)[0]}")
        out = RayStats(self.cfg)
        for k in ("n_samples", "n_rays", "n_cast", "n_origins", "pq_samples", "gt_cnt", "pred_cnt", "tp",
                  "pq_tp", "pq_iou", "pq_fp", "pq_fn"):
            setattr(out, k, getattr(self, k) + getattr(other, k))
        out.sample_tokens = self.sample_tokens + other.sample_tokens
        return out


def relabel_gt_segments(cfg: RayConfig, gt_label: np.ndarray, gt_inst: np.ndarray) -> np.ndarray:
    """Per kept ray, its GT segment id within its class: a thing's instance id when that
    instance's rays all carry one class, else 0 (every other class: one segment per sample;
    a thing ray without a pure instance: the class's pseudo-segment)."""
    ids = np.asarray(gt_inst, np.int64)
    if not len(ids):
        return ids.copy()
    if ids.min() < 0:
        raise ValueError("GT instance ids must be >= 0 (0: none)")
    C = len(cfg.class_names)
    known = (gt_label >= 0) & (gt_label < C)
    K = int(ids.max()) + 1
    if known.all() and K * C < _DENSE:
        n_classes = (np.bincount(ids * C + gt_label, minlength=K * C).reshape(K, C) > 0).sum(axis=1)
    else:
        n_classes = np.bincount(np.unique(ids * _CODE + gt_label) // _CODE)  # distinct classes per id
    thing = np.zeros(len(ids), bool)
    thing[known] = cfg.things[gt_label[known]]  # (a label outside the classes is no thing)
    return np.where(thing & (ids > 0) & (n_classes[ids] == 1), ids, 0)


def _segments(codes: np.ndarray):
    """np.unique(codes, return_inverse=True, return_counts=True) for non-negative codes, by a
    bincount when they are small (they are: per-sample ids), else by sorting."""
    if not len(codes) or codes.max() >= _DENSE:
        u, inv, cnt = np.unique(codes, return_inverse=True, return_counts=True)
        return u, inv.reshape(-1), cnt
    counts = np.bincount(codes)
    present = np.flatnonzero(counts)
    lut = np.zeros(len(counts), np.int64)
    lut[present] = np.arange(len(present))
    return present, lut[codes], counts[present]


def pq_counts(cfg: RayConfig, gt_label, gt_inst, pred_label, pred_inst, l1):
    """One sample's (TP, sum of TP IoUs, FP, FN) per (threshold, class), classes 0..free-1.

    Segments are (class, id) pairs with their ray counts; intersections count the rays of a
    GT and a predicted segment of the same class within the distance threshold."""
    C = len(cfg.class_names)
    tp, iou_sum, fp, fn = _zeros(cfg), _zeros(cfg, np.float64), _zeros(cfg), _zeros(cfg)
    free = cfg.free
    gt_label, pred_label = np.asarray(gt_label, np.int64), np.asarray(pred_label, np.int64)
    g_seg = relabel_gt_segments(cfg, gt_label, gt_inst)
    p_id = np.asarray(pred_inst, np.int64) + 1  # the released code shifts ids by one; <= 0: no segment
    g_ok = (gt_label >= 0) & (gt_label < free)
    p_ok = (pred_label >= 0) & (pred_label < free) & (p_id > 0)
    kg = int(g_seg.max()) + 1 if len(g_seg) else 1
    kp = int(p_id[p_ok].max()) + 1 if p_ok.any() else 1
    g_code, g_idx, g_area = _segments(gt_label[g_ok] * kg + g_seg[g_ok])
    p_code, p_idx, p_area = _segments(pred_label[p_ok] * kp + p_id[p_ok])
    g_cls, p_cls = g_code // kg, p_code // kp
    g_of_ray = np.full(len(gt_label), -1, np.int64)
    g_of_ray[g_ok] = g_idx
    p_of_ray = np.full(len(pred_label), -1, np.int64)
    p_of_ray[p_ok] = p_idx
    both = (g_of_ray >= 0) & (p_of_ray >= 0) & (gt_label == pred_label)
    big_g, big_p = g_area >= MIN_SEGMENT_RAYS, p_area >= MIN_SEGMENT_RAYS
    n_p = max(len(p_code), 1)
    for j, thr in enumerate(cfg.thresholds):
        m = both & (l1 < thr)
        pair, _, inter = _segments(g_of_ray[m] * n_p + p_of_ray[m])
        gi, pi = pair // n_p, pair % n_p
        iou = inter / (g_area[gi] + p_area[pi] - inter)
        hit = iou > 0.5
        tp[j] = np.bincount(g_cls[gi[hit]], minlength=C)[:C]
        iou_sum[j] = np.bincount(g_cls[gi[hit]], weights=iou[hit], minlength=C)[:C]
        g_matched = np.zeros(len(g_code), bool)
        g_matched[gi[hit]] = True
        p_matched = np.zeros(len(p_code), bool)
        p_matched[pi[hit]] = True
        fn[j] = np.bincount(g_cls[big_g & ~g_matched], minlength=C)[:C]
        fp[j] = np.bincount(p_cls[big_p & ~p_matched], minlength=C)[:C]
    return tp, iou_sum, fp, fn


# ----------------------------------------------------------------------------- numbers


def _nanmean(a) -> float:
    a = np.asarray(a, np.float64)
    a = a[~np.isnan(a)]
    return float(a.mean()) if a.size else float("nan")


def compute(stats: RayStats) -> dict:
    """RayIoU (and RayPQ when instance grids were given) as a summary dict (raw fractions, NaN
    where undefined)."""
    cfg = stats.cfg
    names = cfg.class_names[: cfg.free]
    F = cfg.free
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = (stats.tp / (stats.gt_cnt + stats.pred_cnt - stats.tp))[:, :F]
    thr_keys = [f"{t:g}" for t in cfg.thresholds]
    out = {
        "n_samples": stats.n_samples, "n_origins": stats.n_origins, "n_rays_cast": stats.n_cast,
        "n_rays_kept": stats.n_rays, "thresholds_m": list(cfg.thresholds),
        "RayIoU": _nanmean(iou),
        **{f"RayIoU@{k}": _nanmean(iou[j]) for j, k in enumerate(thr_keys)},
        "RayIoU_per_class": {c: {k: float(iou[j, i]) for j, k in enumerate(thr_keys)}
                             for i, c in enumerate(names)},
        "ray_counts": {c: {"gt": int(stats.gt_cnt[i]), "pred": int(stats.pred_cnt[i]),
                           "tp": {k: int(stats.tp[j, i]) for j, k in enumerate(thr_keys)}}
                       for i, c in enumerate(names)},
    }
    if stats.pq_samples:
        if stats.pq_samples != stats.n_samples:
            raise ValueError(f"RayPQ needs instance grids for every sample: {stats.pq_samples} of "
                             f"{stats.n_samples} have them")
        tp, fp, fn = (a[:, :F].astype(np.float64) for a in (stats.pq_tp, stats.pq_fp, stats.pq_fn))
        sq = stats.pq_iou[:, :F] / np.maximum(tp, PQ_EPS)
        rq = tp / np.maximum(tp + 0.5 * fp + 0.5 * fn, PQ_EPS)
        pq = sq * rq
        empty = (tp + fp + fn) == 0
        pq[empty], sq[empty], rq[empty] = np.nan, np.nan, np.nan
        out.update({
            "RayPQ": _nanmean(pq),
            **{f"RayPQ@{k}": _nanmean(pq[j]) for j, k in enumerate(thr_keys)},
            "RayPQ_per_class": {c: {k: {"PQ": float(pq[j, i]), "SQ": float(sq[j, i]), "RQ": float(rq[j, i]),
                                        "TP": int(tp[j, i]), "FP": int(fp[j, i]), "FN": int(fn[j, i])}
                                    for j, k in enumerate(thr_keys)} for i, c in enumerate(names)},
        })
    return out
