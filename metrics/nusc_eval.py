"""Detection and tracking through the official nuScenes devkit (docs/protocol.md section 7).

Thin wrappers: the results JSON (:mod:`metrics.nusc_results`) -> the devkit's
``DetectionEval`` (``detection_cvpr_2019``) and ``TrackingEval`` (``tracking_nips_2019``) -> a
plain dict of the numbers guide-bench reports. The metric code is the devkit's own, except
three tracking metric functions (TID, LGD, FRAG) that :mod:`metrics.nusc_tracking` replaces
by faster equivalents with the same values while TrackingEval runs. This module guards the
devkit's silent trap on its output: a class absent from the GT gets AP 0 and still counts in
the mAP over all 10 classes; we warn and list it in ``classes_without_gt`` (mAP stays the
devkit's number).
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
import os
import types
from pathlib import Path

from guide_bench.core.errors import UserError
from guide_bench.core.interrupt import Progress
from guide_bench.core.protocol import Protocol
from guide_bench.formats.nuscenes import eval_set
from metrics.nusc_results import (
    SampleInfo,
    build_results,
    check_results_file,
    has_tracks,
    split_samples,
    write_results,
)
from metrics.nusc_tracking import classes_in_parallel, fast_tracking_metrics, gt_boxes_per_class

log = logging.getLogger(__name__)

# devkit TP error name -> the name in papers and in our summary
TP_ERROR_NAMES = {
    "trans_err": "mATE",
    "scale_err": "mASE",
    "orient_err": "mAOE",
    "vel_err": "mAVE",
    "attr_err": "mAAE",
}
# devkit tracking metric name -> ours (the overall numbers and per class)
TRACKING_METRIC_NAMES = {
    "amota": "AMOTA",
    "amotp": "AMOTP",
    "mota": "MOTA",
    "motp": "MOTP",
    "recall": "RECALL",
    "ids": "IDS",
    "frag": "FRAG",
    "fp": "FP",
    "fn": "FN",
}
# ----------------------------------------------------------------------------- devkit runs


def _nan(x) -> float:
    return float("nan") if x is None else float(x)


def _classes_without_gt(gt_boxes, field: str, class_names) -> list[str]:
    present = {getattr(b, field) for t in gt_boxes.sample_tokens for b in gt_boxes[t]}
    return [c for c in class_names if c not in present]


def summarize_detection(serialized: dict, classes_without_gt: list[str]) -> dict:
    """The devkit's ``DetectionMetrics.serialize()`` -> our ``detection`` layout."""
    out = {"mAP": _nan(serialized["mean_ap"]), "NDS": _nan(serialized["nd_score"])}
    for key, name in TP_ERROR_NAMES.items():
        out[name] = _nan(serialized["tp_errors"][key])
    out["per_class_AP"] = {c: _nan(v) for c, v in serialized["mean_dist_aps"].items()}
    out["per_class_AP_dist"] = {c: {str(float(d)): _nan(v) for d, v in aps.items()}
                                for c, aps in serialized["label_aps"].items()}
    out["per_class_tp_errors"] = {
        c: {TP_ERROR_NAMES[k][1:]: _nan(v) for k, v in errs.items()}
        for c, errs in serialized["label_tp_errors"].items()
    }
    out["classes_without_gt"] = list(classes_without_gt)
    return out


def summarize_tracking(serialized: dict, classes_without_gt: list[str]) -> dict:
    """The devkit's ``TrackingMetrics.serialize()`` -> our ``tracking`` layout."""
    out = {name: _nan(serialized[key]) for key, name in TRACKING_METRIC_NAMES.items()}
    classes = list(serialized["label_metrics"]["amota"])
    out["per_class"] = {
        c: {name: _nan(serialized["label_metrics"][key][c]) for key, name in TRACKING_METRIC_NAMES.items()}
        for c in classes
    }
    out["classes_without_gt"] = list(classes_without_gt)
    return out


def _warn_no_gt(task: str, classes: list[str], n_classes: int) -> None:
    if classes:
        what = (f"the devkit gives them AP 0 and still averages mAP over all {n_classes} classes"
                if task == "detection" else "the devkit leaves them out of AMOTA (NaN)")
        log.warning("%s: classes without GT in the evaluated split: %s; %s", task, ", ".join(classes), what)


def detection_from_eval(ev) -> dict:
    """Run an initialised devkit ``DetectionEval`` (its ``gt_boxes``, ``pred_boxes``, ``cfg``)
    and summarise it; ``evaluate()``, not ``main()``, which prints and renders PDFs."""
    metrics, _ = ev.evaluate()
    no_gt = _classes_without_gt(ev.gt_boxes, "detection_name", ev.cfg.class_names)
    _warn_no_gt("detection", no_gt, len(ev.cfg.class_names))
    return summarize_detection(metrics.serialize(), no_gt)


def tracking_from_eval(ev, fast: bool = True, workers: int = 1) -> dict:
    """Run an initialised devkit ``TrackingEval`` (its ``tracks_gt``, ``tracks_pred``, ``cfg``);
    ``fast``: with :func:`fast_tracking_metrics` (identical numbers, linear time); ``workers``:
    the classes accumulated in that many processes (:func:`classes_in_parallel`)."""
    canonical_scene_order(ev)
    gt_counts = gt_boxes_per_class(ev)
    with (fast_tracking_metrics() if fast else contextlib.nullcontext(),
          classes_in_parallel(ev, workers, gt_counts)):
        metrics, _ = ev.evaluate()
    no_gt = [c for c in ev.cfg.class_names if c not in gt_counts]
    _warn_no_gt("tracking", no_gt, len(ev.cfg.class_names))
    return summarize_tracking(metrics.serialize(), no_gt)


def canonical_scene_order(ev) -> None:
    """Put an initialised TrackingEval's scenes in token order. The devkit collects them in a
    ``set`` of scene tokens, whose order changes with Python's per-process string hashing; the
    accumulation walks the scenes in that order and MOTP / AMOTP sum their distances in it, so
    two identical runs differed in the last digits."""
    from collections import defaultdict

    for name in ("tracks_gt", "tracks_pred"):
        tracks = getattr(ev, name)
        setattr(ev, name, defaultdict(lambda: defaultdict(list), sorted(tracks.items())))


_PROGRESS = contextvars.ContextVar("devkit_progress", default=False)
DEVKIT_UNIT = "nuScenes devkit evaluations"  # what Ctrl-C's message counts (core.interrupt)


@contextlib.contextmanager
def devkit_bars(enabled: bool):
    """Whether :func:`evaluate_boxes` inside this block draws its one bar over the devkit
    evaluations (detection, tracking); ``score`` passes ``not --no-progress``. The devkit's own
    bars are never drawn (:func:`_devkit_quiet`)."""
    token = _PROGRESS.set(bool(enabled))
    try:
        yield
    finally:
        _PROGRESS.reset(token)


@contextlib.contextmanager
def _devkit_quiet():
    """The devkit's loaders draw a tqdm bar per pass over the samples even with ``verbose=False``
    (they pass only ``leave``), between our bar's lines: their module's ``tqdm`` is swapped for
    one that only iterates while the block runs."""
    from nuscenes.eval.common import loaders

    original = loaders.tqdm
    loaders.tqdm = types.SimpleNamespace(tqdm=lambda iterable, *args, **kwargs: iterable)
    try:
        yield
    finally:
        loaders.tqdm = original


def _cores() -> int:
    """The cores this process may run on (its affinity, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def run_detection_eval(nusc, result_path, split: str, out_dir, protocol: Protocol,
                       samples: list[SampleInfo] | None = None) -> dict:
    """The devkit's DetectionEval on a results JSON; returns our ``detection`` dict.
    ``samples``: the split's :func:`split_samples`, if the caller has them already."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    p = protocol
    samples = split_samples(nusc, split) if samples is None else samples
    check_results_file(result_path, samples, "detection", p)
    cfg = config_factory(p.detection.eval_config)
    ev = DetectionEval(nusc, config=cfg, result_path=str(result_path), eval_set=eval_set(nusc.version, split),
                       output_dir=str(out_dir), verbose=False)
    out = detection_from_eval(ev)
    out.update(eval_config=p.detection.eval_config, n_samples=len(samples),
               results_json=Path(result_path).name)
    return out


def run_tracking_eval(nusc, result_path, split: str, out_dir, protocol: Protocol,
                      samples: list[SampleInfo] | None = None) -> dict:
    """The devkit's TrackingEval on a tracking results JSON; returns our ``tracking`` dict.
    ``samples``: the split's :func:`split_samples`, if the caller has them already."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.tracking.evaluate import TrackingEval

    p = protocol
    samples = split_samples(nusc, split) if samples is None else samples
    check_results_file(result_path, samples, "tracking", p)
    cfg = config_factory(p.detection.tracking_config)
    ev = TrackingEval(config=cfg, result_path=str(result_path), eval_set=eval_set(nusc.version, split),
                      output_dir=str(out_dir),
                      nusc_version=nusc.version, nusc_dataroot=nusc.dataroot, verbose=False)
    out = tracking_from_eval(ev, workers=_cores())
    out.update(eval_config=p.detection.tracking_config, n_samples=len(samples),
               results_json=Path(result_path).name)
    return out


def load_nusc(nusc_dir, version: str):
    """A devkit NuScenes object, quietly, with a clear error for a wrong directory or a broken
    table (guide_bench.formats.nusc_tables)."""
    from guide_bench.formats.nusc_tables import load_tables

    table_dir = Path(nusc_dir) / version
    if not (table_dir / "sample.json").exists():
        raise FileNotFoundError(f"{table_dir}/sample.json not found: --nusc must be the nuScenes root that "
                                f"holds the {version}/ tables")
    return load_tables(nusc_dir, version)


def evaluate_boxes(
    detections: dict | None,
    nusc_dir,
    version: str,
    split: str,
    out_dir,
    protocol: Protocol,
    detection_json=None,
    tracking_json=None,
    nusc=None,
    progress: bool | None = None,
) -> dict:
    """Detection and tracking of one run: what ``score --nusc`` calls.

    ``detections`` (sample token -> boxes dict, see :func:`build_results`) are written to
    ``out_dir/results_nusc_detection.json`` (and ``results_nusc_tracking.json`` when they carry
    track ids); a user's own results JSON can be given instead as ``detection_json`` /
    ``tracking_json``. Returns ``{"detection": dict | None, "tracking": dict | None}``.
    ``progress``: one bar over the evaluations (None: as :func:`devkit_bars` says).
    """
    p = protocol
    out_dir = Path(out_dir)
    nusc = nusc or load_nusc(nusc_dir, version)
    samples = split_samples(nusc, split)
    if detections is not None:
        if detection_json is None:
            detection_json = out_dir / "results_nusc_detection.json"
            write_results(detection_json, build_results(detections, samples, "detection", p))
        if tracking_json is None and has_tracks(detections):
            tracking_json = out_dir / "results_nusc_tracking.json"
            write_results(tracking_json, build_results(detections, samples, "tracking", p))
        elif tracking_json is None:
            log.info("no track ids in the predictions: tracking not evaluated")
    result = {"detection": None, "tracking": None}
    tasks = [(task, path) for task, path in (("detection", detection_json), ("tracking", tracking_json))
             if path is not None]
    show = _PROGRESS.get() if progress is None else progress
    # one bar of ours, the devkit's silenced; Ctrl-C says "interrupted after k of n nuScenes devkit
    # evaluations" (core.interrupt)
    with _devkit_quiet():
        for task, path in Progress(tasks, unit=DEVKIT_UNIT, desc="nuScenes devkit", disable=not show):
            if task == "detection":
                log.debug("nuScenes detection eval (%s) on %d samples", p.detection.eval_config, len(samples))
                result["detection"] = run_detection_eval(nusc, path, split, out_dir / "nusc_detection", p,
                                                         samples)
            else:
                log.debug("nuScenes tracking eval (%s) on %d samples", p.detection.tracking_config,
                          len(samples))
                result["tracking"] = run_tracking_eval(nusc, path, split, out_dir / "nusc_tracking", p,
                                                       samples)
    return result


def evaluate_prediction_file(preds, nusc_dir, version: str, split: str, out_dir,
                             protocol: Protocol, detection_json=None,
                             tracking_json=None) -> dict:
    """``score --nusc``: the boxes of a prediction file (``preds.tokens``, ``preds.detections(t)``)
    or the given results JSONs -> ``{"detection": ..., "tracking": ...}`` for metrics_summary.json."""
    detections = None
    if preds is not None:
        found = {t: preds.detections(t) for t in preds.tokens}
        found = {t: d for t, d in found.items() if d is not None}
        if found:
            detections = found
    if detections is None and detection_json is None and tracking_json is None:
        raise UserError("--nusc given but the prediction file has no 'detections' (boxes) in any sample "
                         "and no results JSON was passed: nothing to evaluate with the nuScenes devkit")
    return evaluate_boxes(detections, nusc_dir, version, split, out_dir, protocol, detection_json,
                          tracking_json)
