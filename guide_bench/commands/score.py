"""``guide-bench score``: instance occupancy mAP, foreground mIoU and crowding levels of a prediction file."""

from __future__ import annotations

import logging
import time
from pathlib import Path

from guide_bench.commands.arguments import at_least, number_in
from guide_bench.core.errors import UserError
from guide_bench.core.protocol import DEFAULT_PROTOCOL, load_protocol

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
    p.add_argument("--gt", help="GT store file, or the directory holding it (--split picks one of several); "
                   "needed for the instance metrics")
    p.add_argument("--occ3d", metavar="DIR", help="the Occ3D gts tree <scene>/<token>/labels.npz: the Occ3D "
                   "semantic metrics (mIoU, geometry IoU, F-score; docs/occ3d_metrics.md)")
    p.add_argument("--mask", default="camera", choices=("camera", "lidar", "both", "none"),
                   help="visibility mask of the semantic metrics (default camera, as Occ3D evaluates)")
    p.add_argument("--pred-key", metavar="K", help="npz key of the semantic grid in a prediction directory "
                   "(default: pred, arr_0 or semantics, found automatically)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--protocol", default=DEFAULT_PROTOCOL, help="protocol name or JSON path")
    p.add_argument("--classes", default="10", help="class set of the headline row printed (10, 8, general)")
    p.add_argument("--infos", help="mmdet3d infos .pkl (needed for the released GUIDE dump)")
    p.add_argument("--allow-missing", action="store_true",
                   help="score samples of the split that have no predictions as empty")
    p.add_argument("--bootstrap", type=at_least(2, or_zero=True), default=0, metavar="N",
                   help="95%% confidence intervals from N scene resamples")
    p.add_argument("--seed", type=at_least(0), default=0, help="bootstrap seed")
    p.add_argument("--splat", help="voxelize Gaussian predictions with this registered splat convention")
    p.add_argument("--voxel-size", type=number_in(0, lo_open=True), default=None,
                   help="score Gaussian predictions on a finer grid (0.2, 0.1 m); the GT is the 0.4 m GT "
                        "with each voxel split into its sub-voxels (docs/splat.md)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="score the scenes on a Dask cluster: tcp://HOST:PORT, a scheduler file .json, "
                   "or local:N worker processes (docs/cluster.md)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the scores of another run in --out (default: refused; the same "
                        "predictions and GT store may always be scored again)")
    _add_ray_arguments(p)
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


def _add_ray_arguments(p) -> None:
    ray = p.add_argument_group("SparseOcc's RayIoU / RayPQ (docs/ray_metrics.md)")
    ray.add_argument("--ray", action="store_true", help="also compute RayIoU (and RayPQ with instance GT)")
    ray.add_argument("--ray-gt", metavar="DIR",
                     help="labels.npz tree <scene>/<sample_token>/labels.npz: a `build-gt --convention "
                          "sparseocc` output (RayIoU and RayPQ) or the Occ3D gts (RayIoU); default: the GT "
                          "store's directory when it was built in the sparseocc convention")
    ray.add_argument("--ray-preds", metavar="DIR",
                     help="SparseOcc-format predictions <sample_token>.npz (pred, optional pano_inst) "
                          "instead of PREDS' instances")
    ray.add_argument("--ray-background", metavar="DIR",
                     help="SparseOcc-format folder whose `pred` semantics lie under PREDS' painted instances")
    ray.add_argument("--ray-origins", metavar="PKL|DIR",
                     help="keyframe poses: an infos .pkl or a nuScenes dataroot "
                          "(default: --infos, else --nusc)")


def _path(x) -> Path | None:
    return None if x is None else Path(x)


def options(args):
    """The evaluation these arguments ask for (nothing is read here)."""
    from guide_bench.evaluation import EvalOptions, NuscOptions, RayOptions

    nusc = ray = None
    if args.nusc:
        nusc = NuscOptions(Path(args.nusc), args.version, args.split, _path(args.detection_json),
                           _path(args.tracking_json))
    elif args.detection_json or args.tracking_json:
        raise UserError("--detection-json / --tracking-json need --nusc DIR (the devkit reads the GT there)")
    if args.ray:
        ray = RayOptions(_path(args.ray_gt), _path(args.ray_preds), _path(args.ray_background),
                         _path(args.ray_origins))
    elif args.ray_gt or args.ray_preds or args.ray_background or args.ray_origins:
        raise UserError("--ray-gt / --ray-preds / --ray-background / --ray-origins need --ray")
    return EvalOptions(
        preds=Path(args.preds), protocol=load_protocol(args.protocol), gt=_path(args.gt),
        gt_split=args.split, occ3d=_path(args.occ3d),
        infos=_path(args.infos), allow_missing=args.allow_missing, splat=args.splat,
        voxel_size=args.voxel_size, pred_key=args.pred_key, mask=args.mask, analysis=not args.no_analysis,
        bootstrap=args.bootstrap, seed=args.seed, nusc=nusc, ray=ray, scheduler=args.scheduler,
        progress=not args.no_progress, classes=args.classes)


def run(args) -> int:
    from guide_bench.evaluation import save
    from reports.console import format_run

    t0 = time.perf_counter()
    out = Path(args.out)
    ev = save(options(args), out, args.overwrite)
    for note in ev.notes:
        print(f"note: {note}")
    print(format_run(ev.summary, ev.occupancy, args.classes, ev.bootstrap))
    print(f"wrote {out / 'metrics_summary.json'} and its companions ({time.perf_counter() - t0:.1f} s)")
    return 0
