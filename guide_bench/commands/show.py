"""``guide-bench show``: the bird's-eye view of one sample of a scored run, by outcome."""

from __future__ import annotations

from pathlib import Path

from guide_bench.commands.arguments import number_in
from guide_bench.core.errors import UserError

HELP = "draw one sample of a scored run: voxels by outcome (TP, FP, missed GT), from above and the side"
DESCRIPTION = """\
Draw one sample of a run scored by `guide-bench score`: every voxel column coloured by its
outcome at one IoU threshold (true positive, false positive, missed GT voxel; matched as the
metric matches), GT instances outlined, each instance labelled with class, score and IoU,
distance rings, the ego and the columns no camera sees; beside it the side view (x-z) of the
same outcomes, where a prediction floating above or sunk below its GT shows. A run scored with
--occ3d gets a third panel (the Occ3D gts tree the summary records, or --occ3d DIR):
per column correct class, wrong class, missed or false occupied, the classes present with
their counts. --nusc DIR (the dataset root) adds the six cameras with the GT and predicted
boxes and the voxels by outcome projected. The GT store and the prediction file are the ones
the run was scored on (metrics_summary.json records them) unless --gt and --predictions are
given. --sample worst:K draws the run's K worst samples into the folder --out.

examples:
  guide-bench show runs/mine --sample 12 --out sample12.png
  guide-bench show runs/mine --sample worst:5 --out runs/mine/worst
  guide-bench show runs/mine --sample 3 --occ3d data/gts --out sample3.png
"""


def add_arguments(p) -> None:
    p.add_argument("run", metavar="RUN_DIR", help="a directory written by `guide-bench score`")
    p.add_argument("--sample", required=True,
                   help="a sample token, a position in the GT store, or worst:K (the run's K worst samples)")
    p.add_argument("--out", required=True, help="PNG file (a folder for worst:K)")
    p.add_argument("--gt", help="GT store file or directory (default: the one the run was scored on)")
    p.add_argument("--predictions", help="prediction file (default: the one the run was scored on)")
    p.add_argument("--occ3d", help="the Occ3D gts tree the run was scored on with --occ3d (adds the semantic "
                   "panel)")
    p.add_argument("--nusc", help="the nuScenes root with the camera images (samples/CAM_*): adds the six "
                   "cameras with the GT and predicted boxes and the voxels by outcome projected")
    p.add_argument("--iou", type=number_in(0, 1, hi_open=True), default=None,
                   help="IoU threshold of the matching (default: the protocol's crowding threshold, 0.1)")


def run(args) -> int:
    from guide_bench import results
    from reports import plots
    from reports import show as show_mod

    res = results.load(args.run)
    r = res.runs[0]
    if args.sample.startswith("worst:"):
        k = args.sample[len("worst:"):]
        if not k.isdigit() or int(k) < 1:
            raise UserError(f"--sample {args.sample}: worst:K needs a count K >= 1")
        tokens = res.worst_samples()["sample"].tolist()[: int(k)]
        outs = [Path(args.out) / f"worst_{i}_{t}.png" for i, t in enumerate(tokens, 1)]
    else:
        tokens, outs = [args.sample], [Path(args.out)]
    recorded = ((r.summary.get("inputs") or {}).get("occ3d") or {}).get("path")
    if "semantic" in r.summary and args.occ3d is None and not (recorded and Path(recorded).is_dir()):
        print(f"{r.path}: the run has semantic numbers; pass --occ3d DIR for the semantic panel")
    loaded = show_mod.iter_samples(r.path, r.summary, tokens, args.gt, args.predictions, args.iou, args.occ3d,
                                   args.nusc)
    for (view, sem, _, row), out in zip(loaded, outs):
        fig, n, sn = show_mod.figure(view, r.name, row, sem)
        plots.save_figure(fig, out, crop=False)
        line = (f"{out}: sample {view.token}, {n['tp']} TP, {n['fp']} FP, {n['fn']} missed at IoU > "
                f"{view.match.threshold:g}")
        if sn is not None:
            line += f"; semantic mIoU {100 * sn['mIoU_sample']:.1f} over {sn['n_voxels']} scored voxels"
        print(line)
    return 0
