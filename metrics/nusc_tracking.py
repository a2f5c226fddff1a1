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


def _track_initialization_duration(df, obj_frequencies) -> float:
    tid, missed = 0, 0
    for frames, miss in _object_rows(df, obj_frequencies):
        hit = np.flatnonzero(~miss)
        if len(hit) == 0:
            missed += 1
            continue
        tid += (frames[hit[0]] - frames[0]) * 0.5
    matched = len(obj_frequencies) - missed
    return np.nan if matched == 0 else tid / matched


def _longest_gap_duration(df, obj_frequencies) -> float:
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


def _num_fragmentations(df, obj_frequencies) -> int:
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
        for fn, name in ((_num_fragmentations, "num_fragmentations_custom"),
                         (_track_initialization_duration, "tid"), (_longest_gap_duration, "lgd")):
            mh.register(fn, ["obj_frequencies"], formatter=mh.metrics[name]["formatter"], name=name)
        return mh

    algo.create_motmetrics = create
    try:
        yield
    finally:
        algo.create_motmetrics = original
