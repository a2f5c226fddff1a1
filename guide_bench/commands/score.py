"""``guide-bench score``: instance occupancy mAP, foreground mIoU and crowding levels of a prediction file."""

from __future__ import annotations

import json
import logging
import math
import shutil
import threading
import time
from pathlib import Path

from guide_bench.core.fileio import sha256_file
from guide_bench.core.protocol import DEFAULT_PROTOCOL, load_protocol
from guide_bench.formats.gt_store import read_gt_store, resolve_store_path
from guide_bench.formats.predictions import read_predictions

log = logging.getLogger(__name__)

HELP = "score predictions: mAP_occ, foreground mIoU, crowding levels (docs/protocol.md sections 3-5)"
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
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="score the scenes on a Dask cluster: tcp://HOST:PORT, a scheduler file .json, "
                   "or local:N worker processes (docs/cluster.md)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the scores of another run in --out (default: refused; the same "
                        "predictions and GT store may always be scored again)")
    from metrics.ray_eval import add_ray_arguments

    add_ray_arguments(p)
    p.add_argument("--no-analysis", action="store_true",
                   help="skip the error analysis (metrics_analysis.json, per_sample.csv; docs/analysis.md)")
    det = p.add_argument_group("nuScenes detection and tracking (devkit; docs/detection.md)")
    det.add_argument("--nusc", metavar="DIR",
                     help="nuScenes dataroot: also score the boxes of the predictions with the devkit")
    det.add_argument("--version", default="v1.0-trainval", help="nuScenes version (default v1.0-trainval)")
    det.add_argument("--split", default="val", help="devkit split name (default val)")
    det.add_argument("--detection-json", metavar="JSON",
                     help="a nuScenes detection results JSON to evaluate instead of the boxes")
    det.add_argument("--tracking-json", metavar="JSON",
                     help="a nuScenes tracking results JSON to evaluate instead of the boxes")


def load_run(preds_path, store, protocol, infos=None, allow_missing=False, splat=None, grid=None):
    """Read, check and (if Gaussian) materialize one prediction file; returns (preds, n_missing).

    Gaussians are splatted on ``grid`` (default the protocol's; a finer one for --voxel-size)."""
    preds = read_predictions(preds_path, protocol, infos)
    if preds.has_gaussians or (splat is not None and preds.carries_gaussians):
        if splat is None:
            raise ValueError(f"{preds_path}: this prediction carries Gaussians; pass --splat")
        from guide_bench.splat import voxelizer  # noqa: PLC0415 (numba compile only when needed)

        grid = grid or protocol.grid
        preds.materialize(voxelizer(splat, protocol, grid), grid)
    elif splat is not None:
        raise ValueError(f"--splat {splat}: {preds_path} holds voxel predictions, not Gaussians; "
                         "drop --splat")
    n_missing = preds.check_coverage(store.sample_token.tolist(), allow_missing)
    return preds, n_missing


# What `score` writes into --out (the devkit writes the nusc_* directories).
SCORE_FILES = ("metrics_summary.json", "metrics_details.json", "results_nusc_detection.json",
               "results_nusc_tracking.json")
SCORE_DIRS = ("nusc_detection", "nusc_tracking")


def check_out_dir(out: Path, preds_sha256: str, gt_sha256: str, overwrite: bool) -> None:
    """Refuse an --out that holds the finished scores of another run (other predictions or
    another GT store) unless ``overwrite``; the same run may be scored again."""
    path = out / "metrics_summary.json"
    if overwrite or not path.is_file():
        return
    try:
        inputs = json.loads(path.read_text()).get("inputs", {})
    except (OSError, json.JSONDecodeError, AttributeError):
        inputs = {}
    have = (inputs.get("predictions", {}).get("sha256"), inputs.get("gt_store", {}).get("sha256"))
    if have != (preds_sha256, gt_sha256):
        what = "predictions" if have[0] != preds_sha256 else "GT store"
        raise ValueError(f"--out {out} holds the scores of another run (other {what}); "
                         "choose another --out, or --overwrite to replace them")


def clear_scores(out: Path) -> None:
    """Remove what an earlier `score` wrote into ``out`` (the summary first: no half run looks done)."""
    for name in SCORE_FILES:
        (out / name).unlink(missing_ok=True)
    for name in SCORE_DIRS:
        if (out / name).is_dir():
            shutil.rmtree(out / name)


def run(args) -> int:
    from metrics import accumulate, compute
    from metrics.bootstrap import bootstrap
    from metrics.summary import build_details, build_summary, write_json

    t0 = time.perf_counter()
    protocol = base_protocol = load_protocol(args.protocol)
    scheduler = getattr(args, "scheduler", None)
    if scheduler is not None:
        from guide_bench.core.cluster import parse_scheduler

        parse_scheduler(scheduler)  # fail before reading the inputs
    if (args.detection_json or args.tracking_json) and not args.nusc:
        raise ValueError("--detection-json / --tracking-json need --nusc DIR (the devkit reads the GT there)")
    protocol.class_set(args.classes)  # fail early on an unknown set
    if getattr(args, "ray", False) and getattr(args, "voxel_size", None) is not None \
            and not math.isclose(args.voxel_size, protocol.grid.voxel_size):
        raise ValueError("--ray scores the protocol grid only; drop --voxel-size")
    store_path = resolve_store_path(args.gt)
    hashes = _hashes(args.preds, store_path)
    store = read_gt_store(store_path)
    out = Path(args.out)
    preds_sha256, gt_sha256 = hashes.result()
    check_out_dir(out, preds_sha256, gt_sha256, args.overwrite)
    vs = getattr(args, "voxel_size", None)
    fine = vs is not None and not math.isclose(vs, protocol.grid.voxel_size)
    grid = protocol.grid.scaled(vs) if fine else protocol.grid
    preds, n_missing = load_run(args.preds, store, protocol, args.infos, args.allow_missing, args.splat, grid)
    if fine:
        from guide_bench.splat.fine_gt import at_voxel_size  # noqa: PLC0415

        protocol, store = at_voxel_size(preds, store, protocol, vs)
        print(f"note: scoring at {vs:g} m; {store.meta['fine_gt']}")
    if n_missing:
        print(f"note: {n_missing} of {store.n_samples} samples have no predictions; scored as empty")
    analysis = None
    if scheduler is None:
        if not getattr(args, "no_analysis", False) and not fine and not preds.has_gaussians:
            analysis, shared = _analysis_beside(store, preds, protocol)
            stats = accumulate(store, shared, protocol, progress=not args.no_progress)
        else:
            stats = accumulate(store, preds, protocol, progress=not args.no_progress)
    else:
        from guide_bench.commands.score_cluster import accumulate_by_scene

        stats = accumulate_by_scene(store, protocol, preds, store_path, base_protocol, vs, args.splat,
                                    scheduler, progress=not args.no_progress)
    result = compute(stats, protocol)
    boot = None
    if args.bootstrap:
        boot = bootstrap(stats, protocol, args.bootstrap, args.seed, not args.no_progress)
    if preds.model_label == "random weights":
        print("note: these predictions come from a model with random weights (no trained checkpoint)")
    inputs = {"predictions": {"path": str(Path(args.preds).resolve()), "sha256": preds_sha256,
                              "source": preds.source, **({"model": preds.meta["model"]}
                                                         if preds.model_label else {})},
              "gt_store": {"path": str(store_path.resolve()), "sha256": gt_sha256}}
    if args.infos:
        inputs["infos"] = {"path": str(Path(args.infos).resolve()), "sha256": sha256_file(args.infos)}
    summary = build_summary(result, protocol, inputs, boot, n_samples_without_predictions=n_missing,
                            eval_time_s=round(time.perf_counter() - t0, 3))
    clear_scores(out)  # every file of an earlier scoring goes: no directory mixes two runs
    if args.nusc:
        from metrics.nusc_eval import devkit_bars, evaluate_prediction_file

        with devkit_bars(not args.no_progress):
            summary.update(evaluate_prediction_file(preds, args.nusc, args.version, args.split, out, protocol,
                                                    args.detection_json, args.tracking_json))
        inputs["nusc"] = {"dataroot": str(Path(args.nusc).resolve()), "version": args.version,
                          "split": args.split}
        for key in ("detection_json", "tracking_json"):
            if getattr(args, key):
                path = getattr(args, key)
                inputs["nusc"][key] = {"path": str(Path(path).resolve()), "sha256": sha256_file(path)}
    if getattr(args, "ray", False):
        from metrics.ray_eval import score_rays

        summary["ray"], inputs["ray"] = score_rays(args, store, store_path, preds, protocol)
    write_json(out / "metrics_summary.json", summary)
    write_json(out / "metrics_details.json", build_details(result, protocol, store.sample_token))
    if not getattr(args, "no_analysis", False):
        _write_analysis(store, preds, stats, protocol, out, not args.no_progress, analysis)
    print(format_table(result, args.classes, boot))
    if summary.get("detection"):
        d = summary["detection"]
        print(f"  nuScenes detection: mAP {_pct(d['mAP']).strip()}  NDS {_pct(d['NDS']).strip()}")
    if summary.get("tracking"):
        t = summary["tracking"]
        print(f"  nuScenes tracking: AMOTA {_pct(t['AMOTA']).strip()}  IDS {t['IDS']:.0f}")
    if summary.get("ray"):
        from metrics.ray_eval import format_ray

        print(format_ray(summary["ray"]))
    print(f"wrote {out / 'metrics_summary.json'} and metrics_details.json "
          f"({time.perf_counter() - t0:.1f} s)")
    return 0


class _OnThread:
    """``fn(*args)`` on a daemon thread (Ctrl-C in the main thread ends the process without
    waiting for it); ``result()`` joins it and re-raises what it raised."""

    def __init__(self, name: str, fn, *args):
        self._result = self._error = None

        def work():
            try:
                self._result = fn(*args)
            except BaseException as e:  # re-raised in the main thread by result()
                self._error = e

        self._thread = threading.Thread(target=work, name=name, daemon=True)
        self._thread.start()

    def result(self):
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._result


def _hashes(*paths) -> _OnThread:
    """sha256 of the input files, computed while the GT store is read (hashlib frees the GIL)."""
    return _OnThread("sha256", lambda: tuple(sha256_file(p) for p in paths))


class _SharedDecode:
    """``get`` for two passes over the same samples on two threads: a sample decoded and
    validated by one pass is handed to the other instead of being decoded again. Each token
    is asked for exactly twice; the memo holds what one pass is ahead of the other."""

    def __init__(self, preds):
        self._preds, self._memo, self._lock = preds, {}, threading.Lock()

    def get(self, token: str):
        with self._lock:
            if token in self._memo:
                return self._memo.pop(token)
        pred = self._preds.get(token)
        with self._lock:
            if token in self._memo:  # both decoded it at once: the other one's copy goes
                del self._memo[token]
            else:
                self._memo[token] = pred
        return pred


def _analysis_beside(store, preds, protocol) -> tuple[_OnThread, _SharedDecode]:
    """The analysis pass (and the numbers that need it alone) on a second thread while the
    scoring pass runs; both kernels release the GIL, so on 2 cores the two passes take about
    the time of one. Returns the thread and the ``get`` the scoring pass should use.
    Only for voxel predictions on the protocol grid: a Gaussian file would splat on both threads."""
    from metrics.analysis import accumulate_analysis
    from metrics.analysis_output import analysis_numbers

    shared = _SharedDecode(preds)

    def work():
        a = accumulate_analysis(store, shared, protocol)
        return a, analysis_numbers(a, protocol, parallel=True)

    return _OnThread("analysis", work), shared


def _write_analysis(store, preds, stats, protocol, out: Path, progress: bool, beside=None) -> None:
    """Error types, breakdowns by GT property and per-sample results (docs/analysis.md)."""
    from metrics.analysis import accumulate_analysis
    from metrics.analysis_output import build_analysis, write_analysis

    if beside is not None:
        a, numbers = beside.result()
    else:
        a = accumulate_analysis(store, preds, protocol, samples=stats.sample_index, progress=progress)
        numbers = None
    write_analysis(out, *build_analysis(stats, a, protocol, store.sample_token, numbers))


def _pct(x) -> str:
    return "   n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:6.2f}"


def format_table(result, classes: str, boot: dict | None = None) -> str:
    """A short terminal table (x100, as papers print them)."""
    from metrics import schema  # noqa: PLC0415

    s = result.summary()
    occ_keys = list(s["mAP_occ"])
    lines = [f"guide-bench score: {result.n_samples} samples, protocol {result.protocol_name} (x100)"]
    thr = list(s["mAP"][classes])
    lines.append(f"  {'class set':<10} {'mAP_occ':>8} " + " ".join(f"{'@' + t:>7}" for t in thr))
    for k in [classes] + [k for k in occ_keys if k != classes]:
        ci = ""
        if boot and boot["ci95"].get(schema.key(schema.map_occ_path(k))):
            lo, hi = boot["ci95"][schema.key(schema.map_occ_path(k))]
            ci = f"   95% CI [{_pct(lo).strip()}, {_pct(hi).strip()}]"
        lines.append(f"  {k:<10} {_pct(s['mAP_occ'][k]):>8} "
                     + " ".join(f"{_pct(s['mAP'][k][t]):>7}" for t in thr) + ci)
    lines.append("  per class AP@" + "/".join(thr) + ":")
    for c, d in s["AP"].items():
        lines.append(f"    {c:<22}" + " ".join(_pct(v) for v in d.values()))
    mi = s["miou"]
    mkey = next(k for k in result.miou if k != schema.GENERAL_MIOU)
    lines.append(f"  {mkey} {_pct(mi[mkey]).strip()}   general-obstacle mIoU "
                 f"{_pct(mi[schema.GENERAL_MIOU]).strip()}")
    ckey = schema.crowding_map_name(result.crowding_threshold)
    cr = " ".join(f"{lvl} {_pct(d[ckey]).strip()} (n={d['n_samples']})" for lvl, d in s["crowding"].items())
    lines.append(f"  crowding mAP@{result.crowding_threshold:g}: {cr}")
    if s["classes_without_gt"]:
        lines.append("  classes without GT (AP n/a, left out of the means): "
                     + ", ".join(s["classes_without_gt"]))
    return "\n".join(lines)
