"""The runs of ``guide-bench ceiling``: per representation (boxes, K fitted Gaussians) the GT's
own predictions (guide_bench/splat/ceiling.py) scored by the occupancy metric into
``OUT/<run>/``, a run already written with the same GT store and settings resumed, then
``OUT/ceiling_summary.json``. It lives here, not beside the predictions, because the splat
engine may not import the metrics (docs/architecture.md)."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from guide_bench.core.fileio import sha256_file
from guide_bench.core.protocol import Protocol
from guide_bench.formats.gt_store import GTStore, read_gt_store, resolve_store_path
from guide_bench.splat.ceiling import (
    CALIBRATION_FACTORS,
    ceiling_predictions,
    mean_iou_per_class,
    write_prediction_file,
)
from guide_bench.splat.fine_gt import FineGTStore, protocol_at, split_factor
from metrics import evaluate_occupancy
from metrics.summary import build_details, build_summary, write_json


@dataclass(frozen=True)
class CeilingOptions:
    """What a ``ceiling`` run asks for, as plain values (the command fills it from its arguments)."""

    representations: tuple[str, ...] = ("box", "gaussians")
    ks: tuple[int, ...] = (16, 32, 48)
    calibrate: bool = True  # one scale factor per fitted instance (CALIBRATION_FACTORS)
    write_preds: bool = False  # also OUT/<run>/predictions.pkl
    force: bool = False  # redo runs already written
    progress: bool = True


@dataclass(frozen=True)
class CeilingGT:
    """The GT store the runs predict from and are scored against, at the scoring voxel size."""

    store: GTStore | FineGTStore  # the store, or its view at 0.2 / 0.1 m
    protocol: Protocol  # at that voxel size
    voxel_size: float
    inputs: dict  # the run files' ``inputs`` record (the store's path and hash, the fine-GT note)


def open_ceiling_gt(gt: str | Path, protocol: Protocol, voxel_size: float | None,
                    say: Callable[[str], None]) -> CeilingGT:
    """The GT store at ``gt`` (a file or its directory) seen at ``voxel_size`` (None: the
    protocol grid's); a size that does not divide the grid's fails before the store is read."""
    vs = protocol.grid.voxel_size if voxel_size is None else voxel_size
    split_factor(protocol.grid.voxel_size, vs)
    store_file = resolve_store_path(gt)
    store = read_gt_store(store_file)
    inputs = {"gt_store": {"path": str(store_file.resolve()), "sha256": sha256_file(store_file)}}
    if not math.isclose(vs, protocol.grid.voxel_size):
        store = FineGTStore(store, protocol.grid.voxel_size, vs)
        protocol = protocol_at(protocol, vs)
        inputs["fine_gt"] = store.meta["fine_gt"]
        say(f"note: {store.meta['fine_gt']}")
    return CeilingGT(store, protocol, vs, inputs)


def run_ceiling(gt: CeilingGT, opts: CeilingOptions, out: Path, say: Callable[[str], None]) -> dict:
    """Every run into ``out`` (box first, then one per K), ``out/ceiling_summary.json`` last;
    returns the table: run name -> its row (settings, mAP_occ, mAP, mean IoU per class)."""
    runs = [("box", None)] if "box" in opts.representations else []
    runs += [("gaussians", k) for k in opts.ks] if "gaussians" in opts.representations else []
    table = {}
    for rep, k in runs:
        t0 = time.perf_counter()
        name = rep if k is None else f"{rep}_k{k}"
        cfg = {"representation": rep, "k": k, "voxel_size": gt.voxel_size, "calibrate": opts.calibrate,
               "calibration_factors": list(CALIBRATION_FACTORS) if rep == "gaussians" else None,
               "splat": "exact" if rep == "gaussians" else None}
        done = finished_run(out / name, gt.inputs, cfg, opts)
        if done is not None:
            table[name] = done
            say(f"{name}: already done ({out / name / 'metrics_summary.json'}); --force to redo")
            continue
        row = table[name] = _score_run(gt, opts, rep, k, cfg, out / name, t0)
        say(f"{name}: mAP_occ^10 {_pct(row['mAP_occ']['10'])}  mean IoU {_pct(row['mean_iou_all'])}"
            f"  ({time.perf_counter() - t0:.1f} s)")
    write_json(out / "ceiling_summary.json", {"schema": "guide-bench-ceiling", "schema_version": 1,
                                              "protocol": gt.protocol.name, "inputs": gt.inputs,
                                              "runs": table})
    return table


def _score_run(gt: CeilingGT, opts: CeilingOptions, rep: str, k: int | None, cfg: dict, run_dir: Path,
               t0: float) -> dict:
    """One run: predict from the GT, score, write run_dir's files; returns its table row
    (``t0``: when the run started, for its eval_time_s)."""
    store, protocol = gt.store, gt.protocol
    raw = {} if opts.write_preds else None
    preds, labels, ious = ceiling_predictions(store, protocol, rep, k, opts.calibrate,
                                              progress=opts.progress, raw=raw)
    if raw is not None:
        write_prediction_file(run_dir / "predictions.pkl", raw, protocol)
    result = evaluate_occupancy(store, preds, protocol)
    s = result.summary()
    row = {**cfg, "mAP_occ": s["mAP_occ"], "mAP": s["mAP"],
           "mean_iou_per_class": mean_iou_per_class(labels, ious, protocol),
           "mean_iou_all": float(ious.mean()) if len(ious) else None, "n_gt_visible": len(ious),
           "n_samples": store.n_samples}
    inputs = {**gt.inputs, "predictions": {"source": f"ceiling {run_dir.name}"}}
    summary = build_summary(result, protocol, inputs, ceiling=row,
                            eval_time_s=round(time.perf_counter() - t0, 3))
    write_json(run_dir / "metrics_details.json", build_details(result, protocol))
    write_json(run_dir / "metrics_summary.json", summary)  # last: marks the run done
    return row


def finished_run(run_dir: Path, inputs: dict, cfg: dict, opts: CeilingOptions) -> dict | None:
    """The table row of a run already written with the same GT store and settings (resume)."""
    path = run_dir / "metrics_summary.json"
    if opts.force or not path.is_file() or (opts.write_preds and not (run_dir / "predictions.pkl").is_file()):
        return None
    try:
        old = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    row = old.get("ceiling") or {}
    same = old.get("inputs", {}).get("gt_store", {}).get("sha256") == inputs["gt_store"]["sha256"]
    return row if same and all(row.get(key) == val for key, val in cfg.items()) else None


def _pct(x) -> str:
    """x100 with two decimals, as OUT/ceiling.md prints it (reports.ceiling; reports is beside
    this layer, not below it, so the one line has its own copy)."""
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.2f}"
