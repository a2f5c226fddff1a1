"""Faster replacements of three nuScenes devkit tracking metric functions: TID, LGD, FRAG.

The devkit's custom ``tid``, ``lgd`` and ``num_fragmentations_custom`` (in
``nuscenes.eval.tracking.metrics``) filter the whole event table once per GT object, which is
quadratic in the split size (two thirds of TrackingEval's time on the mini demo). The
functions here compute the same numbers from one grouping of the events, and
:func:`fast_tracking_metrics` swaps them in for the devkit's while TrackingEval runs (same
metric names, same values); tests compare them with the devkit's own functions on random
event tables and whole evaluations. Everything else in tracking is the devkit's code.
"""

from __future__ import annotations

import contextlib

import numpy as np


def _object_rows(df, obj_frequencies):
    """Per GT object of ``obj_frequencies`` (in its order): (frame ids, is-miss flags) of its
    rows of ``df.noraw``, in row order."""
    import pandas as pd

    noraw = df.noraw
    codes, uniques = pd.factorize(noraw["OId"])  # NaN (false positives) -> -1
    frames = np.asarray(noraw.index.get_level_values(0))
    miss = np.asarray(noraw["Type"] == "MISS")
    order = np.argsort(codes, kind="stable")
    sorted_codes = codes[order]
    code_of = {u: i for i, u in enumerate(uniques)}
    for o in obj_frequencies.index:
        c = code_of[o]
        rows = order[np.searchsorted(sorted_codes, c, "left"):np.searchsorted(sorted_codes, c, "right")]
        yield frames[rows], miss[rows]


def track_initialization_duration(df, obj_frequencies) -> float:
    tid, missed = 0, 0
    for frames, miss in _object_rows(df, obj_frequencies):
        hit = np.flatnonzero(~miss)
        if len(hit) == 0:
            missed += 1
            continue
        tid += (frames[hit[0]] - frames[0]) * 0.5
    matched = len(obj_frequencies) - missed
    return np.nan if matched == 0 else tid / matched


def longest_gap_duration(df, obj_frequencies) -> float:
    if len(obj_frequencies.index) == 0:
        return np.nan
    lgd, missed = 0, 0
    for frames, miss in _object_rows(df, obj_frequencies):
        matched = np.unique(frames[~miss])
        if len(matched) == 0:
            missed += 1
            gap = 0
        else:
            first, last = frames[0], frames[-1]
            matched = matched[(matched >= first) & (matched <= last)]
            gap = int(np.max(np.diff(np.concatenate([[first - 1], matched, [last + 1]])) - 1))
        lgd += gap * 0.5
    matched_tracks = len(obj_frequencies) - missed
    return np.nan if matched_tracks == 0 else lgd / matched_tracks


def num_fragmentations(df, obj_frequencies) -> int:
    fra = 0
    for _, miss in _object_rows(df, obj_frequencies):
        hit = np.flatnonzero(~miss)
        if len(hit) == 0:
            continue
        span = miss[hit[0]:hit[-1] + 1].astype(np.int8)
        fra += int(np.sum(np.diff(span) == 1))
    return fra


@contextlib.contextmanager
def fast_tracking_metrics():
    """Inside this block the devkit's TrackingEval uses the equivalent grouped versions of its
    custom TID, LGD and FRAG metrics (same names, same values)."""
    import nuscenes.eval.tracking.algo as algo

    original = algo.create_motmetrics

    def create():
        mh = original()
        for fn, name in ((num_fragmentations, "num_fragmentations_custom"),
                         (track_initialization_duration, "tid"), (longest_gap_duration, "lgd")):
            mh.register(fn, ["obj_frequencies"], formatter=mh.metrics[name]["formatter"], name=name)
        return mh

    algo.create_motmetrics = create
    try:
        yield
    finally:
        algo.create_motmetrics = original


# ----------------------------------------------------------------------------- classes in parallel

_WORKER = {}  # in each worker process: the tracks and the config it evaluates


def _plain(tracks) -> dict:
    """The devkit's nested defaultdicts (lambdas: not picklable) as plain dicts, order kept."""
    return {scene: dict(frames) for scene, frames in tracks.items()}


def _as_devkit(tracks: dict):
    """Back to ``create_tracks``'s type: a missing scene or timestamp reads as empty."""
    from collections import defaultdict

    return defaultdict(lambda: defaultdict(list), {s: defaultdict(list, f) for s, f in tracks.items()})


def _init_worker(tracks_gt, tracks_pred, cfg: dict, output_dir) -> None:
    from nuscenes.eval.tracking.data_classes import TrackingConfig

    # deserialize runs the config's __init__, which sets the devkit's module globals
    # (TrackingMetricData.nelem, the tracking names) that the accumulation reads
    _WORKER.update(gt=_as_devkit(tracks_gt), pred=_as_devkit(tracks_pred),
                   cfg=TrackingConfig.deserialize(cfg), out=output_dir)


def _accumulate_class(class_name: str):
    """The devkit's per-class accumulation, as ``TrackingEval.evaluate`` runs it."""
    from nuscenes.eval.tracking.algo import TrackingEvaluation
    from nuscenes.eval.tracking.data_classes import TrackingMetricData

    w = _WORKER
    cfg = w["cfg"]
    with fast_tracking_metrics():
        return class_name, TrackingEvaluation(
            w["gt"], w["pred"], class_name, cfg.dist_fcn_callable, cfg.dist_th_tp, cfg.min_recall,
            num_thresholds=TrackingMetricData.nelem, metric_worst=cfg.metric_worst, verbose=False,
            output_dir=w["out"], render_classes=None).accumulate()


def gt_boxes_per_class(ev) -> dict[str, int]:
    """GT boxes per tracking class of an initialised TrackingEval (classes without GT absent)."""
    counts: dict[str, int] = {}
    for scene in ev.tracks_gt.values():
        for boxes in scene.values():
            for b in boxes:
                counts[b.tracking_name] = counts.get(b.tracking_name, 0) + 1
    return counts


@contextlib.contextmanager
def classes_in_parallel(ev, workers: int, gt_counts: dict[str, int] | None = None):
    """Inside this block ``ev.evaluate()`` takes each class's accumulated metric data from
    ``workers`` processes that ran the devkit's own per-class accumulation on the same tracks
    (classes are independent: the same numbers); the aggregation is the devkit's. The workers
    are forked (no re-import of the caller's main module, nothing to pickle); a parent that ran
    numba's OpenMP threads may fork because the children run only the devkit's pandas / numpy
    code, never an OpenMP region. With one worker, without fork (not Linux) or without GT it
    changes nothing. ``gt_counts``: :func:`gt_boxes_per_class` of ``ev`` if the caller has it."""
    import multiprocessing as mp

    from nuscenes.eval.tracking.algo import TrackingEvaluation

    from guide_bench.core.interrupt import worker_pool

    counts = gt_boxes_per_class(ev) if gt_counts is None else gt_counts
    if workers <= 1 or not counts or ev.render_classes or "fork" not in mp.get_all_start_methods():
        yield
        return
    classes = sorted(ev.cfg.class_names, key=lambda c: -counts.get(c, 0))   # the long ones first
    init = (_plain(ev.tracks_gt), _plain(ev.tracks_pred), ev.cfg.serialize(), ev.output_dir)
    with worker_pool(min(workers, len(classes)), _init_worker, init, start_method="fork") as pool:
        data = dict(pool.imap_unordered(_accumulate_class, classes))
    original = TrackingEvaluation.accumulate

    def accumulate(self):
        return data[self.class_name] if self.class_name in data else original(self)

    TrackingEvaluation.accumulate = accumulate
    try:
        yield
    finally:
        TrackingEvaluation.accumulate = original
