"""Instance occupancy mAP (mAP_occ), foreground mIoU and crowding levels over a GT store.

``accumulate`` turns (GT store, predictions) into sufficient statistics per sample,
``OccupancyStats.merge`` combines shards, ``compute`` turns statistics into every number.
``evaluate_occupancy`` does all three.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.interrupt import Progress
from guide_bench.formats.predictions import SamplePrediction
from metrics import crowding as crowding_mod
from metrics.ap import average_precision
from metrics.data_classes import ClassThresholdResult, OccupancyResult, OccupancyStats
from metrics.matching import score_sample
from metrics.means import nanmean
from metrics.miou import iou_per_class
from metrics.sample import EvalSample
from metrics.schema import GENERAL_MIOU, miou_name

log = logging.getLogger(__name__)


def evaluate_occupancy(store, predictions, protocol, samples: Iterable[int] | None = None,
                       progress: bool = False) -> OccupancyResult:
    """Score ``predictions`` (``.get(token) -> SamplePrediction | None``, or a dict) against ``store``."""
    return compute(accumulate(store, predictions, protocol, samples, progress), protocol)


def checked_prediction(pred: SamplePrediction | None, token: str, n_classes: int,
                       n_voxels: int) -> SamplePrediction:
    """``pred`` (None: no predictions) checked enough that the kernels cannot index out of bounds."""
    if pred is None:
        return SamplePrediction.empty()
    n = len(pred.labels)
    if len(pred.scores) != n or len(pred.vox_offsets) != n + 1 or pred.vox_offsets[-1] != len(pred.vox_index):
        raise UserError(f"sample {token}: prediction arrays have inconsistent lengths")
    if n and (pred.labels.min() < 0 or pred.labels.max() >= n_classes):
        raise UserError(f"sample {token}: prediction label outside the {n_classes} detection classes")
    if len(pred.vox_index) and (pred.vox_index.min() < 0 or pred.vox_index.max() >= n_voxels):
        raise UserError(f"sample {token}: predicted voxel index outside the grid")
    return pred


class SampleScorer:
    """Protocol lookups and scratch buffers shared by every sample of one scoring pass."""

    def __init__(self, store, protocol):
        occ = protocol.occupancy_map  # (mask_predictions_with_camera: the loader admits true only)
        if tuple(store.grid_shape) != tuple(protocol.grid.shape):
            raise UserError(f"GT store grid {tuple(store.grid_shape)} is not the protocol grid "
                             f"{tuple(protocol.grid.shape)}")
        C = len(protocol.detection_classes)
        if len(store.inst_label) and (store.inst_label.min() < 0 or store.inst_label.max() >= C):
            raise UserError(f"GT store: instance labels outside the protocol's {C} detection classes")
        self.store = store
        self.classes = tuple(protocol.detection_classes)
        self.thresholds = np.asarray(occ.iou_thresholds, dtype=np.float64)
        self.later_first = occ.tie_order == "later_first"
        self.strict = occ.tp_iou_strictly_greater
        self.miou_classes = tuple(protocol.miou.classes)
        K = self.K = len(self.miou_classes)
        if K >= 127:
            raise UserError(f"protocol {protocol.name}: too many mIoU classes ({K})")
        # class index lookups: detection label -> mIoU class, Occ3D semantics -> mIoU class (K: none)
        self.label_to_k = np.array([self.miou_classes.index(c) if c in self.miou_classes else K
                                    for c in self.classes], np.int64)
        self.occ3d_to_k = np.full(256, K, np.int64)
        for k, c in enumerate(self.miou_classes):
            self.occ3d_to_k[protocol.occ3d_index(c)] = k
        self.V = int(np.prod(store.grid_shape))
        # small scratch grids stay in cache: the kernel touches them at random voxels
        max_gt = int(np.diff(store.inst_offsets).max()) if store.n_samples else 0
        owner = np.full(self.V, -1, np.int16 if max_gt < 2**15 else np.int64)
        self.buffers = (owner, np.full(self.V, -1, np.int8), np.full(self.V, -1, np.int8))

    def check(self, pred: SamplePrediction | None, token: str) -> SamplePrediction:
        return checked_prediction(pred, token, len(self.classes), self.V)

    def gt(self, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Labels, voxel offsets (from 0) and voxels of sample s's evaluation GT instances."""
        st, vo = self.store, self.store.vox_offsets
        a, b = int(st.inst_offsets[s]), int(st.inst_offsets[s + 1])
        return (np.ascontiguousarray(st.inst_label[a:b], dtype=np.int64),
                np.ascontiguousarray(vo[a : b + 1] - vo[a], dtype=np.int64),
                np.ascontiguousarray(st.vox_index[vo[a] : vo[b]], dtype=np.int64))

    def __call__(self, s: int, pred: SamplePrediction, miou_rows) -> tuple[np.ndarray, ...]:
        """(GT count per class, TP flags (P, T), best IoUs (P, T)); adds mIoU counts to ``miou_rows``."""
        g_label, g_off, g_vox = self.gt(s)
        fg_idx, fg_cls = self.store.foreground(s)
        tp, iou = score_sample(pred.labels, self.label_to_k[pred.labels], pred.scores, pred.vox_offsets,
                               pred.vox_index, g_label, g_off, g_vox, self.store.camera_bits[s],
                               np.ascontiguousarray(fg_idx, dtype=np.int64), self.occ3d_to_k[fg_cls], self.K,
                               self.thresholds, self.buffers, miou_rows, self.later_first,
                               self.strict)
        return np.bincount(g_label, minlength=len(self.classes)), tp, iou


def _sample_positions(store, samples) -> np.ndarray:
    """Store positions of ``samples``: ints as they are, strings looked up as sample tokens."""
    samples = list(samples)
    if samples and all(isinstance(s, str) for s in samples):
        pos = {str(t): i for i, t in enumerate(store.sample_token)}
        unknown = [s for s in samples if s not in pos]
        if unknown:
            raise UserError(f"samples: {len(unknown)} token(s) not in the GT store, e.g. {unknown[0]!r}")
        return np.array([pos[s] for s in samples], dtype=np.int64)
    if not all(isinstance(s, (int, np.integer)) for s in samples):
        raise UserError("samples must be store positions (ints) or sample tokens (strings), not a mix")
    return np.asarray(samples, dtype=np.int64)


class OccupancyAccumulator:
    """mAP_occ / mIoU / crowding statistics of the samples it is given (metrics/sample.py):
    ``update(sample)`` matches one sample's predictions against its GT store entry (the
    sample's ``position``), ``result()`` is the :class:`OccupancyStats` of every sample so far
    (shards in any order: the tie order keys on (sample, instance), not on arrival)."""

    name = "occupancy"

    def __init__(self, store, protocol, scorer: SampleScorer | None = None):
        self.scorer = scorer or SampleScorer(store, protocol)
        self._rows: list[tuple] = []

    def update(self, sample) -> None:
        sc = self.scorer
        s = int(sample.position)
        pred = sc.check(sample.pred, sample.token)
        K = sc.K
        miou = (np.zeros(K, np.int64), np.zeros(K, np.int64), np.zeros(K, np.int64))
        n_gt, tp, iou = sc(s, pred, miou)
        self._rows.append((s, n_gt, miou, pred.labels, pred.scores, tp, iou))

    def merge(self, other: OccupancyAccumulator) -> OccupancyAccumulator:
        out = OccupancyAccumulator(None, None, self.scorer)
        out._rows = self._rows + other._rows
        return out

    def shard(self) -> list[tuple]:
        """The per-sample records, plain arrays (what a cluster worker sends back; no GT store)."""
        return self._rows

    def add_shard(self, records: list[tuple]) -> OccupancyAccumulator:
        """Add the records of another process's :meth:`shard` (its samples must be new here)."""
        self._rows.extend(records)
        return self

    def in_position_order(self) -> OccupancyAccumulator:
        """The same samples sorted by position (shards of scenes put back in store order)."""
        self._rows.sort(key=lambda r: r[0])
        return self

    def result(self) -> OccupancyStats:
        sc, rows = self.scorer, self._rows
        C, K, T = len(sc.classes), sc.K, len(sc.thresholds)
        idx = np.array([r[0] for r in rows], np.int64)
        if len(np.unique(idx)) != len(idx):
            raise UserError("occupancy statistics: a sample was scored twice")
        n_gt = np.array([r[1] for r in rows], np.int64).reshape(-1, C)
        m_tp, m_pred, m_gt = (np.array([r[2][i] for r in rows], np.int64).reshape(-1, K) for i in range(3))
        n = [len(r[3]) for r in rows]
        if rows:
            pred_sample = np.repeat(idx, n)
            pred_inst = np.concatenate([np.arange(k, dtype=np.int64) for k in n])
            label = np.concatenate([r[3] for r in rows]).astype(np.int64)
            score = np.concatenate([r[4] for r in rows]).astype(np.float64)
            tp = np.concatenate([r[5] for r in rows]).astype(bool).reshape(-1, T)
            iou = np.concatenate([r[6] for r in rows]).astype(np.float64).reshape(-1, T)
        else:
            pred_sample = pred_inst = label = np.zeros(0, np.int64)
            score, tp, iou = np.zeros(0), np.zeros((0, T), bool), np.zeros((0, T))
        return OccupancyStats(
            class_names=sc.classes, thresholds=tuple(float(t) for t in sc.thresholds),
            miou_classes=sc.miou_classes, sample_index=idx,
            sample_scene=np.asarray(sc.store.scene_name)[idx], n_gt=n_gt, pred_sample=pred_sample,
            pred_inst=pred_inst, pred_label=label, pred_score=score, pred_tp=tp, pred_iou=iou,
            miou_tp=m_tp, miou_pred=m_pred, miou_gt=m_gt,
        )


def accumulate(store, predictions, protocol, samples: Iterable[int] | None = None,
               progress: bool = False) -> OccupancyStats:
    """Match every sample's predictions against its GT; keep per-prediction and per-sample counts.

    ``predictions``: anything with ``get(token) -> SamplePrediction | None`` (a prediction file, a
    dict). ``samples``: the samples to score (default all), as store positions (ints) or as sample
    tokens (strings). A sample absent from ``predictions`` counts as one with no predictions;
    checking coverage is the caller's job.
    """
    acc = OccupancyAccumulator(store, protocol)
    idx = np.arange(store.n_samples) if samples is None else _sample_positions(store, samples)
    if len(idx) and (idx.min() < 0 or idx.max() >= store.n_samples or len(np.unique(idx)) != len(idx)):
        raise UserError(f"samples must be distinct store positions in 0..{store.n_samples - 1}")
    for s in Progress(idx.tolist(), desc="score", disable=not progress):
        token = str(store.sample_token[s])
        acc.update(EvalSample(s, token, str(store.scene_name[s]), predictions.get(token)))
    return acc.result()


def pooled_order(score: np.ndarray, sample: np.ndarray, inst: np.ndarray, later_first: bool) -> np.ndarray:
    """Pooled score order: descending score; ties later-first (or earlier-first) in (sample, instance)."""
    if later_first:
        return np.lexsort((inst, sample, score))[::-1]
    return np.lexsort((inst, sample, -score))


def pooled_orders(stats: OccupancyStats, later_first: bool) -> list[np.ndarray]:
    """Per class, the rows of its predictions in pooled score order (cached on the statistics:
    re-weighting does not change it, a sample counted k times puts its k copies side by side)."""
    key = ("orders", later_first)
    if key not in stats.cache:
        out = []
        for c in range(len(stats.class_names)):
            sel = np.flatnonzero(stats.pred_label == c)
            out.append(sel[pooled_order(stats.pred_score[sel], stats.pred_sample[sel], stats.pred_inst[sel],
                                        later_first)])
        stats.cache[key] = out
    return stats.cache[key]


def pred_rows(stats: OccupancyStats) -> np.ndarray:
    """Row (in ``stats.sample_index``) of every prediction's sample."""
    if "pred_rows" in stats.cache:
        return stats.cache["pred_rows"]
    if not len(stats.pred_sample):
        return np.zeros(0, np.int64)
    pos_to_row = np.full(int(max(stats.sample_index.max(), stats.pred_sample.max())) + 1, -1, np.int64)
    pos_to_row[stats.sample_index] = np.arange(stats.n_samples)
    rows = pos_to_row[stats.pred_sample]
    if np.any(rows < 0):
        raise UserError("occupancy statistics hold predictions of samples they do not list")
    stats.cache["pred_rows"] = rows
    return rows


def sample_levels(stats: OccupancyStats, protocol) -> np.ndarray:
    """Crowding level of every sample row, from its evaluation GT count (a property of the
    sample, not of its weight; cached)."""
    key = ("levels", protocol.crowding)
    if key not in stats.cache:
        stats.cache[key] = crowding_mod.sample_levels(stats.n_gt.sum(axis=1), protocol.crowding)
    return stats.cache[key]


def _npos(stats: OccupancyStats, c: int, weight: np.ndarray | None) -> int:
    return int(stats.n_gt[:, c].sum() if weight is None else (stats.n_gt[:, c] * weight).sum())


def class_results(stats: OccupancyStats, protocol, orders: list[np.ndarray] | None = None,
                  weight: np.ndarray | None = None, thresholds: list[int] | None = None,
                  classes: list[int] | None = None) -> dict[str, dict[float, ClassThresholdResult]]:
    """AP, curve and counts of every class (or ``classes``) at every threshold (or the threshold
    indices ``thresholds``), with sample rows counted ``weight`` times (None: once).

    A sample counted k times puts k adjacent copies of each of its predictions in the pooled
    list (the order does not change), so the weighted list is the pooled list with every
    prediction repeated by its sample's weight."""
    occ = protocol.occupancy_map
    n_pts = occ.ap_recall_points
    orders = orders or pooled_orders(stats, occ.tie_order == "later_first")
    recall = np.linspace(0, 1, n_pts)
    out = {}
    for c in range(len(stats.class_names)) if classes is None else classes:
        name, order = stats.class_names[c], orders[c]
        npos = _npos(stats, c, weight)
        reps = None if weight is None else weight[pred_rows(stats)[order]]
        out[name] = {}
        for t in range(len(stats.thresholds)) if thresholds is None else thresholds:
            tp0, iou0 = stats.pred_tp[order, t], stats.pred_iou[order, t]
            tp = tp0 if reps is None else np.repeat(tp0, reps)
            matched = iou0[tp0] if reps is None else np.repeat(iou0[tp0], reps[tp0])
            ap, curve = average_precision(tp, npos, n_pts, occ.ap_min_recall, occ.ap_min_precision)
            n_tp = int(tp.sum())
            out[name][stats.thresholds[t]] = ClassThresholdResult(
                npos=npos, n_pred=len(tp), tp=n_tp, fp=len(tp) - n_tp, ap=ap,
                precision=curve, recall=recall, matched_iou=matched)
    return out


def set_means(per_class, protocol, thresholds) -> tuple[dict, dict]:
    """mAP_t per class set (NaN classes left out) and mAP_occ = mean of mAP_t over thresholds."""
    mAP, mAP_occ = {}, {}
    for key, names in protocol.occupancy_map.class_sets.items():
        mAP[key] = {t: nanmean(per_class[c][t].ap for c in names) for t in thresholds}
        mAP_occ[key] = float(np.mean(list(mAP[key].values())))  # NaN if any mAP_t is NaN
    return mAP, mAP_occ


def crowding_results(stats: OccupancyStats, protocol, orders: list[np.ndarray] | None = None,
                     levels: np.ndarray | None = None) -> dict[str, dict]:
    """mAP at the crowding threshold over the crowding class set, per level, on that level's samples.

    Crowding is an axis of the statistics (as COCO keeps area ranges): a level is the
    statistics with sample weights masked to the level's samples. A sample's predictions only
    ever match its own GTs, so that is the level's own evaluation (same order, same TP flags).
    ``orders`` and ``levels`` (per sample row) are computed here when not given.
    """
    cr = protocol.crowding
    occ = protocol.occupancy_map
    if cr.iou_threshold not in stats.thresholds:
        raise UserError(f"protocol {protocol.name}: crowding threshold {cr.iou_threshold} "
                         "is not one of the IoU thresholds")
    t = stats.thresholds.index(cr.iou_threshold)
    orders = orders or pooled_orders(stats, occ.tie_order == "later_first")
    if levels is None:
        levels = sample_levels(stats, protocol)
    names = protocol.class_set(cr.class_set)
    classes = [c for c, name in enumerate(stats.class_names) if name in names]
    w = stats.sample_weight
    out = {}
    for lvl in crowding_mod.LEVELS:
        w_lvl = (levels == lvl).astype(np.int64) if w is None else np.where(levels == lvl, w, 0)
        res = class_results(stats, protocol, orders, w_lvl, [t], classes)
        ap = {name: r[cr.iou_threshold].ap for name, r in res.items()}
        npos = {name: r[cr.iou_threshold].npos for name, r in res.items()}
        out[lvl] = {"n_samples": int(w_lvl.sum()), "AP": ap, "npos": npos, "mAP": nanmean(ap.values())}
    return out


def miou_results(stats: OccupancyStats, protocol) -> tuple[dict, dict, dict]:
    w = stats.sample_weight
    tp, pred, gt = ((a.sum(0) if w is None else (a * w[:, None]).sum(0))
                    for a in (stats.miou_tp, stats.miou_pred, stats.miou_gt))
    ious = iou_per_class(tp, pred, gt)
    per_class = {c: float(ious[k]) for k, c in enumerate(stats.miou_classes)}
    counts = {c: {"tp": int(tp[k]), "fp": int(pred[k] - tp[k]), "fn": int(gt[k] - tp[k])}
              for k, c in enumerate(stats.miou_classes)}
    mi = protocol.miou
    summary = {miou_name(len(mi.classes)): nanmean(per_class[c] for c in mi.classes),
               GENERAL_MIOU: nanmean(per_class[c] for c in mi.general_classes)}
    return per_class, counts, summary


def compute(stats: OccupancyStats, protocol) -> OccupancyResult:
    """Every occupancy number from sufficient statistics (re-weighted ones too: the bootstrap)."""
    if tuple(protocol.detection_classes) != stats.class_names or \
            tuple(protocol.occupancy_map.iou_thresholds) != stats.thresholds:
        raise UserError("occupancy statistics were accumulated under another protocol")
    orders = pooled_orders(stats, protocol.occupancy_map.tie_order == "later_first")
    w = stats.sample_weight
    per_class = class_results(stats, protocol, orders, w)
    mAP, mAP_occ = set_means(per_class, protocol, stats.thresholds)
    without = [c for c in stats.class_names if per_class[c][stats.thresholds[0]].npos == 0]
    if without and w is None:  # (not once per bootstrap replicate)
        log.info("classes without GT (AP NaN, left out of the means): %s", ", ".join(without))
    miou_pc, miou_counts, miou = miou_results(stats, protocol)
    n_gt = stats.n_gt.sum(axis=1)
    levels = sample_levels(stats, protocol)
    return OccupancyResult(
        protocol_name=protocol.name, n_samples=stats.n_samples if w is None else int(w.sum()),
        class_names=stats.class_names,
        thresholds=stats.thresholds, per_class=per_class, mAP=mAP, mAP_occ=mAP_occ,
        classes_without_gt=without, miou_per_class=miou_pc, miou_counts=miou_counts, miou=miou,
        crowding=crowding_results(stats, protocol, orders, levels),
        crowding_threshold=protocol.crowding.iou_threshold,
        sample_index=stats.sample_index, sample_n_gt=n_gt, sample_level=levels,
    )
