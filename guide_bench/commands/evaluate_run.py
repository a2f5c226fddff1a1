"""``guide-bench evaluate-run``: score the checkpoints of a training run on held-out scenes
(``predict`` + ``score`` for each)."""

from __future__ import annotations

from pathlib import Path

from guide_bench.commands.arguments import at_least

HELP = "predict + score every checkpoint of a training run on held-out scenes (model extra)"
DESCRIPTION = """\
For every checkpoint of RUN_DIR/checkpoints not yet evaluated: predict on the split (val by
default), score it (mAP_occ with scene-bootstrap intervals, nuScenes detection), and append a
row to RUN_DIR/eval_log.csv (step, detection mAP / NDS, mAP_occ^10 and its interval, car AP_occ
at IoU 0.1). --watch keeps polling for new checkpoints until the run's last step. An evaluated
checkpoint gets a file named `keep`, so the trainer does not delete it.

example:
  guide-bench evaluate-run RUN --nusc D --gt D/gt --split val --watch
"""


def add_arguments(parser) -> None:
    parser.add_argument("run", type=Path, help="training run directory (holds checkpoints/)")
    parser.add_argument("--nusc", required=True, help="nuScenes(-like) root of the held-out scenes")
    parser.add_argument("--gt", required=True, help="build-gt output of that split")
    parser.add_argument("--split", default="val", help="split to evaluate on (default val)")
    parser.add_argument("--watch", action="store_true", help="keep polling until the run's last step")
    parser.add_argument("--boxes", action="store_true", help="also score --voxels-from boxes")
    parser.add_argument("--bootstrap", type=at_least(2, or_zero=True), default=100,
                        help="bootstrap resamples (default 100; 0: none)")
    parser.add_argument("--every", type=at_least(1), default=1,
                        help="only checkpoints whose step is a multiple of N")


def run(args) -> int:
    if not (args.run / "checkpoints").is_dir():
        raise FileNotFoundError(f"{args.run}: no checkpoints/ directory (not a training run)")
    from guide_bench.cli import run as run_command
    from guide_bench.model.evaluate_run import evaluate_run

    vf = ("gaussians", "boxes") if args.boxes else ("gaussians",)
    evaluate_run(args.run, args.nusc, args.gt, run_command, args.split, args.watch, vf, args.bootstrap,
                 every=args.every)
    print(f"evaluated {args.run}: {args.run / 'eval_log.csv'}")
    return 0
