"""``guide-bench ceiling``: how much instance occupancy a representation can express at all.

Predictions are made from the GT itself and scored like any prediction (docs/splat.md):

- ``box``: each GT instance predicted as the voxels whose (float32) centres are inside its
  annotated box ``[x, y, z, l, w, h, yaw]`` (the nuScenes points_in_box test, inclusive);
- ``gaussians``: K Gaussians fitted to the instance's (camera-visible) GT voxels
  (guide_bench.splat.gaussian_fit), splatted back with ``exact`` at the protocol's default
  threshold, optionally with the one scale factor that maximizes the instance's IoU.

Every prediction has score 1.0 and its GT's label. GTs with no camera-visible voxel get no
prediction (they stay positives that nothing can match). Besides mAP_occ, the mean IoU of
each GT with its own prediction (both AND-ed with mask_camera) is reported per class.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

from guide_bench.commands.arguments import int_list, number_in
from guide_bench.core.fileio import atomic_write, sha256_file
from guide_bench.core.protocol import DEFAULT_PROTOCOL, load_protocol
from guide_bench.formats.gt_store import read_gt_store, resolve_store_path
from guide_bench.splat.ceiling import (
    CALIBRATION_FACTORS,
    ceiling_predictions,
    mean_iou_per_class,
    write_prediction_file,
)
from guide_bench.splat.fine_gt import FineGTStore, protocol_at, split_factor

log = logging.getLogger(__name__)

HELP = "representation ceiling: score boxes / K fitted Gaussians made from the GT itself"
DESCRIPTION = """\
Predict every GT instance from the GT itself and score it (score 1.0 for every instance):
  --repr box         the voxels whose centres are inside the annotated box
  --repr gaussians   K Gaussians fitted to the instance's voxels (k-means init + EM), splatted
                     back with the exact convention (one run per K in --k)
so AP measures how well the representation can reproduce instance occupancy. Writes
OUT/<run>/metrics_summary.json per run, OUT/ceiling_summary.json and OUT/ceiling.md
(mAP_occ and the mean IoU per class of each GT with its own prediction).

example:
  guide-bench ceiling --gt gt/gt_store_val.npz --repr box gaussians --k 16,32,48 --out runs/ceiling
"""


def add_arguments(p) -> None:
    p.add_argument("--gt", required=True, help="GT store file, or the directory holding it")
    p.add_argument("--repr", nargs="+", choices=("box", "gaussians"), default=["box", "gaussians"],
                   help="representations to evaluate (default both)")
    p.add_argument("--k", type=int_list(1), default="16,32,48",
                   help="Gaussians per instance, comma separated (default 16,32,48)")
    p.add_argument("--voxel-size", type=number_in(0, lo_open=True), default=None,
                   help="voxel size in m (default: the protocol grid's, 0.4); 0.2 or 0.1 score against "
                        "the GT with each 0.4 m voxel split into its sub-voxels")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--protocol", default=DEFAULT_PROTOCOL, help="protocol name or JSON path")
    p.add_argument("--no-calibrate", action="store_true",
                   help="splat the fitted Gaussians as fitted (no per-instance scale factor)")
    p.add_argument("--write-preds", action="store_true",
                   help="also write each run's predictions as OUT/<run>/predictions.pkl (Gaussians for the "
                        "gaussians runs: score them with --splat exact [--voxel-size 0.2])")
    p.add_argument("--force", action="store_true", help="redo runs already written in OUT (default: resume)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


# ------------------------------------------------------------------------------------ predictions


def run(args) -> int:
    from guide_bench.core.outdir import own_out_dir  # noqa: PLC0415

    protocol = load_protocol(args.protocol)
    vs = protocol.grid.voxel_size if args.voxel_size is None else args.voxel_size
    ks = args.k
    split_factor(protocol.grid.voxel_size, vs)  # fail early on a size that does not divide 0.4 m
    store_file = resolve_store_path(args.gt)
    store = read_gt_store(store_file)
    inputs = {"gt_store": {"path": str(store_file.resolve()), "sha256": sha256_file(store_file)}}
    if not math.isclose(vs, protocol.grid.voxel_size):
        store = FineGTStore(store, protocol.grid.voxel_size, vs)
        protocol = protocol_at(protocol, vs)
        inputs["fine_gt"] = store.meta["fine_gt"]
        print(f"note: {store.meta['fine_gt']}")
    out = Path(args.out)
    with own_out_dir(out, "ceiling"):  # one run per OUT
        return _run_all(args, store, protocol, inputs, vs, ks, out)


def _run_all(args, store, protocol, inputs: dict, vs: float, ks, out: Path) -> int:
    from metrics import evaluate_occupancy  # noqa: PLC0415
    from metrics.summary import build_details, build_summary, write_json  # noqa: PLC0415

    runs = [("box", None)] if "box" in args.repr else []
    runs += [("gaussians", k) for k in ks] if "gaussians" in args.repr else []
    table = {}
    for rep, k in runs:
        t0 = time.perf_counter()
        name = rep if k is None else f"{rep}_k{k}"
        cfg = {"representation": rep, "k": k, "voxel_size": vs, "calibrate": not args.no_calibrate,
               "calibration_factors": list(CALIBRATION_FACTORS) if rep == "gaussians" else None,
               "splat": "exact" if rep == "gaussians" else None}
        done = _finished_run(out / name, inputs, cfg, args)
        if done is not None:
            table[name] = done
            print(f"{name}: already done ({out / name / 'metrics_summary.json'}); --force to redo")
            continue
        raw = {} if args.write_preds else None
        preds, labels, ious = ceiling_predictions(store, protocol, rep, k, not args.no_calibrate,
                                                  progress=not args.no_progress, raw=raw)
        if raw is not None:
            write_prediction_file(out / name / "predictions.pkl", raw, protocol)
        result = evaluate_occupancy(store, preds, protocol)
        s = result.summary()
        row = {**cfg, "mAP_occ": s["mAP_occ"], "mAP": s["mAP"],
               "mean_iou_per_class": mean_iou_per_class(labels, ious, protocol),
               "mean_iou_all": float(ious.mean()) if len(ious) else None, "n_gt_visible": len(ious),
               "n_samples": store.n_samples}
        summary = build_summary(result, protocol, {**inputs, "predictions": {"source": f"ceiling {name}"}},
                                ceiling=row, eval_time_s=round(time.perf_counter() - t0, 3))
        write_json(out / name / "metrics_details.json", build_details(result, protocol))
        write_json(out / name / "metrics_summary.json", summary)  # last: marks the run done
        table[name] = row
        print(f"{name}: mAP_occ^10 {_pct(s['mAP_occ']['10'])}  mean IoU {_pct(row['mean_iou_all'])}"
              f"  ({time.perf_counter() - t0:.1f} s)", flush=True)
    write_json(out / "ceiling_summary.json", {"schema": "guide-bench-ceiling", "schema_version": 1,
                                              "protocol": protocol.name, "inputs": inputs, "runs": table})
    text = format_markdown(table, protocol, vs)
    with atomic_write(out / "ceiling.md", "w") as f:
        f.write(text)
    print(text)
    return 0


def _finished_run(run_dir: Path, inputs: dict, cfg: dict, args) -> dict | None:
    """The table row of a run already written with the same GT store and settings (resume)."""
    path = run_dir / "metrics_summary.json"
    if args.force or not path.is_file() or (args.write_preds and not (run_dir / "predictions.pkl").is_file()):
        return None
    try:
        old = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    row = old.get("ceiling") or {}
    same = old.get("inputs", {}).get("gt_store", {}).get("sha256") == inputs["gt_store"]["sha256"]
    return row if same and all(row.get(key) == val for key, val in cfg.items()) else None


def _pct(x) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.2f}"


def format_markdown(table: dict, protocol, vs: float) -> str:
    """Two tables (x100): mAP_occ per run and class set; mean IoU per class per run."""
    names = list(table)
    sets = list(protocol.occupancy_map.class_sets)
    lines = [f"# Representation ceiling (voxel size {vs} m, GT from the store; x100)", "",
             "| run | " + " | ".join(f"mAP_occ^{k}" for k in sets) + " | mAP^10 @0.1/0.2/0.3 | mean IoU |",
             "|---|" + "---|" * (len(sets) + 2)]
    for n in names:
        r = table[n]
        thr = " / ".join(_pct(v) for v in r["mAP"]["10"].values())
        lines.append(f"| {n} | " + " | ".join(_pct(r["mAP_occ"][k]) for k in sets)
                     + f" | {thr} | {_pct(r['mean_iou_all'])} |")
    lines += ["", "Mean IoU of each camera-visible GT with its own prediction, per class (x100; n GT):", "",
              "| class | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for c in protocol.detection_classes:
        n_gt = table[names[0]]["mean_iou_per_class"][c]["n_gt"] if names else 0
        lines.append(f"| {c} ({n_gt}) | "
                     + " | ".join(_pct(table[n]["mean_iou_per_class"][c]["mean_iou"]) for n in names) + " |")
    return "\n".join(lines) + "\n"
