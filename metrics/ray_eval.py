"""RayIoU / RayPQ over a split (``guide-bench score --ray``): GT and prediction grids per sample,
origins from the scene's keyframes, the statistics of metrics.ray.

GT: a labels.npz tree ``<scene>/<sample_token>/labels.npz`` holding Occ3D ``semantics`` (the
Occ3D gts: RayIoU only) and, for RayPQ, ``instances`` in the sparseocc convention (a
``build-gt --convention sparseocc`` output). Predictions: a guide-bench prediction file
(instances painted by descending score over an empty or a given background) or SparseOcc's
folder of ``<sample_token>.npz`` (``pred`` semantics, optional ``pano_inst`` / ``instances``).
"""

from __future__ import annotations

import json
import logging
import zipfile
import zlib
from pathlib import Path

import numba
import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.fileio import read_npy_member
from guide_bench.core.protocol import Protocol
from guide_bench.formats.ray_origins import ScenePoses

log = logging.getLogger(__name__)
INSTANCE_KEYS = ("pano_inst", "instances")


def ray_config(protocol: Protocol):
    """The metrics.ray configuration of a protocol (its grid, Occ3D classes and the semantic
    metrics' distance rings)."""
    from metrics.ray import RayConfig

    g = protocol.grid
    if protocol.occ3d_classes[-1] != "free":
        raise UserError(f"protocol {protocol.name}: the last Occ3D class must be 'free' for the ray metrics")
    return RayConfig(class_names=tuple(protocol.occ3d_classes), shape=tuple(g.shape),
                     range_min=tuple(g.range_min), voxel_size=float(g.voxel_size),
                     distance_bins_m=tuple(float(e) for e in protocol.semantic.distance_bins_m))


def _load_npz(path: Path, where: str, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The members of ``keys`` the file has (an Occ3D labels.npz also holds two masks the ray
    metrics do not read: they are not inflated)."""
    if not path.exists():
        raise FileNotFoundError(f"{where}: {path} does not exist")
    try:  # not np.load: samples are read on several threads (core.fileio.read_npy_member)
        with zipfile.ZipFile(path) as z:
            wanted = [n for n in z.namelist() if n.endswith(".npy") and n[:-4] in keys]
            return {n[:-4]: read_npy_member(z, n) for n in wanted}
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, zlib.error) as e:
        raise UserError(f"{where}: {path} is unreadable ({e})") from None


def _grid(arrays: dict, key: str, shape, path: Path, sample: str, kinds="ui") -> np.ndarray:
    a = arrays[key]
    if a.size != int(np.prod(shape)) or a.dtype.kind not in kinds:
        raise UserError(f"{path} (sample {sample}): field {key} is {a.dtype}{a.shape}, expected an "
                         f"integer grid of {tuple(shape)}")
    return a.reshape(shape)


class GTSource:
    """GT grids of a labels.npz tree; ``with_instances`` when its files carry sparseocc instances."""

    def __init__(self, root: str | Path, cfg):
        self.root, self.cfg = Path(root), cfg
        if not self.root.is_dir():
            raise FileNotFoundError(f"ray GT directory {self.root} does not exist")
        manifest = self.root / "build_gt.json"
        convention = None
        if manifest.exists():
            try:
                convention = json.loads(manifest.read_text()).get("convention")
            except json.JSONDecodeError:
                raise UserError(f"{manifest}: not valid JSON") from None
        if convention == "guide":
            raise UserError(f"{self.root} was built in the guide convention (relabelled semantics, files "
                             "under the lidar token); the ray metrics need the Occ3D gts or a "
                             "`build-gt --convention sparseocc` output")
        self.with_instances = convention == "sparseocc"

    def get(self, scene: str, token: str):
        path = self.root / scene / token / "labels.npz"
        arrays = _load_npz(path, f"ray GT of sample {token}", ("semantics", "instances"))
        if "semantics" not in arrays:
            raise UserError(f"{path} (sample {token}): no field semantics")
        sem = _grid(arrays, "semantics", self.cfg.shape, path, token)
        if sem.max() > self.cfg.free:
            raise UserError(f"{path} (sample {token}): semantics above {self.cfg.free} (free)")
        inst = None
        if self.with_instances:
            if "instances" not in arrays:
                raise UserError(f"{path} (sample {token}): no field instances (sparseocc GT)")
            inst = _grid(arrays, "instances", self.cfg.shape, path, token, "u")
        return sem, inst


class SparseOccPredictions:
    """SparseOcc's standalone format: ``<dir>/<sample_token>.npz`` with ``pred`` (uint8 semantics)
    and, for RayPQ, an instance grid ``pano_inst`` or ``instances``."""

    def __init__(self, root: str | Path, cfg):
        self.root, self.cfg = Path(root), cfg
        if not self.root.is_dir():
            raise FileNotFoundError(f"SparseOcc prediction directory {self.root} does not exist")

    def get(self, token: str):
        path = self.root / f"{token}.npz"
        arrays = _load_npz(path, f"SparseOcc prediction of sample {token}",
                           ("pred", "pano_sem", *INSTANCE_KEYS))
        key = "pred" if "pred" in arrays else "pano_sem" if "pano_sem" in arrays else None
        if key is None:
            raise UserError(f"{path} (sample {token}): no field pred (uint8 semantics {self.cfg.shape})")
        sem = _grid(arrays, key, self.cfg.shape, path, token)
        inst_key = next((k for k in INSTANCE_KEYS if k in arrays), None)
        inst = None if inst_key is None else _grid(arrays, inst_key, self.cfg.shape, path, token)
        return sem, inst


class PaintedPredictions:
    """guide-bench predictions as grids: each voxel takes the class and id of the highest-ranked
    instance covering it (descending score, equal scores: the later instance first, the
    protocol's tie order), over ``background`` semantics (default: all free, instance 0)."""

    def __init__(self, protocol: Protocol, cfg, background=None, predictions=None):
        self.cfg, self.background, self.predictions = cfg, background, predictions
        self.later_first = protocol.occupancy_map.tie_order == "later_first"
        self.to_occ3d = np.array([protocol.occ3d_index(c) for c in protocol.detection_classes], np.int64)

    def get(self, token: str):
        """The painted grids of ``predictions.get(token)`` (the source given at construction)."""
        return self.paint(token, self.predictions.get(token) if self.predictions is not None else None)

    def paint(self, token: str, pred):
        """(semantics, instance ids) grids of one sample's instance predictions ``pred`` (or None)."""
        cfg = self.cfg
        if self.background is not None:
            sem, _ = self.background.get(token)
            sem = sem.astype(np.uint8).reshape(-1).copy()
        else:
            sem = np.full(int(np.prod(cfg.shape)), cfg.free, np.uint8)
        inst = np.zeros(sem.size, np.int32)
        if pred is not None and len(pred.labels):
            n = len(pred.labels)
            k = np.arange(n)
            rank = np.empty(n, np.int64)
            order = np.lexsort((-k if self.later_first else k, -np.asarray(pred.scores, np.float64)))
            rank[order] = np.arange(n)
            counts = np.diff(pred.vox_offsets)
            owner = np.repeat(k, counts)
            vox = np.asarray(pred.vox_index, np.int64)
            by = np.lexsort((rank[owner], vox))  # per voxel, best rank first
            first = by[np.r_[True, vox[by][1:] != vox[by][:-1]]] if len(by) else by
            v, o = vox[first], owner[first]
            sem[v] = self.to_occ3d[np.asarray(pred.labels, np.int64)[o]]
            inst[v] = rank[o] + 1
        return sem.reshape(cfg.shape), inst.reshape(cfg.shape)


class RayAccumulator:
    """RayIoU / RayPQ counts of the samples it is given (metrics/sample.py): the GT grids come
    from the sample's ``ray_gt`` grid, the prediction grids from ``ray_pred``, the origins from
    ``poses``. RayPQ runs when the first sample's GT and prediction both carry instances; every
    later sample must then carry them too. ``parallel``: cast each sample's rays on numba's
    threads (when samples are not already spread over threads)."""

    name = "ray"

    def __init__(self, cfg, poses: ScenePoses, parallel: bool = True):
        from metrics.ray import RayStats

        self.cfg, self.poses, self.parallel = cfg, poses, parallel
        self.stats = RayStats(cfg)
        self.panoptic: bool | None = None
        self.no_origin = 0

    def update(self, sample) -> None:
        from metrics.ray import cast_sample, sample_counts

        token = sample.token
        origins = self.poses.origins(token)
        g_sem, g_inst = sample.grid("ray_gt")
        p_sem, p_inst = sample.grid("ray_pred")
        if self.panoptic is None:
            self.panoptic = g_inst is not None and p_inst is not None
        if self.panoptic and (g_inst is None or p_inst is None):
            which = "GT" if g_inst is None else "prediction"
            raise UserError(f"sample {token}: the {which} has no instance grid but earlier samples had one")
        rays = cast_sample(self.cfg, origins, g_sem, p_sem, g_inst if self.panoptic else None,
                           p_inst if self.panoptic else None, parallel=self.parallel)
        self.stats.add_counts(sample_counts(self.cfg, rays), len(origins), token)
        self.no_origin += len(origins) == 0

    def __getstate__(self) -> dict:
        # shipped from a cluster worker: the counts, not the split's poses (the client has them)
        return {**self.__dict__, "poses": None}

    def merge(self, other: RayAccumulator) -> RayAccumulator:
        if None not in (self.panoptic, other.panoptic) and self.panoptic != other.panoptic:
            raise UserError("ray statistics: some samples carry instance grids and others do not")
        poses = self.poses if self.poses is not None else other.poses
        out = RayAccumulator(self.cfg, poses, self.parallel)
        out.stats = self.stats.merge(other.stats)
        out.panoptic = self.panoptic if self.panoptic is not None else other.panoptic
        out.no_origin = self.no_origin + other.no_origin
        return out

    def result(self):
        return self.stats


def ray_block(acc: RayAccumulator, kind: str) -> dict:
    """The ``ray`` block of metrics_summary.json."""
    from metrics.ray import compute

    if acc.no_origin:
        log.warning("%d samples have no ray origin within |x|, |y| < 39 m (no rays)", acc.no_origin)
    if acc.panoptic is False:
        log.info("RayPQ skipped: the GT or the predictions carry no instance grid (RayPQ needs a sparseocc "
                 "build-gt and instance predictions)")
    block = compute(acc.stats)
    block["predictions"] = kind
    return block


def evaluate_rays(store, gt: GTSource, preds, poses: ScenePoses, cfg, samples=None, progress: bool = False,
                  threads: int | None = None):
    """RayIoU (and RayPQ when GT and predictions both carry instances) over the store's samples
    (``samples``: store positions, default all) into a metrics.ray.RayStats; ``preds.get(token)
    -> (semantics, instances | None)``. ``threads`` (default numba's): samples on that many
    threads, each casting without the GIL; shards merge in sample order."""
    from guide_bench.core.walk import walk
    from metrics.sample import EvalSample

    idx = list(range(store.n_samples) if samples is None else samples)
    threads = numba.get_num_threads() if threads is None else max(1, int(threads))
    loaders = {"ray_gt": lambda s: gt.get(s.scene, s.token), "ray_pred": lambda s: preds.get(s.token)}

    def read(i: int) -> EvalSample:
        s = idx[i]
        return EvalSample(s, str(store.sample_token[s]), str(store.scene_name[s]), loaders=loaders)

    acc, = walk(len(idx), read, [lambda: RayAccumulator(cfg, poses, parallel=threads == 1)], threads=threads,
                progress=progress, desc="rays")
    return acc.stats


def format_ray(block: dict) -> str:
    def pct(x):
        return "n/a" if x is None or x != x else f"{100 * x:.2f}"

    line = (f"  RayIoU {pct(block['RayIoU'])} (@1 {pct(block['RayIoU@1'])}, @2 {pct(block['RayIoU@2'])}, "
            f"@4 {pct(block['RayIoU@4'])})")
    if "RayPQ" in block:
        line += (f"   RayPQ {pct(block['RayPQ'])} (@1 {pct(block['RayPQ@1'])}, @2 {pct(block['RayPQ@2'])}, "
                 f"@4 {pct(block['RayPQ@4'])})")
    kept = f"{block['n_rays_kept']} of {block['n_rays_cast']} rays kept"
    return line + f"   [{block['n_samples']} samples, {kept}]"
