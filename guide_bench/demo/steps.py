"""The demo's stages that call the library directly (no command does them): the synthetic
dataset, the two baselines and the report. Each imports its engine when it runs, so a stage
skipped on a rerun loads nothing."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from guide_bench.baseline import NAME as RUN_NAME
from guide_bench.demo.plan import Layout

# The demo's camera images: the shipped checkpoint's input scale (it resizes to 256 wide and crops
# to 128 rows; its training images were 320x180, resized the same way), for a shorter synth.
CAMERA_SIZE = (256, 144)


def make_dataset(lay: Layout, protocol, preset: str, seed: int, workers: int | None, progress: bool,
                 model: bool) -> None:
    """The synthetic dataset; camera images (at the size the shipped model was trained on) only
    for the model rows: without them the chain scores occupancy labels only (no images or sweeps:
    short). ``workers`` None: 2, or 1 on a 1-core machine (the dataset's bytes do not depend on it)."""
    from guide_bench.synth import generate

    sensors = {"camera_size": CAMERA_SIZE} if model else {"sensor_files": False}
    generate(lay.data, protocol, preset, seed=seed, workers=workers or min(2, os.cpu_count() or 1),
             progress=progress, **sensors)


def make_baseline(lay: Layout, protocol, seed: int) -> None:
    """The degraded-gt baseline's predictions of the GT store."""
    from guide_bench.baseline import write_baseline
    from guide_bench.formats.gt_store import read_gt_store

    write_baseline(read_gt_store(lay.store), lay.preds, protocol, seed=seed)


def make_semantic_baseline(lay: Layout, protocol, seed: int) -> None:
    """The degraded-gt-semantic baseline's grids, replacing any earlier ones."""
    from guide_bench.baseline_semantic import write_semantic_baseline
    from guide_bench.formats.gt_store import read_gt_store

    if lay.sem_preds.exists():  # no grid of an earlier seed may stay among the new ones
        shutil.rmtree(lay.sem_preds)
    write_semantic_baseline(read_gt_store(lay.store), lay.gts, lay.sem_preds, protocol, seed=seed)


def make_report(lay: Layout, protocol, model_dirs: list[Path]) -> None:
    """Tables and plots of the baselines and ``model_dirs``, with the paper's rows, the BEV of a
    sample and of the degraded-gt run's worst samples."""
    from guide_bench.formats.gt_store import read_gt_store
    from guide_bench.formats.predictions import read_predictions
    from reports.analysis import worst_tokens
    from reports.report import bev_sample_from, write_report

    store, predictions = read_gt_store(lay.store), read_predictions(lay.preds, protocol)
    bev = bev_sample_from(store, predictions, protocol, source=RUN_NAME)
    worst = [bev_sample_from(store, predictions, protocol, tok, source=RUN_NAME)
             for tok in worst_tokens(lay.run_dir)]
    write_report([lay.run_dir, lay.sem_dir, *model_dirs], lay.report, protocol, paper_rows=True, bev=bev,
                 worst_bevs=worst)
