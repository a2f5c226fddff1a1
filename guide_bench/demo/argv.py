"""The guide-bench commands the demo runs, as the argument lists a user would type."""

from __future__ import annotations

from pathlib import Path

from guide_bench.demo.plan import SPLIT, VERSION, DemoOptions, Layout, ModelRun

BOOTSTRAP = 100  # scene resamples for the 95% intervals of the occupancy numbers


def _progress(opts: DemoOptions) -> list[str]:
    return [] if opts.progress else ["--no-progress"]


def _dataset(lay: Layout) -> list[str]:
    return ["--nusc", str(lay.data), "--version", VERSION, "--split", SPLIT]


def build_gt(lay: Layout, opts: DemoOptions) -> list[str]:
    workers = [] if opts.workers is None else ["--workers", str(opts.workers)]
    return ["build-gt", "--nusc", str(lay.data), "--version", VERSION, "--occ3d", str(lay.gts),
            "--split", SPLIT, "--out", str(lay.gt), *workers, *_progress(opts)]


def score(lay: Layout, opts: DemoOptions, preds: Path, out: Path) -> list[str]:
    """Every family of an instance run: occupancy with bootstrap intervals, nuScenes detection and
    tracking, Occ3D semantic."""
    return ["score", str(preds), "--gt", str(lay.store), "--occ3d", str(lay.gts), "--out", str(out),
            *_dataset(lay), "--bootstrap", str(BOOTSTRAP), "--seed", str(opts.seed), "--overwrite",
            *_progress(opts)]


def score_semantic(lay: Layout, opts: DemoOptions) -> list[str]:
    """The semantic baseline's grids: Occ3D numbers only (no instances)."""
    return ["score", str(lay.sem_preds), "--gt", str(lay.store), "--occ3d", str(lay.gts),
            "--out", str(lay.sem_dir), "--overwrite", *_progress(opts)]


def predict(lay: Layout, opts: DemoOptions, run: ModelRun) -> list[str]:
    """A model row's predictions and, from the same forward pass, its boxes voxelised."""
    boxes = ["--boxes-out", str(run.boxes / "predictions.pkl")] if run.boxes else []
    return ["predict", *run.weights, *_dataset(lay), "--out", str(run.dir / "predictions.pkl"), *boxes,
            *_progress(opts)]
