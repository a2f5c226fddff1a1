"""Typed records and metric containers for instance occupancy scoring."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from guide_bench.core.errors import UserError
from metrics.schema import crowding_map_name, thr_key


@dataclass(eq=False)
class OccupancyStats:
    """Sufficient statistics of a set of samples; shards merge by concatenation.

    Samples are identified by their position in the GT store (``sample_index``), predictions by
    (sample index, instance index), which is all the tie order needs, so merged shards sort
    exactly like a single run. Axes: S samples, P predictions, C detection classes,
    T IoU thresholds, K mIoU classes.

    ``sample_weight`` (S,) int64, None for all ones, counts each sample that many times: a scene
    bootstrap replicate is the same statistics re-weighted (:meth:`reweighted`), and a crowding
    level is the statistics weighted by the level's 0/1 mask, so one ``compute`` serves all.
    """

    class_names: tuple[str, ...]
    thresholds: tuple[float, ...]
    miou_classes: tuple[str, ...]
    sample_index: np.ndarray  # (S,) int64, store positions
    sample_scene: np.ndarray  # (S,) str, scene name (bootstrap unit)
    n_gt: np.ndarray  # (S, C) int64, evaluation GT instances per class
    pred_sample: np.ndarray  # (P,) int64, store position of the prediction's sample
    pred_inst: np.ndarray  # (P,) int64, instance index within its sample
    pred_label: np.ndarray  # (P,) int64
    pred_score: np.ndarray  # (P,) float64
    pred_tp: np.ndarray  # (P, T) bool
    pred_iou: np.ndarray  # (P, T) float64, best IoU found (the matched IoU when tp)
    miou_tp: np.ndarray  # (S, K) int64
    miou_pred: np.ndarray  # (S, K) int64, voxels predicted as class k
    miou_gt: np.ndarray  # (S, K) int64, voxels of GT class k
    sample_weight: np.ndarray | None = None  # (S,) int64; None: every sample once
    # derived data that does not depend on the weights (pooled orders, levels), shared by
    # re-weightings only (init=False: dataclasses.replace of other fields starts a new one)
    cache: dict = field(default_factory=dict, init=False, repr=False)

    @property
    def n_samples(self) -> int:
        return len(self.sample_index)

    def reweighted(self, weight: np.ndarray) -> OccupancyStats:
        """The same statistics with sample row s counted ``weight[s]`` times (shares the arrays)."""
        w = np.asarray(weight)
        if w.shape != (self.n_samples,) or w.dtype.kind not in "iu" or (len(w) and w.min() < 0):
            raise UserError(f"sample weights must be {self.n_samples} non-negative integers")
        out = dataclasses.replace(self, sample_weight=w.astype(np.int64))
        out.cache = self.cache
        return out

    def merge(self, *others: OccupancyStats) -> OccupancyStats:
        """Statistics of the union of disjoint sample sets."""
        parts = (self, *others)
        for o in others:
            if (o.class_names, o.thresholds, o.miou_classes) != (
                self.class_names, self.thresholds, self.miou_classes
            ):
                raise UserError("cannot merge occupancy statistics of different protocols")
        if any(p.sample_weight is not None for p in parts):
            raise UserError("cannot merge re-weighted occupancy statistics")
        idx = np.concatenate([p.sample_index for p in parts])
        if len(np.unique(idx)) != len(idx):
            raise UserError("cannot merge occupancy statistics: shards share samples")
        cat = {name: np.concatenate([getattr(p, name) for p in parts]) for name in _ARRAY_FIELDS}
        return OccupancyStats(self.class_names, self.thresholds, self.miou_classes, **cat)


_ARRAY_FIELDS = (
    "sample_index", "sample_scene", "n_gt", "pred_sample", "pred_inst", "pred_label", "pred_score",
    "pred_tp", "pred_iou", "miou_tp", "miou_pred", "miou_gt",
)


@dataclass(frozen=True)
class ClassThresholdResult:
    """AP of one class at one IoU threshold, with what a plot or a reviewer needs."""

    npos: int
    n_pred: int
    tp: int
    fp: int
    ap: float  # NaN when npos == 0
    precision: np.ndarray  # interpolated precision at the recall points
    recall: np.ndarray  # the recall points
    matched_iou: np.ndarray  # IoUs of the true positives

    def to_dict(self) -> dict:
        ious = self.matched_iou
        return {
            "npos": self.npos, "n_pred": self.n_pred, "tp": self.tp, "fp": self.fp, "AP": _num(self.ap),
            "recall": [_num(x) for x in self.recall], "precision": [_num(x) for x in self.precision],
            "matched_iou": {
                "n": int(len(ious)),
                "mean": _num(ious.mean()) if len(ious) else None,
                "quantiles": {f"{q:g}": _num(np.quantile(ious, q)) for q in (0.1, 0.25, 0.5, 0.75, 0.9)}
                if len(ious) else None,
            },
        }


@dataclass
class OccupancyResult:
    """Every occupancy number of one evaluation (fractions, NaN for undefined)."""

    protocol_name: str
    n_samples: int
    class_names: tuple[str, ...]
    thresholds: tuple[float, ...]
    per_class: dict[str, dict[float, ClassThresholdResult]]
    mAP: dict[str, dict[float, float]]  # class set -> threshold -> mean AP
    mAP_occ: dict[str, float]  # class set -> mean over thresholds
    classes_without_gt: list[str]
    miou_per_class: dict[str, float]
    miou_counts: dict[str, dict[str, int]]  # class -> tp, fp, fn
    miou: dict[str, float]  # "mIoU_10", "general"
    crowding: dict[str, dict]  # level -> n_samples, mAP_<thr>, per-class AP
    crowding_threshold: float = 0.1
    sample_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # store positions
    sample_n_gt: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # GT instances
    sample_level: np.ndarray = field(default_factory=lambda: np.zeros(0, "<U6"))  # crowding level

    def summary(self) -> dict:
        """The ``occupancy`` block of metrics_summary.json (NaN -> None)."""
        t = thr_key
        return {
            "mAP_occ": {k: _num(v) for k, v in self.mAP_occ.items()},
            "mAP": {k: {t(th): _num(v) for th, v in d.items()} for k, d in self.mAP.items()},
            "AP": {c: {t(th): _num(r.ap) for th, r in d.items()} for c, d in self.per_class.items()},
            "classes_without_gt": list(self.classes_without_gt),
            "miou": {**{k: _num(v) for k, v in self.miou.items()},
                     "per_class": {c: _num(v) for c, v in self.miou_per_class.items()}},
            "crowding": {
                lvl: {"n_samples": d["n_samples"], crowding_map_name(self.crowding_threshold): _num(d["mAP"])}
                for lvl, d in self.crowding.items()
            },
        }

    def details(self, sample_tokens=None) -> dict:
        """Per class, threshold and level detail (metrics_details.json's occupancy part).

        ``sample_tokens`` (the store's, by position) names the samples of the per-sample levels.
        """
        t = thr_key
        names = [str(sample_tokens[i]) if sample_tokens is not None else int(i) for i in self.sample_index]
        return {
            "samples": {"id": names, "n_gt": self.sample_n_gt.tolist(),
                        "crowding_level": self.sample_level.tolist()},
            "per_class": {c: {t(th): r.to_dict() for th, r in d.items()} for c, d in self.per_class.items()},
            "crowding": {
                lvl: {"n_samples": d["n_samples"], "iou_threshold": self.crowding_threshold,
                      "mAP": _num(d["mAP"]), "AP": {c: _num(v) for c, v in d["AP"].items()},
                      "npos": d["npos"]}
                for lvl, d in self.crowding.items()
            },
            "miou": {c: {**self.miou_counts[c], "IoU": _num(self.miou_per_class[c])}
                     for c in self.miou_per_class},
        }


def _num(x) -> float | None:
    """A JSON number; NaN (undefined, e.g. a class without GT) becomes None (JSON null)."""
    x = float(x)
    return None if np.isnan(x) else x
