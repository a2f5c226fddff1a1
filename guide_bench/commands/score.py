"""``guide-bench score``: instance occupancy mAP, foreground mIoU and crowding levels of a prediction file."""

from __future__ import annotations

import importlib
import logging
import math
import time
from pathlib import Path

from guide_bench.fileio import sha256_file
from guide_bench.gt_store import read_gt_store, resolve_store_path
from guide_bench.predictions import VOXELIZERS, read_predictions
from guide_bench.protocol import DEFAULT_PROTOCOL, load_protocol

log = logging.getLogger(__name__)

HELP = "score predictions: mAP_occ, foreground mIoU, crowding levels (PROTOCOL.md sections 3-5)"
DESCRIPTION = """\
Score a prediction file against a GT store (from `guide-bench build-gt`).

PREDS is a guide-bench prediction file (docs/score.md) or the released GUIDE results.pkl
dump (then pass --infos with the infos .pkl, whose timestamp order the dump follows).
Writes OUT/metrics_summary.json and OUT/metrics_details.json and prints a short table.

example:
  guide-bench score preds.pkl --gt gt/gt_store_val.npz --out runs/mine --bootstrap 200
"""


def add_arguments(p) -> None:
    p.add_argument("preds", help="prediction file (.pkl)")
    p.add_argument("--gt", required=True, help="GT store file, or the directory holding it")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--protocol", default=DEFAULT_PROTOCOL, help="protocol name or JSON path")
    p.add_argument("--classes", default="10", help="class set of the headline row printed (10, 8, general)")
    p.add_argument("--infos", help="mmdet3d infos .pkl (needed for the released GUIDE dump)")
    p.add_argument("--allow-missing", action="store_true",
                   help="score samples of the split that have no predictions as empty")
    p.add_argument("--bootstrap", type=int, default=0, metavar="N",
                   help="95%% confidence intervals from N scene resamples")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    p.add_argument("--splat", help="voxelize Gaussian predictions with this registered splat convention")
    p.add_argument("--voxel-size", type=float, default=None,
                   help="score Gaussian predictions on a finer grid (0.2, 0.1 m); the GT is the 0.4 m GT "
                        "with each voxel split into its sub-voxels (docs/splat.md)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    det = p.add_argument_group("nuScenes detection and tracking (devkit; docs/detection.md)")
    det.add_argument("--nusc", metavar="DIR",
                     help="nuScenes dataroot: also score the boxes of the predictions with the devkit")
    det.add_argument("--version", default="v1.0-trainval", help="nuScenes version (default v1.0-trainval)")
    det.add_argument("--split", default="val", help="devkit split name (default val)")
    det.add_argument("--detection-json", metavar="JSON",
                     help="a nuScenes detection results JSON to evaluate instead of the boxes")
    det.add_argument("--tracking-json", metavar="JSON",
                     help="a nuScenes tracking results JSON to evaluate instead of the boxes")


def load_run(preds_path, store, protocol, infos=None, allow_missing=False, splat=None):
    """Read, check and (if Gaussian) materialize one prediction file; returns (preds, n_missing)."""
    preds = read_predictions(preds_path, protocol, infos)
    if preds.has_gaussians or (splat is not None and preds.carries_gaussians):
        if splat is None:
            raise ValueError(f"{preds_path}: this prediction carries Gaussians; pass --splat")
        if splat not in VOXELIZERS:
            try:
                importlib.import_module("guide_bench.splat")  # registers its conventions
            except ImportError:
                pass
        if splat not in VOXELIZERS:
            raise ValueError(f"--splat {splat!r}: no such splat convention (known: {sorted(VOXELIZERS)})")
        preds.materialize(VOXELIZERS[splat])
    n_missing = preds.check_coverage(store.sample_token.tolist(), allow_missing)
    return preds, n_missing


def run(args) -> int:
    from metrics import accumulate, compute
    from metrics.bootstrap import bootstrap
    from metrics.summary import build_details, build_summary, write_json

    t0 = time.perf_counter()
    protocol = load_protocol(args.protocol)
    if (args.detection_json or args.tracking_json) and not args.nusc:
        raise ValueError("--detection-json / --tracking-json need --nusc DIR (the devkit reads the GT there)")
    protocol.class_set(args.classes)  # fail early on an unknown set
    store_path = resolve_store_path(args.gt)
    store = read_gt_store(store_path)
    preds, n_missing = load_run(args.preds, store, protocol, args.infos, args.allow_missing, args.splat)
    vs = getattr(args, "voxel_size", None)
    if vs is not None and not math.isclose(vs, protocol.grid.voxel_size):
        from guide_bench.fine_gt import at_voxel_size  # noqa: PLC0415

        protocol, store = at_voxel_size(preds, store, protocol, vs)
        print(f"note: scoring at {vs:g} m; {store.meta['fine_gt']}")
    if n_missing:
        print(f"note: {n_missing} of {store.n_samples} samples have no predictions; scored as empty")
    stats = accumulate(store, preds, protocol, progress=not args.no_progress)
    result = compute(stats, protocol)
    boot = None
    if args.bootstrap:
        boot = bootstrap(stats, protocol, args.bootstrap, args.seed, not args.no_progress)
    if preds.model_label == "random weights":
        print("note: these predictions come from a model with random weights (no trained checkpoint)")
    inputs = {"predictions": {"path": str(Path(args.preds).resolve()), "sha256": sha256_file(args.preds),
                              "source": preds.source, **({"model": preds.meta["model"]}
                                                         if preds.model_label else {})},
              "gt_store": {"path": str(store_path.resolve()), "sha256": sha256_file(store_path)}}
    if args.infos:
        inputs["infos"] = {"path": str(Path(args.infos).resolve()), "sha256": sha256_file(args.infos)}
    summary = build_summary(result, protocol, inputs, boot, n_samples_without_predictions=n_missing,
                            eval_time_s=round(time.perf_counter() - t0, 3))
    out = Path(args.out)
    if args.nusc:
        from metrics.nusc_eval import evaluate_prediction_file

        summary.update(evaluate_prediction_file(preds, args.nusc, args.version, args.split, out, protocol,
                                                args.detection_json, args.tracking_json))
        inputs["nusc"] = {"dataroot": str(Path(args.nusc).resolve()), "version": args.version,
                          "split": args.split}
        for key in ("detection_json", "tracking_json"):
            if getattr(args, key):
                path = getattr(args, key)
                inputs["nusc"][key] = {"path": str(Path(path).resolve()), "sha256": sha256_file(path)}
    write_json(out / "metrics_summary.json", summary)
    write_json(out / "metrics_details.json", build_details(result, protocol, store.sample_token))
    print(format_table(result, args.classes, boot))
    if summary.get("detection"):
        d = summary["detection"]
        print(f"  nuScenes detection: mAP {_pct(d['mAP']).strip()}  NDS {_pct(d['NDS']).strip()}")
    if summary.get("tracking"):
        t = summary["tracking"]
        print(f"  nuScenes tracking: AMOTA {_pct(t['AMOTA']).strip()}  IDS {t['IDS']:.0f}")
    print(f"wrote {out / 'metrics_summary.json'} and metrics_details.json "
          f"({time.perf_counter() - t0:.1f} s)")
    return 0


def _pct(x) -> str:
    return "   n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:6.2f}"


def format_table(result, classes: str, boot: dict | None = None) -> str:
    """A short terminal table (x100, as papers print them)."""
    s = result.summary()
    occ_keys = list(s["mAP_occ"])
    lines = [f"guide-bench score: {result.n_samples} samples, protocol {result.protocol_name} (x100)"]
    thr = list(s["mAP"][classes])
    lines.append(f"  {'class set':<10} {'mAP_occ':>8} " + " ".join(f"{'@' + t:>7}" for t in thr))
    for k in [classes] + [k for k in occ_keys if k != classes]:
        ci = ""
        if boot and boot["ci95"].get(f"occupancy.mAP_occ.{k}"):
            lo, hi = boot["ci95"][f"occupancy.mAP_occ.{k}"]
            ci = f"   95% CI [{_pct(lo).strip()}, {_pct(hi).strip()}]"
        lines.append(f"  {k:<10} {_pct(s['mAP_occ'][k]):>8} "
                     + " ".join(f"{_pct(s['mAP'][k][t]):>7}" for t in thr) + ci)
    lines.append("  per class AP@" + "/".join(thr) + ":")
    for c, d in s["AP"].items():
        lines.append(f"    {c:<22}" + " ".join(_pct(v) for v in d.values()))
    mi = s["miou"]
    mkey = next(k for k in mi if k.startswith("mIoU_"))
    lines.append(f"  {mkey} {_pct(mi[mkey]).strip()}   general-obstacle mIoU {_pct(mi['general']).strip()}")
    cr = " ".join(f"{lvl} {_pct(d[next(k for k in d if k.startswith('mAP'))]).strip()} (n={d['n_samples']})"
                  for lvl, d in s["crowding"].items())
    lines.append(f"  crowding mAP@{result.crowding_threshold:g}: {cr}")
    if s["classes_without_gt"]:
        lines.append("  classes without GT (AP n/a, left out of the means): "
                     + ", ".join(s["classes_without_gt"]))
    return "\n".join(lines)
