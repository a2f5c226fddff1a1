"""``guide-bench demo``: the whole chain on the built-in synthetic dataset, in one command."""

from __future__ import annotations

import time
from pathlib import Path

from guide_bench.commands.arguments import at_least

HELP = "the whole chain on the built-in synthetic dataset: synth, build-gt, baselines, score, report"
DESCRIPTION = """\
Runs every stage in this process, as a user would run the commands one by one:

  1. synth      a synthetic nuScenes + Occ3D dataset (version v1.0-trainval, val split)
  2. build-gt   the instance occupancy GT store of the val split
  3. baseline   predictions of the "degraded-gt" baseline (the GT degraded like a detector:
                misses, false positives, box noise, shapes from boxes or perturbed GT voxels,
                quality-correlated scores, velocities and track ids); NOT a model
  4. score      mAP_occ, mIoU, crowding (with scene-bootstrap 95% intervals), nuScenes
                detection and tracking (devkit), and the Occ3D semantic numbers of its
                instances painted over free space (--occ3d)
  5. baseline   the "degraded-gt-semantic" baseline: a directory of Occ3D semantic grids (the
                GT's stuff classes thinned, the degraded-gt instances painted over them)
  6. score      its Occ3D semantic numbers only (--occ3d, no instance GT)
  with the model extra (torch and the shipped checkpoint), the GUIDE rows:
  7. predict    the shipped checkpoint on the val camera images (its Gaussians, and from the
                same pass its boxes voxelised); the longest stage with the next predict
  8-9. score    both
  10. predict   the same network with random weights
  11. score     it
  12. report    tables (markdown, CSV) and plots (stage 7 without the model extra)

A stage whose outputs exist (same preset and seed) is skipped; --force redoes everything.
The numbers measure the baseline on synthetic data: they say nothing about any method.

example:
  guide-bench demo --preset mini --out guide-bench-demo
"""

def add_arguments(parser) -> None:
    parser.add_argument("--preset", default="mini", choices=("tiny", "mini"),
                        help="synthetic dataset size: tiny (12 val samples, 1-2 min) or mini "
                        "(160; on 2 cores ~5 min with the model rows, 45-80 s without torch)")
    parser.add_argument("--out", default="guide-bench-demo",
                        help="output directory (default guide-bench-demo)")
    parser.add_argument("--seed", type=at_least(0), default=0, help="seed of the dataset and the baseline")
    parser.add_argument("--workers", type=at_least(1), default=None,
                        help="processes for synth (default 2, or 1 on a 1-core machine; the dataset's "
                             "bytes do not depend on it) and build-gt (default 1)")
    parser.add_argument("--force", action="store_true", help="redo every stage")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args) -> int:
    from guide_bench.cli import call
    from guide_bench.core.outdir import own_out_dir
    from guide_bench.core.protocol import DEFAULT_PROTOCOL, load_protocol
    from guide_bench.demo import DemoOptions, run_demo

    out = Path(args.out).resolve()
    opts = DemoOptions(preset=args.preset, seed=args.seed, workers=args.workers, force=args.force,
                       progress=not args.no_progress)
    with own_out_dir(out, "demo"):  # one demo per OUT; each stage also owns its own directory
        t0 = time.perf_counter()
        print(f"guide-bench demo: preset {args.preset}, seed {args.seed}, output {out}", flush=True)
        report_dir = run_demo(out, opts, load_protocol(DEFAULT_PROTOCOL), call, _say)
        main_md, semantic_md = ((report_dir / "tables" / f"{t}.md").read_text() for t in ("main", "semantic"))
        print(f"\n{main_md}\n{semantic_md}\ndemo finished in {time.perf_counter() - t0:.1f} s", flush=True)
        print(f"report: {report_dir / 'report.md'}")
    return 0


def _say(line: str) -> None:
    """A stage's progress line, at once (the stages run for minutes)."""
    print(line, flush=True)
