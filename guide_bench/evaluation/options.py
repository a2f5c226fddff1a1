"""What an evaluation is asked to do: plain typed options, checked before any sample is read.

Commands turn their arguments into these (guide_bench/commands/score.py); nothing below the
commands sees argparse. ``check`` refuses every combination the run would refuse later, so a
refused run does no work and writes nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from guide_bench.core.errors import UserError
from guide_bench.core.protocol import Protocol

MASKS = ("camera", "lidar", "both", "none")


@dataclass(frozen=True)
class NuscOptions:
    """nuScenes detection and tracking through the devkit (docs/detection.md)."""

    dataroot: Path
    version: str = "v1.0-trainval"
    split: str = "val"
    detection_json: Path | None = None
    tracking_json: Path | None = None


@dataclass(frozen=True)
class RayOptions:
    """SparseOcc's RayIoU / RayPQ (docs/ray_metrics.md). ``gt``: a labels.npz tree (default:
    the GT store's directory when built in the sparseocc convention, else the Occ3D tree);
    ``preds``: a SparseOcc-format folder instead of PREDS; ``background``: semantics under PREDS'
    painted instances; ``origins``: infos .pkl or nuScenes dataroot (default --infos, --nusc)."""

    gt: Path | None = None
    preds: Path | None = None
    background: Path | None = None
    origins: Path | None = None


@dataclass(frozen=True)
class EvalOptions:
    """One evaluation. ``preds``: a prediction file (guide-bench .pkl, the GUIDE dump with
    ``infos``) or a directory of per-sample semantic grids. ``gt``: the GT store (instance
    metrics); ``occ3d``: the Occ3D gts tree (semantic metrics). At least one of the two."""

    preds: Path
    protocol: Protocol
    gt: Path | None = None
    gt_split: str | None = None  # which store of a directory holding several
    occ3d: Path | None = None
    infos: Path | None = None
    allow_missing: bool = False
    splat: str | None = None
    voxel_size: float | None = None
    pred_key: str | None = None
    mask: str = "camera"
    analysis: bool = True
    bootstrap: int = 0
    seed: int = 0
    nusc: NuscOptions | None = None
    ray: RayOptions | None = None
    scheduler: str | None = None
    progress: bool = True
    threads: int | None = None
    classes: str = "10"
    extra: dict = field(default_factory=dict)

    @property
    def fine(self) -> bool:
        """Scored on a finer grid than the protocol's (``--voxel-size``)."""
        vs = self.voxel_size
        return vs is not None and not math.isclose(vs, self.protocol.grid.voxel_size)

    @property
    def semantic_preds(self) -> bool:
        """PREDS is a directory of semantic grids (no instance prediction file)."""
        return Path(self.preds).is_dir()


def check(o: EvalOptions) -> None:
    """Every refusal that does not need to read a sample, in the order a user fixes them."""
    p = o.protocol
    if not Path(o.preds).exists():
        raise FileNotFoundError(f"{o.preds}: no such prediction file or directory")
    if o.semantic_preds:
        _check_semantic_run(o)
    if o.gt is None and o.occ3d is None:
        raise UserError("nothing to score against: pass --gt GT_STORE (instance metrics) and/or "
                        "--occ3d DIR (the Occ3D gts tree: semantic metrics)")
    p.class_set(o.classes)  # an unknown class set fails here
    if o.mask not in MASKS:
        raise UserError(f"--mask {o.mask!r}: expected one of {', '.join(MASKS)}")
    if o.bootstrap < 0:
        raise UserError(f"--bootstrap {o.bootstrap}: expected 0 (none) or a number of replicates >= 2")
    if o.bootstrap == 1:
        raise UserError("--bootstrap 1: a 95% interval needs at least 2 replicates")
    if o.voxel_size is not None and not (o.voxel_size > 0):
        raise UserError(f"--voxel-size {o.voxel_size}: expected a positive size in metres")
    if o.threads is not None and o.threads < 1:
        raise UserError(f"--threads {o.threads}: expected at least 1")
    if o.occ3d is not None:
        if not Path(o.occ3d).is_dir():
            raise UserError(f"--occ3d {o.occ3d}: no such directory (the Occ3D gts tree)")
        if o.fine:
            raise UserError("--occ3d scores the protocol grid only; drop --voxel-size")
    if o.analysis and o.gt is not None and not o.fine and not p.occupancy_map.tp_iou_strictly_greater:
        raise UserError(f"protocol {p.name}: the error analysis implements the strict IoU > t rule only "
                        "(tp_iou_strictly_greater: true); pass --no-analysis to score without it")
    if o.nusc is not None:
        n = o.nusc
        if not (Path(n.dataroot) / n.version / "sample.json").is_file():
            raise UserError(f"{Path(n.dataroot) / n.version}/sample.json not found: --nusc must be the "
                            f"nuScenes root that holds the {n.version}/ tables")
        for path in (n.detection_json, n.tracking_json):
            if path is not None and not Path(path).is_file():
                raise UserError(f"{path}: no such results JSON")
    if o.ray is not None:
        _check_ray(o)
    if o.scheduler is not None:
        from guide_bench.core.cluster import parse_scheduler

        parse_scheduler(o.scheduler)


def _check_semantic_run(o: EvalOptions) -> None:
    if o.occ3d is None and o.ray is None:
        raise UserError(f"{o.preds} is a directory of semantic grids: pass --occ3d DIR (the Occ3D gts "
                        "tree) to score them")
    if o.splat or o.fine:
        raise UserError(f"{o.preds} holds semantic grids: --splat / --voxel-size are for Gaussian "
                        "prediction files")
    if o.infos is not None:
        raise UserError(f"{o.preds} is a directory of semantic grids: --infos is for the GUIDE dump")
    if o.nusc is not None and o.nusc.detection_json is None and o.nusc.tracking_json is None:
        raise UserError(f"--nusc: {o.preds} holds no boxes; pass --detection-json / --tracking-json, "
                        "or drop --nusc")


def _check_ray(o: EvalOptions) -> None:
    r = o.ray
    if o.fine:
        raise UserError("--ray scores the protocol grid only; drop --voxel-size")
    if r.preds is not None and r.background is not None:
        raise UserError("--ray-preds and --ray-background exclude each other")
    for name, path in (("--ray-gt", r.gt), ("--ray-preds", r.preds), ("--ray-background", r.background)):
        if path is not None and not Path(path).is_dir():
            raise UserError(f"{name} {path}: no such directory")
    origins = r.origins or o.infos or (o.nusc.dataroot if o.nusc else None)
    if origins is None:
        raise UserError("--ray needs the keyframe poses: --ray-origins (infos .pkl or nuScenes dataroot), "
                        "--infos or --nusc")
    if not Path(origins).exists():
        raise UserError(f"ray origins: {origins} does not exist (an infos .pkl or a nuScenes dataroot)")
    if r.gt is None and o.gt is None and o.occ3d is None:
        raise UserError("--ray needs a GT tree: --ray-gt DIR, --occ3d DIR, or a sparseocc GT store")
