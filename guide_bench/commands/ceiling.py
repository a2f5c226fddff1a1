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

from pathlib import Path

from guide_bench.commands.arguments import int_list, number_in
from guide_bench.core.protocol import DEFAULT_PROTOCOL, load_protocol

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


def run(args) -> int:
    from guide_bench.core.outdir import own_out_dir
    from guide_bench.evaluation.ceiling import CeilingOptions, open_ceiling_gt, run_ceiling
    from reports.ceiling import write_markdown

    gt = open_ceiling_gt(args.gt, load_protocol(args.protocol), args.voxel_size, _say)
    opts = CeilingOptions(representations=tuple(args.repr), ks=tuple(args.k), calibrate=not args.no_calibrate,
                          write_preds=args.write_preds, force=args.force, progress=not args.no_progress)
    out = Path(args.out)
    with own_out_dir(out, "ceiling"):  # one run per OUT
        table = run_ceiling(gt, opts, out, _say)
        print(write_markdown(out / "ceiling.md", table, gt.protocol, gt.voxel_size))
    return 0


def _say(line: str) -> None:
    """A run's line, at once (a run takes minutes on a full split)."""
    print(line, flush=True)
