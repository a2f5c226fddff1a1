"""What the demo runs and where: its stage names, its output layout, its model rows."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from guide_bench.baseline import NAME as RUN_NAME
from guide_bench.baseline_semantic import NAME as SEMANTIC_RUN

# the synthetic dataset's nuScenes version, and the split every stage reads
VERSION, SPLIT = "v1.0-trainval", "val"

# the model rows: (run, run of the same pass voxelised from its boxes or None)
MODEL_RUNS = (("guide-tiny-synth", "guide-tiny-synth-boxes"), ("guide-untrained", None))


def stage_names(model: bool) -> list[str]:
    """The demo's stages in order (with the model rows when ``model``)."""
    names = ["synth", "build-gt", "baseline", "score", f"baseline:{SEMANTIC_RUN}", f"score:{SEMANTIC_RUN}"]
    for run, boxes in MODEL_RUNS if model else ():
        names += [f"predict:{run}", f"score:{run}", *([f"score:{boxes}"] if boxes else [])]
    return [*names, "report"]


@dataclass(frozen=True)
class DemoOptions:
    """What the user chose (``guide-bench demo``'s options)."""

    preset: str  # synthetic dataset size: tiny or mini
    seed: int  # of the dataset, the baselines and the bootstrap
    workers: int | None  # processes for synth and build-gt; None: their defaults
    force: bool  # redo every stage
    progress: bool  # progress bars


@dataclass(frozen=True)
class Layout:
    """The demo's output directory: what each stage writes and the next one reads."""

    out: Path
    data: Path  # the synthetic dataset
    gts: Path  # its Occ3D gts tree: every score gets the semantic numbers from it
    gt: Path  # build-gt's output directory
    store: Path  # the GT store of the val split
    run_dir: Path  # the degraded-gt run
    preds: Path
    sem_dir: Path  # the degraded-gt-semantic run
    sem_preds: Path  # its directory of semantic grids
    report: Path

    @classmethod
    def under(cls, out: Path) -> Layout:
        data, gt, runs = out / "dataset", out / "gt", out / "runs"
        return cls(out=out, data=data, gts=data / "gts", gt=gt, store=gt / f"gt_store_{SPLIT}.npz",
                   run_dir=runs / RUN_NAME, preds=runs / RUN_NAME / "predictions.pkl",
                   sem_dir=runs / SEMANTIC_RUN, sem_preds=runs / SEMANTIC_RUN / "predictions",
                   report=out / "report")


class ModelRun(NamedTuple):
    """One model row: its run directory, predict's weights arguments, and the run directory of the
    same forward pass voxelised from its boxes (or None)."""

    dir: Path
    weights: list[str]
    boxes: Path | None


def model_runs(out: Path) -> list[ModelRun]:
    """The model rows: the shipped checkpoint with its Gaussians and, from the same forward pass,
    its boxes; the untrained network (same config)."""
    from guide_bench.model.weights import SHIPPED_CONFIG, default_checkpoint  # noqa: PLC0415

    ck = str(default_checkpoint())
    runs = out / "runs"
    weights = (["--checkpoint", ck], ["--random-weights", "--config", SHIPPED_CONFIG])
    return [ModelRun(runs / run, w, runs / boxes if boxes else None)
            for (run, boxes), w in zip(MODEL_RUNS, weights)]
