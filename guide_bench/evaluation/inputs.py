"""The inputs of one evaluation, opened and checked before the first sample: the GT store, the
prediction file (Gaussians bound to their splat), the grid trees, the keyframe poses, and the
list of samples the walk visits.

``Inputs.sample(i)`` builds the ``EvalSample`` of the i-th sample: the prediction entry is
decoded (and splatted) once there, and the grids every family may read are registered as
loaders that run at most once per sample (metrics/sample.py).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.fileio import sha256_file
from guide_bench.evaluation.options import EvalOptions
from metrics.sample import EvalSample

log = logging.getLogger(__name__)


@dataclass
class Inputs:
    """Everything the walk reads. ``tokens``/``scenes``: the evaluated samples in order; with a GT
    store they are the store's and a sample's position is its store position."""

    options: EvalOptions
    protocol: object  # the scoring protocol (at --voxel-size for a finer grid)
    base_protocol: object  # the GT store's (what workers rebuild from)
    tokens: list[str]
    scenes: list[str]
    store: object | None = None
    store_path: Path | None = None
    preds: object | None = None  # a PredictionFile (instances), or None
    semantic_preds: object | None = None  # a directory of semantic grids, or None
    n_missing: int = 0
    hashes: dict = field(default_factory=dict)
    loaders: dict = field(default_factory=dict)  # grid name -> (sample -> tuple)
    poses: object | None = None
    occ3d: object | None = None  # the Occ3D gts tree (--occ3d)
    panoptic_gt: Path | None = None  # the GT tree with instances voxel PQ reads, if it runs
    notes: list[str] = field(default_factory=list)
    nusc: object | None = None  # the devkit's NuScenes tables (--nusc)
    ray_kind: str = ""  # what the ray metrics' prediction grids are (recorded in the summary)

    @property
    def n_samples(self) -> int:
        return len(self.tokens)

    @property
    def has_gaussians(self) -> bool:
        return self.preds is not None and self.preds.has_gaussians

    def sample(self, i: int, want_boxes: bool = False) -> EvalSample:
        """The i-th sample with its prediction decoded once (its boxes too if ``want_boxes``)."""
        token, scene = self.tokens[i], self.scenes[i]
        pred = det = None
        if self.preds is not None:
            pred = self.preds.get(token)
            if want_boxes:
                det = self.preds.detections(token)
        return EvalSample(i, token, scene, pred, det, self.loaders)


def open_inputs(o: EvalOptions, devkit: bool = True) -> Inputs:
    """Open and check every input; raises UserError before any sample is scored. ``devkit``:
    also load the nuScenes tables of ``--nusc`` (a cluster worker does not need them)."""
    from guide_bench.formats.gt_store import read_gt_store, resolve_store_path

    store = store_path = None
    store_path = resolve_store_path(o.gt, o.gt_split) if o.gt is not None else None
    files = {"gt_store": store_path, "predictions": None if o.semantic_preds else Path(o.preds)}
    hashes = _hash_beside({k: p for k, p in files.items() if p is not None})
    if store_path is not None:
        store = read_gt_store(store_path)
    if o.semantic_preds:
        inputs = _semantic_inputs(o, store, store_path)
    else:
        inputs = _instance_inputs(o, store, store_path)
    inputs.hashes.update(hashes.result())
    if o.nusc is not None and devkit:
        _open_nusc(inputs)
    if o.occ3d is not None:
        _open_occ3d(inputs)
    if inputs.preds is not None and not o.fine:
        background = None
        if o.ray is not None and o.ray.background is not None:
            from metrics.ray_eval import SparseOccPredictions, ray_config

            background = SparseOccPredictions(o.ray.background, ray_config(inputs.protocol))
        _paint_instances(inputs, background)
    if o.ray is not None:
        _open_rays(inputs)
    if o.occ3d is not None:
        _open_panoptic(inputs)
    return inputs


def _open_panoptic(inputs: Inputs) -> None:
    """Voxel PQ runs beside the semantic metrics when a GT tree with instances is at hand (a
    sparseocc GT store's directory, or a sparseocc --ray-gt) and the predictions carry instances."""
    from metrics.ray_eval import GTSource, ray_config

    o, store = inputs.options, inputs.store
    candidates = []
    if store is not None and store.meta.get("convention") == "sparseocc":
        candidates.append(inputs.store_path.parent)
    if o.ray is not None and o.ray.gt is not None:
        candidates.append(Path(o.ray.gt))
    cfg = ray_config(inputs.protocol)
    trees = [t for t in (GTSource(c, cfg) for c in candidates) if t.with_instances]
    if not trees or not inputs.n_samples:
        return
    if inputs.semantic_preds is not None:
        first = next((t for t in inputs.tokens if t in inputs.semantic_preds), None)
        if first is None or inputs.semantic_preds.get(first)[1] is None:
            return  # semantic grids without instances: no voxel PQ
    tree = trees[0]
    inputs.panoptic_gt = tree.root
    inputs.loaders["pano_gt"] = lambda s: tree.get(s.scene, s.token)


def _open_nusc(inputs: Inputs) -> None:
    """The devkit's tables and the evaluated split, refused now rather than after the walk."""
    from metrics.nusc_eval import load_nusc
    from metrics.nusc_results import split_samples

    n, preds = inputs.options.nusc, inputs.preds
    inputs.nusc = load_nusc(n.dataroot, n.version)
    in_split = {s.token for s in split_samples(inputs.nusc, n.split)}
    if inputs.store is not None and set(inputs.tokens) != in_split:
        extra = sorted(set(inputs.tokens) - in_split)
        raise UserError(f"--nusc {n.dataroot} --split {n.split}: the split has {len(in_split)} samples, "
                        f"the GT store {inputs.store_path} {inputs.n_samples}"
                        + (f" ({len(extra)} not in the split, e.g. {extra[0]})" if extra else "")
                        + "; build the GT store of the same split")
    if n.detection_json is None and n.tracking_json is None and not preds.has_detections:
        raise UserError(f"--nusc given but {preds.where} has no 'detections' (boxes) in any sample and no "
                        "results JSON was passed: nothing to evaluate with the nuScenes devkit")


def _hash_beside(paths: dict):
    """sha256 of the input files on a thread while they are read (hashlib releases the GIL);
    ``.result()`` -> {name: hex digest}."""
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(1, thread_name_prefix="sha256")
    future = pool.submit(lambda: {k: sha256_file(p) for k, p in paths.items()})
    pool.shutdown(wait=False)
    return future


def _instance_inputs(o: EvalOptions, store, store_path) -> Inputs:
    from guide_bench.formats.predictions import read_predictions

    protocol = o.protocol
    if store is None:
        raise UserError(f"{o.preds}: an instance prediction file needs --gt GT_STORE")
    preds = read_predictions(o.preds, protocol, o.infos)
    grid = protocol.grid.scaled(o.voxel_size) if o.fine else protocol.grid
    if preds.has_gaussians or (o.splat is not None and preds.carries_gaussians):
        if o.splat is None:
            raise UserError(f"{o.preds}: this prediction carries Gaussians; pass --splat")
        from guide_bench.splat import voxelizer  # noqa: PLC0415 (numba compile only when needed)

        preds.materialize(voxelizer(o.splat, protocol, grid), grid)
    elif o.splat is not None:
        raise UserError(f"--splat {o.splat}: {o.preds} holds voxel predictions, not Gaussians; drop --splat")
    from guide_bench.formats.dataset_id import check_same_dataset

    check_same_dataset(store.meta, preds.meta, str(store_path), str(o.preds))  # same nuScenes tables
    n_missing = preds.check_coverage(store.sample_token.tolist(), o.allow_missing)
    scoring, scoring_store, notes = protocol, store, []
    if o.fine:
        from guide_bench.splat.fine_gt import at_voxel_size  # noqa: PLC0415

        scoring, scoring_store = at_voxel_size(preds, store, protocol, o.voxel_size)
        notes.append(f"scoring at {o.voxel_size:g} m; {scoring_store.meta['fine_gt']}")
    if n_missing:
        notes.append(f"{n_missing} of {store.n_samples} samples have no predictions; scored as empty")
    if preds.model_label == "random weights":
        notes.append("these predictions come from a model with random weights (no trained checkpoint)")
    return Inputs(o, scoring, protocol, [str(t) for t in store.sample_token],
                  [str(s) for s in store.scene_name], scoring_store, store_path, preds, None, n_missing,
                  notes=notes)


def _semantic_inputs(o: EvalOptions, store, store_path) -> Inputs:
    """PREDS is a directory of per-sample semantic grids: the samples are the GT store's, or the
    Occ3D tree's when there is no store."""
    from guide_bench.formats.semantic_preds import open_semantic_predictions

    protocol = o.protocol
    preds = open_semantic_predictions(o.preds, protocol.grid.shape, o.pred_key, len(protocol.occ3d_classes),
                                      protocol.semantic.ignore_label)
    if store is not None:
        tokens, scenes = [str(t) for t in store.sample_token], [str(s) for s in store.scene_name]
    else:
        tree = _occ3d_tree(o)
        tokens, scenes = tree.tokens, [s for s, _ in tree.samples]
    missing = preds.match_tokens(tokens, o.allow_missing)
    notes = [f"{len(missing)} of {len(tokens)} samples have no prediction file; scored as all free"] \
        if missing else []
    free = np.full(tuple(protocol.grid.shape), len(protocol.occ3d_classes) - 1, np.uint8)
    inputs = Inputs(o, protocol, protocol, tokens, scenes, store, store_path, None, preds, len(missing),
                    notes=notes)
    inputs.loaders["pred_grids"] = lambda s: preds.get(s.token) or (free, None)
    return inputs


def _occ3d_tree(o: EvalOptions):
    from guide_bench.formats.occ3d import Occ3DTree

    return Occ3DTree(o.occ3d, o.protocol)


def _open_occ3d(inputs: Inputs) -> None:
    """The Occ3D gts tree of the semantic metrics; every evaluated sample must be in it."""
    tree = _occ3d_tree(inputs.options)
    missing = [t for t in inputs.tokens if tree.scene_of(t) is None]
    if missing:
        raise UserError(f"--occ3d {tree.root}: no labels.npz for {len(missing)} of {inputs.n_samples} "
                        f"samples, e.g. {missing[0]} (expected {tree.root}/<scene>/{missing[0]}/labels.npz)")
    inputs.occ3d = tree
    inputs.loaders["occ3d_gt"] = lambda s: tree.get(tree.scene_of(s.token), s.token)


def _paint_instances(inputs: Inputs, background=None) -> None:
    """PREDS' instances as grids (``pred_grids``): painted by descending score over free space or
    ``background`` semantics (what RayIoU and the semantic metrics read of an instance file)."""
    from metrics.ray_eval import PaintedPredictions, ray_config

    painter = PaintedPredictions(inputs.protocol, ray_config(inputs.protocol), background)
    inputs.loaders["pred_grids"] = lambda s: painter.paint(s.token, s.pred)


def _open_rays(inputs: Inputs) -> None:
    """The ray GT tree, the keyframe poses and the prediction grids of ``score --ray``."""
    from guide_bench.formats.ray_origins import load_poses
    from metrics.ray_eval import GTSource, SparseOccPredictions, ray_config

    o, r = inputs.options, inputs.options.ray
    cfg = ray_config(inputs.protocol)
    gt_dir = r.gt
    if gt_dir is None and inputs.store is not None and inputs.store.meta.get("convention") == "sparseocc":
        gt_dir = inputs.store_path.parent
    gt_dir = gt_dir or o.occ3d
    if gt_dir is None:
        raise UserError("--ray needs --ray-gt DIR (the Occ3D gts or a sparseocc build-gt output): the GT "
                        f"store {inputs.store_path} was built in the "
                        f"{inputs.store.meta.get('convention')!r} convention")
    ray_gt = GTSource(gt_dir, cfg)
    if not ray_gt.with_instances and inputs.occ3d is not None \
            and Path(gt_dir).resolve() == inputs.occ3d.root.resolve():
        inputs.loaders["ray_gt"] = lambda s: (s.grid("occ3d_gt").semantics, None)  # one read of the file
    else:
        inputs.loaders["ray_gt"] = lambda s: ray_gt.get(s.scene, s.token)
    if r.preds is not None:
        source = SparseOccPredictions(r.preds, cfg)
        inputs.loaders["ray_pred"] = lambda s: source.get(s.token)
    else:
        inputs.loaders["ray_pred"] = "pred_grids"  # the grids the semantic metrics read
    origins = r.origins or o.infos or (o.nusc.dataroot if o.nusc else None)
    inputs.poses = load_poses(origins, o.nusc.version if o.nusc else "v1.0-trainval")
    missing = [t for t in inputs.tokens if t not in inputs.poses.index]
    if missing:
        raise UserError(f"ray origins {origins}: no keyframe pose for {len(missing)} of {len(inputs.tokens)} "
                        f"samples, e.g. {missing[0]}")
    inputs.hashes["ray"] = {"gt": str(Path(gt_dir).resolve()), "origins": str(Path(origins).resolve()),
                            "predictions": str(Path(r.preds).resolve()) if r.preds else "PREDS"}
    if Path(origins).is_file():
        inputs.hashes["ray"]["origins_sha256"] = sha256_file(origins)
    if r.background:
        inputs.hashes["ray"]["background"] = str(Path(r.background).resolve())
    painted = "painted instances" + (" over a background" if r.background else " over free space")
    inputs.ray_kind = ("sparseocc folder" if r.preds else "semantic grids" if inputs.preds is None
                       else painted)

