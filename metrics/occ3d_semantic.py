"""Occ3D semantic occupancy metrics (docs/occ3d_metrics.md): mIoU, geometry IoU and the F-score.

Exactly the challenge kit's ``Metric_mIoU`` and ``Metric_FScore``, as sufficient statistics:

- mIoU: the (GT, prediction) confusion matrix of the scored voxels (the mask, GT label not the
  ignore label), summed over the split; IoU_c = TP / (TP + FP + FN) per class; the mean is over
  the 17 non-free classes (``free`` is in the matrix, so a class predicted on free GT is a false
  positive, but free is not averaged); a class absent from GT and prediction everywhere has no
  IoU (NaN), is left out of the mean and listed.
- geometry IoU, precision, recall: occupied = not free, from the same matrix.
- F-score: per sample, the voxel centres of the scored non-free, non-ignore GT voxels and of the
  predicted ones; accuracy = fraction of predicted points with a GT point closer than the
  threshold, completeness = the converse; F = 2 / (1 / (acc + eps) + 1 / (cmpl + eps)); the
  mean over all samples. A sample without predicted points counts 0.

A predicted ignore label (255) means "nothing predicted here": scored as free in the matrix,
no point in the F-score. Every number is also given per BEV distance ring (voxel centres).
:class:`SemanticStats` holds the statistics: ``update`` adds a sample, ``merge`` two shards,
``compute`` gives every number as plain JSON data (NaN where undefined).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cache

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from guide_bench.core.errors import UserError
from guide_bench.core.protocol import MASK_MODES, Protocol
from metrics.bins import assign_bins, bev_distance, bin_ranges
from metrics.means import nanmean

DISTANCE_AT = ("centre", "lower_corner")  # where a voxel's BEV distance is measured (see SemanticConfig)


@dataclass(frozen=True)
class SemanticConfig:
    """What the Occ3D semantic metrics need to know; :func:`semantic_config` builds it from a protocol.

    ``min_distance_m`` / ``max_distance_m``: score only voxels whose BEV distance d from the ego
    has min <= d <= max (FB-OCC's ``--min_d`` / ``--max_d``; None: no bound). ``distance_at``:
    ``centre`` measures d at the voxel centre; ``lower_corner`` at the voxel's lower x, y corner
    ``lo + i * voxel``, which is where FB-OCC measures it (to reproduce its filtered numbers).
    """

    class_names: tuple[str, ...]  # Occ3D classes, free last
    ignore: int = 255
    mask: str = "camera"  # the mask mode the caller combined (reported with the numbers)
    shape: tuple[int, int, int] = (200, 200, 16)
    range_min: tuple[float, float, float] = (-40.0, -40.0, -1.0)
    voxel_size: float = 0.4
    fscore_threshold_acc: float = 0.6
    fscore_threshold_complete: float = 0.6
    fscore_eps: float = 1e-8
    distance_bins_m: tuple[float, ...] = (0.0, 20.0, 30.0, 40.0)
    min_distance_m: float | None = None
    max_distance_m: float | None = None
    distance_at: str = "centre"
    panoptic_things: tuple[str, ...] = ()
    panoptic_min_segment: int = 20
    panoptic_iou_above: float = 0.5
    panoptic_eps: float = 1e-5

    def __post_init__(self):
        if self.mask not in MASK_MODES:
            raise UserError(f"mask {self.mask!r}: expected one of {list(MASK_MODES)}")
        if self.distance_at not in DISTANCE_AT:
            raise UserError(f"distance_at {self.distance_at!r}: expected one of {list(DISTANCE_AT)}")
        if not 0 <= self.free < self.ignore <= 255:
            raise UserError(f"ignore label {self.ignore} must be above the free id {self.free} and <= 255")
        lo, hi = self.min_distance_m, self.max_distance_m
        if lo is not None and hi is not None and hi < lo:
            raise UserError(f"distance filter: max {hi} m is below min {lo} m")
        bad = sorted(set(self.panoptic_things) - set(self.class_names))
        if bad:
            raise UserError(f"panoptic thing classes {bad} are not Occ3D classes")

    @property
    def n_classes(self) -> int:
        return len(self.class_names)

    @property
    def free(self) -> int:
        return len(self.class_names) - 1

    @property
    def divisor_classes(self) -> tuple[str, ...]:
        """The classes the mIoU averages: all but free."""
        return self.class_names[: self.free]

    @property
    def n_bins(self) -> int:
        return len(self.distance_bins_m)

    def bin_ranges(self) -> list[tuple[float, float | None]]:
        return bin_ranges(self.distance_bins_m)


def semantic_config(protocol: Protocol, mask: str | None = None, min_distance_m: float | None = None,
                    max_distance_m: float | None = None, distance_at: str = "centre") -> SemanticConfig:
    """The Occ3D semantic metrics' configuration of a protocol (``mask``: default the protocol's)."""
    g, s = protocol.grid, protocol.semantic
    return SemanticConfig(
        class_names=tuple(protocol.occ3d_classes), ignore=s.ignore_label, mask=mask or s.default_mask,
        shape=tuple(g.shape), range_min=tuple(g.range_min), voxel_size=float(g.voxel_size),
        fscore_threshold_acc=s.fscore_threshold_acc_m,
        fscore_threshold_complete=s.fscore_threshold_complete_m,
        fscore_eps=s.fscore_eps, distance_bins_m=tuple(s.distance_bins_m), min_distance_m=min_distance_m,
        max_distance_m=max_distance_m, distance_at=distance_at,
        panoptic_things=tuple(s.panoptic_thing_classes), panoptic_min_segment=s.panoptic_min_segment_voxels,
        panoptic_iou_above=s.panoptic_iou_above, panoptic_eps=s.panoptic_eps)


def combine_masks(mask_camera: np.ndarray, mask_lidar: np.ndarray, mode: str) -> np.ndarray:
    """The scored voxels of a sample: ``camera``, ``lidar``, ``both`` (camera and lidar) or ``none``
    (every voxel). The released code offers camera or lidar (camera first when both are set)."""
    cam, lid = np.asarray(mask_camera), np.asarray(mask_lidar)
    if cam.shape != lid.shape:
        raise UserError(f"mask_camera {cam.shape} and mask_lidar {lid.shape} differ in shape")
    if mode == "camera":
        return cam.astype(bool)
    if mode == "lidar":
        return lid.astype(bool)
    if mode == "both":
        return cam.astype(bool) & lid.astype(bool)
    if mode == "none":
        return np.ones(cam.shape, bool)
    raise UserError(f"mask {mode!r}: expected one of {list(MASK_MODES)}")


# ----------------------------------------------------------------------------- per-voxel geometry


@cache
def voxel_geometry(cfg: SemanticConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per flat voxel: kept by the distance filter (bool), and its distance bin (-1: none)."""
    Z = cfg.shape[2]
    d = bev_distance(cfg.shape, cfg.range_min, cfg.voxel_size, cfg.distance_at == "centre")
    keep = np.ones_like(d, bool)
    if cfg.min_distance_m is not None:
        keep &= d >= cfg.min_distance_m
    if cfg.max_distance_m is not None:
        keep &= d <= cfg.max_distance_m
    b = assign_bins(d, cfg.distance_bins_m)  # [e_i, e_i+1) -> i; below e0 -> -1
    keep3 = np.repeat(keep.reshape(-1), Z)
    bin3 = np.repeat(b.reshape(-1), Z).astype(np.int64)
    keep3.flags.writeable = bin3.flags.writeable = False
    return keep3, bin3


def voxel_centres(cfg: SemanticConfig, flat_index: np.ndarray) -> np.ndarray:
    """(N, 3) metres of flat voxel indices, computed as the released F-score does
    (``i * voxel + voxel / 2 + lo`` per axis, float64): the released coordinates bit for bit."""
    ijk = np.unravel_index(np.asarray(flat_index, np.int64), cfg.shape)
    v = cfg.voxel_size
    return np.stack([ijk[a] * v + v / 2 + cfg.range_min[a] for a in range(3)], axis=1)


def check_labels(a: np.ndarray, cfg: SemanticConfig, what: str) -> np.ndarray:
    """A label grid of the config's shape with labels in 0..free or the ignore label, as uint8."""
    a = np.asarray(a)
    if tuple(a.shape) != tuple(cfg.shape):
        raise UserError(f"{what}: shape {a.shape}, expected {tuple(cfg.shape)}")
    if a.dtype.kind not in "ui":
        raise UserError(f"{what}: dtype {a.dtype}, expected integer labels")
    if a.size and (a.max() > cfg.free or a.min() < 0):
        bad = (a < 0) | ((a > cfg.free) & (a != cfg.ignore))
        if bad.any():
            raise UserError(f"{what}: label {int(a[bad].flat[0])} is not in 0..{cfg.free} or {cfg.ignore}")
    return a.astype(np.uint8, copy=False)


def check_mask(mask: np.ndarray, cfg: SemanticConfig, what: str = "mask") -> np.ndarray:
    m = np.asarray(mask)
    if tuple(m.shape) != tuple(cfg.shape):
        raise UserError(f"{what}: shape {m.shape}, expected {tuple(cfg.shape)}")
    if m.dtype != bool:
        raise UserError(f"{what}: dtype {m.dtype}, expected bool (combine_masks gives it)")
    return m


# ----------------------------------------------------------------------------- statistics


@dataclass
class SemanticStats:
    """Sums over samples of the Occ3D semantic metrics, and the per-sample F-score.

    ``confusion[g, p]``: scored voxels with GT class g predicted p, over the split, (C, C) int64,
    C = 18 (free last). ``confusion_bins[b]``: the same for the voxels of distance bin b,
    (B, C, C). Per sample (in the order added): ``tokens``, ``fscore``, ``accuracy``,
    ``completeness`` and its class counts ``sample_tp`` / ``sample_gt`` / ``sample_pred``
    (diagonal, row and column sums of its own matrix), for per-sample tables.
    """

    cfg: SemanticConfig
    confusion: np.ndarray | None = None
    confusion_bins: np.ndarray | None = None
    tokens: list = field(default_factory=list)
    fscore: list = field(default_factory=list)
    accuracy: list = field(default_factory=list)
    completeness: list = field(default_factory=list)
    sample_tp: list = field(default_factory=list)
    sample_gt: list = field(default_factory=list)
    sample_pred: list = field(default_factory=list)

    def __post_init__(self):
        C, B = self.cfg.n_classes, self.cfg.n_bins
        if self.confusion is None:
            self.confusion = np.zeros((C, C), np.int64)
        if self.confusion_bins is None:
            self.confusion_bins = np.zeros((B, C, C), np.int64)

    @property
    def n_samples(self) -> int:
        return len(self.tokens)

    def update(self, gt_sem: np.ndarray, pred_sem: np.ndarray, mask: np.ndarray, token: str = "") -> None:
        """Add one sample: GT and predicted label grids (shape of the config, labels 0..free or
        the ignore label) and the bool grid of scored voxels (:func:`combine_masks`)."""
        cfg = self.cfg
        where = f"sample {token}" if token else "sample"
        g = check_labels(gt_sem, cfg, f"{where}: GT semantics").reshape(-1)
        p = check_labels(pred_sem, cfg, f"{where}: predicted semantics").reshape(-1)
        keep, vbin = voxel_geometry(cfg)
        m = check_mask(mask, cfg, f"{where}: mask").reshape(-1) & keep
        cm_bins = _confusion_by_bin(g, p, m, vbin, cfg)
        cm = cm_bins.sum(axis=0)
        self.confusion += cm
        self.confusion_bins += cm_bins[1:]
        f, acc, cmpl = sample_fscore(g, p, m, cfg)
        self.tokens.append(token)
        self.fscore.append(f)
        self.accuracy.append(acc)
        self.completeness.append(cmpl)
        self.sample_tp.append(np.diag(cm).copy())
        self.sample_gt.append(cm.sum(axis=1))
        self.sample_pred.append(cm.sum(axis=0))

    def merge(self, other: SemanticStats) -> SemanticStats:
        """The statistics of both shards (each sample in one only); samples keep self's then
        other's order."""
        if other.cfg != self.cfg:
            raise UserError("semantic statistics of different configurations cannot be merged")
        both = (set(self.tokens) & set(other.tokens)) - {""}
        if both:
            raise UserError(f"semantic statistics overlap in {len(both)} samples, e.g. {sorted(both)[0]}")
        return SemanticStats(
            self.cfg, self.confusion + other.confusion, self.confusion_bins + other.confusion_bins,
            *(getattr(self, k) + getattr(other, k) for k in _PER_SAMPLE))

    def compute(self) -> dict:
        """Every number as plain data (fractions; NaN where undefined), with the protocol's choices."""
        cfg = self.cfg
        out = {"protocol": _choices(cfg), "n_samples": self.n_samples, **iou_numbers(self.confusion, cfg)}
        out["fscore"] = {"F": _mean(self.fscore), "accuracy": _mean(self.accuracy),
                         "completeness": _mean(self.completeness)}
        out["per_distance_bin"] = [{"range_m": [lo, hi], **iou_numbers(cm, cfg)}
                                   for (lo, hi), cm in zip(cfg.bin_ranges(), self.confusion_bins)]
        out["per_sample"] = self.per_sample()
        return out

    def per_sample(self) -> dict:
        """Per sample (in the order added): token, F-score, accuracy, completeness, and its own
        geometry IoU and mean of its class IoUs (a per-sample ratio, for finding bad samples; the
        split's mIoU is the ratio of sums)."""
        cfg, F = self.cfg, self.cfg.free
        tp, gt, pr = (np.array(a, np.int64).reshape(-1, cfg.n_classes)
                      for a in (self.sample_tp, self.sample_gt, self.sample_pred))
        with np.errstate(divide="ignore", invalid="ignore"):
            iou = tp / (gt + pr - tp)
        miou = [nanmean(r[:F]) for r in iou]
        # occupied = not free: TP = voxels neither GT- nor predicted-free
        n = gt.sum(axis=1)
        occ_tp = n - gt[:, F] - pr[:, F] + tp[:, F]
        occ_union = n - tp[:, F]
        with np.errstate(divide="ignore", invalid="ignore"):
            geo = np.where(occ_union > 0, occ_tp / np.maximum(occ_union, 1), np.nan)
        return {"token": list(self.tokens), "F": [float(v) for v in self.fscore],
                "accuracy": [float(v) for v in self.accuracy],
                "completeness": [float(v) for v in self.completeness],
                "mIoU_sample": miou, "geometry_IoU": [float(v) for v in geo],
                "n_voxels": [int(v) for v in n]}


_PER_SAMPLE = ("tokens", "fscore", "accuracy", "completeness", "sample_tp", "sample_gt", "sample_pred")


def _confusion_by_bin(g, p, m, vbin, cfg: SemanticConfig) -> np.ndarray:
    """(B + 1, C, C): row 0 the scored voxels in no distance bin, row b + 1 those of bin b."""
    C = cfg.n_classes
    m = m & (g != cfg.ignore)
    gi = g[m].astype(np.int64)
    pi = p[m].astype(np.int64)
    pi[pi == cfg.ignore] = cfg.free  # a predicted "nothing here" is scored as free
    code = ((vbin[m] + 1) * C + gi) * C + pi
    return np.bincount(code, minlength=(cfg.n_bins + 1) * C * C).reshape(cfg.n_bins + 1, C, C)


def sample_fscore(g, p, m, cfg: SemanticConfig, use_lattice: bool = True) -> tuple[float, float, float]:
    """(F, accuracy, completeness) of one sample: flat GT and predicted labels, flat bool mask.

    The points are voxel centres, so "a point of the other set closer than t" is "an occupied
    voxel of the other set at one of the lattice offsets shorter than t": checked on the grid
    (``use_lattice``) unless t is, within rounding, the length of a lattice offset (e.g. 0.4 m,
    one voxel), where the released result hangs on the last bit of its float distances and a
    KD-tree on the same float centres reproduces it.
    """
    void = (cfg.free, cfg.ignore)
    pred_occ = m & (p != void[0]) & (p != void[1])
    pred_idx = np.flatnonzero(pred_occ)
    if pred_idx.size == 0:
        return 0.0, 0.0, 0.0  # the released rule
    gt_occ = m & (g != void[0]) & (g != void[1])
    gt_idx = np.flatnonzero(gt_occ)
    if gt_idx.size == 0:
        return 0.0, 0.0, 0.0  # the released code raises here (a KD-tree of no points); no point is accurate
    t_acc, t_cmpl = cfg.fscore_threshold_acc, cfg.fscore_threshold_complete
    off_acc, off_cmpl = lattice_offsets(cfg.voxel_size, t_acc), lattice_offsets(cfg.voxel_size, t_cmpl)
    if use_lattice and off_acc is not None and off_cmpl is not None:
        shape = np.asarray(cfg.shape, np.int64)
        accuracy = _n_near(pred_idx, gt_occ, off_acc, shape) / pred_idx.size
        completeness = _n_near(gt_idx, pred_occ, off_cmpl, shape) / gt_idx.size
    else:
        pred_pts, gt_pts = voxel_centres(cfg, pred_idx), voxel_centres(cfg, gt_idx)
        completeness = float(np.mean(cKDTree(pred_pts).query(gt_pts, k=1)[0] < t_cmpl))
        accuracy = float(np.mean(cKDTree(gt_pts).query(pred_pts, k=1)[0] < t_acc))
    eps = cfg.fscore_eps
    return 2.0 / (1.0 / (accuracy + eps) + 1.0 / (completeness + eps)), accuracy, completeness


@cache
def lattice_offsets(voxel: float, t: float) -> np.ndarray | None:
    """(K, 3) integer offsets d with voxel * |d| < t, shortest first; None when some |d| is within
    1e-9 m of t (the float comparison of the released code decides those)."""
    r = int(np.ceil(t / voxel)) + 1
    d = np.stack(np.meshgrid(*[np.arange(-r, r + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    length = voxel * np.sqrt((d * d).sum(axis=1))
    if (np.abs(length - t) <= 1e-9).any():
        return None
    keep = d[length < t]
    out = keep[np.argsort((keep * keep).sum(axis=1), kind="stable")].astype(np.int64)
    out.flags.writeable = False
    return out


@njit(cache=True, nogil=True)
def _n_near(idx, occ, offsets, shape):
    """How many of the flat voxels ``idx`` have an ``occ`` voxel at one of ``offsets``."""
    X, Y, Z = shape[0], shape[1], shape[2]
    n = 0
    for v in idx:
        i, j, k = v // (Y * Z), (v // Z) % Y, v % Z
        for o in range(offsets.shape[0]):
            a, b, c = i + offsets[o, 0], j + offsets[o, 1], k + offsets[o, 2]
            if 0 <= a < X and 0 <= b < Y and 0 <= c < Z and occ[(a * Y + b) * Z + c]:
                n += 1
                break
    return n


# ----------------------------------------------------------------------------- numbers


def _mean(values) -> float:
    """Mean over samples, exactly independent of the order shards were merged in."""
    return math.fsum(values) / len(values) if len(values) else float("nan")


def iou_numbers(cm: np.ndarray, cfg: SemanticConfig) -> dict:
    """mIoU, per-class IoU and geometry numbers of one (C, C) confusion matrix (the split's or a
    distance bin's): one function for both, so they are defined once."""
    cm = np.asarray(cm, np.int64)
    F, names = cfg.free, cfg.class_names
    tp = np.diag(cm)
    union = cm.sum(axis=1) + cm.sum(axis=0) - tp
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)
    occ_tp = int(cm[:F, :F].sum())
    occ_fp = int(cm[F, :F].sum())  # GT free, predicted occupied
    occ_fn = int(cm[:F, F].sum())  # GT occupied, predicted free
    return {
        "n_voxels": int(cm.sum()),
        "mIoU": nanmean(iou[:F]),
        "IoU_per_class": {names[c]: float(iou[c]) for c in range(F)},
        "IoU_free": float(iou[F]),
        "nan_classes": [names[c] for c in range(F) if np.isnan(iou[c])],
        "geometry": {"IoU": _ratio(occ_tp, occ_tp + occ_fp + occ_fn),
                     "precision": _ratio(occ_tp, occ_tp + occ_fp), "recall": _ratio(occ_tp, occ_tp + occ_fn),
                     "tp": occ_tp, "fp": occ_fp, "fn": occ_fn},
        "confusion": cm.tolist(),
    }


def _ratio(a: int, b: int) -> float:
    return a / b if b else float("nan")


def _choices(cfg: SemanticConfig) -> dict:
    """The protocol's choices, written and printed with the numbers."""
    return {
        "classes": list(cfg.class_names), "free_id": cfg.free, "ignore_id": cfg.ignore, "mask": cfg.mask,
        "miou_divisor": len(cfg.divisor_classes),
        "miou": "ratio of sums over the split, mean over the non-free classes",
        "predicted_ignore": "scored as free",
        "fscore_thresholds_m": {"accuracy": cfg.fscore_threshold_acc,
                                "completeness": cfg.fscore_threshold_complete},
        "fscore_eps": cfg.fscore_eps, "distance_bins_m": list(cfg.distance_bins_m),
        "distance_filter_m": [cfg.min_distance_m, cfg.max_distance_m], "distance_at": cfg.distance_at,
    }


class SemanticAccumulator:
    """The Occ3D semantic metrics of the samples it is given (metrics/sample.py): the GT from the
    sample's ``occ3d_gt`` grid (an Occ3D labels record: semantics, mask_camera, mask_lidar), the
    prediction from ``pred_grids`` (semantics, instances or None); the mask is the config's."""

    name = "semantic"

    def __init__(self, cfg: SemanticConfig):
        self.cfg, self.stats = cfg, SemanticStats(cfg)

    def update(self, sample) -> None:
        gt = sample.grid("occ3d_gt")
        sem, _ = sample.grid("pred_grids")
        mask = combine_masks(gt.mask_camera, gt.mask_lidar, self.cfg.mask)
        self.stats.update(gt.semantics, sem, mask, sample.token)

    def merge(self, other: SemanticAccumulator) -> SemanticAccumulator:
        out = SemanticAccumulator(self.cfg)
        out.stats = self.stats.merge(other.stats)
        return out

    def result(self) -> SemanticStats:
        return self.stats


def semantic_blocks(stats: SemanticStats) -> tuple[dict, dict]:
    """(the ``semantic`` block of metrics_summary.json, its detail for metrics_details.json: the
    confusion matrices and the per-sample table)."""
    numbers = stats.compute()
    per_sample = numbers.pop("per_sample")
    numbers.pop("confusion")  # the matrices go to the details file
    for b in numbers["per_distance_bin"]:
        b.pop("confusion")
    detail = {"classes": list(stats.cfg.class_names), "axes": "confusion[gt, pred]",
              "confusion": stats.confusion.tolist(),
              "confusion_per_distance_bin": [{"range_m": list(r), "confusion": cm.tolist()}
                                             for r, cm in zip(stats.cfg.bin_ranges(), stats.confusion_bins)],
              "per_sample": per_sample}
    return numbers, detail
