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
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numba
import numpy as np
from tqdm import tqdm

from guide_bench.core.fileio import read_npy_member
from guide_bench.core.protocol import Protocol
from guide_bench.formats.ray_origins import ScenePoses

log = logging.getLogger(__name__)
INSTANCE_KEYS = ("pano_inst", "instances")


def ray_config(protocol: Protocol):
    """The metrics.ray configuration of a protocol (its grid and Occ3D classes)."""
    from metrics.ray import RayConfig

    g = protocol.grid
    if protocol.occ3d_classes[-1] != "free":
        raise ValueError(f"protocol {protocol.name}: the last Occ3D class must be 'free' for the ray metrics")
    return RayConfig(class_names=tuple(protocol.occ3d_classes), shape=tuple(g.shape),
                     range_min=tuple(g.range_min), voxel_size=float(g.voxel_size))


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
        raise ValueError(f"{where}: {path} is unreadable ({e})") from None


def _grid(arrays: dict, key: str, shape, path: Path, sample: str, kinds="ui") -> np.ndarray:
    a = arrays[key]
    if a.size != int(np.prod(shape)) or a.dtype.kind not in kinds:
        raise ValueError(f"{path} (sample {sample}): field {key} is {a.dtype}{a.shape}, expected an "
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
                raise ValueError(f"{manifest}: not valid JSON") from None
        if convention == "guide":
            raise ValueError(f"{self.root} was built in the guide convention (relabelled semantics, files "
                             "under the lidar token); the ray metrics need the Occ3D gts or a "
                             "`build-gt --convention sparseocc` output")
        self.with_instances = convention == "sparseocc"

    def get(self, scene: str, token: str):
        path = self.root / scene / token / "labels.npz"
        arrays = _load_npz(path, f"ray GT of sample {token}", ("semantics", "instances"))
        if "semantics" not in arrays:
            raise ValueError(f"{path} (sample {token}): no field semantics")
        sem = _grid(arrays, "semantics", self.cfg.shape, path, token)
        if sem.max() > self.cfg.free:
            raise ValueError(f"{path} (sample {token}): semantics above {self.cfg.free} (free)")
        inst = None
        if self.with_instances:
            if "instances" not in arrays:
                raise ValueError(f"{path} (sample {token}): no field instances (sparseocc GT)")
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
            raise ValueError(f"{path} (sample {token}): no field pred (uint8 semantics {self.cfg.shape})")
        sem = _grid(arrays, key, self.cfg.shape, path, token)
        inst_key = next((k for k in INSTANCE_KEYS if k in arrays), None)
        inst = None if inst_key is None else _grid(arrays, inst_key, self.cfg.shape, path, token)
        return sem, inst


class PaintedPredictions:
    """guide-bench predictions as grids: each voxel takes the class and id of the highest-ranked
    instance covering it (descending score, equal scores: the later instance first, the
    protocol's tie order), over ``background`` semantics (default: all free, instance 0)."""

    def __init__(self, predictions, protocol: Protocol, cfg, background=None):
        self.preds, self.cfg, self.background = predictions, cfg, background
        self.later_first = protocol.occupancy_map.tie_order == "later_first"
        self.to_occ3d = np.array([protocol.occ3d_index(c) for c in protocol.detection_classes], np.int64)

    def get(self, token: str):
        cfg = self.cfg
        if self.background is not None:
            sem, _ = self.background.get(token)
            sem = sem.astype(np.uint8).reshape(-1).copy()
        else:
            sem = np.full(int(np.prod(cfg.shape)), cfg.free, np.uint8)
        inst = np.zeros(sem.size, np.int32)
        pred = self.preds.get(token)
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


def evaluate_rays(store, gt: GTSource, preds, poses: ScenePoses, cfg, samples=None, progress: bool = False,
                  panoptic: bool | None = None, threads: int | None = None):
    """Accumulate RayIoU (and RayPQ when GT and predictions both carry instances) over the
    store's samples (``samples``: store positions, default all) into a metrics.ray.RayStats.

    ``threads`` (default numba's thread count): samples run on that many threads, each casting
    on its own thread without the GIL, so reading, painting and counting overlap the casting
    of other samples; counts are added in sample order, so the result does not depend on it.
    """
    from metrics.ray import RayStats

    idx = list(range(store.n_samples) if samples is None else samples)
    threads = numba.get_num_threads() if threads is None else max(1, int(threads))
    stats = RayStats(cfg)
    if not idx:
        return stats
    job = _SampleJob(store, gt, preds, poses, cfg, panoptic, parallel=threads == 1)
    bar = tqdm(total=len(idx), desc="rays", unit="sample", disable=not progress)
    no_origin = 0

    def add(counts, n_origins, token):
        nonlocal no_origin
        stats.add_counts(counts, n_origins, token)
        no_origin += n_origins == 0
        bar.update()

    add(*job(idx[0]))  # the first sample settles `panoptic` for the others
    pool = ThreadPoolExecutor(threads) if threads > 1 else None
    try:
        for result in (pool.map(job, idx[1:]) if pool else map(job, idx[1:])):
            add(*result)
    finally:
        bar.close()
        if pool:
            pool.shutdown(wait=True, cancel_futures=True)  # Ctrl-C: drop the samples not started
    if no_origin:
        log.warning("%d samples have no ray origin within |x|, |y| < 39 m (no rays)", no_origin)
    return stats


class _SampleJob:
    """One sample's ray counts: read its GT and prediction grids, cast, count."""

    def __init__(self, store, gt, preds, poses, cfg, panoptic, parallel):
        self.store, self.gt, self.preds, self.poses, self.cfg = store, gt, preds, poses, cfg
        self.panoptic, self.parallel = panoptic, parallel

    def __call__(self, s: int):
        from metrics.ray import cast_sample, sample_counts

        token, scene = str(self.store.sample_token[s]), str(self.store.scene_name[s])
        origins = self.poses.origins(token)
        g_sem, g_inst = self.gt.get(scene, token)
        p_sem, p_inst = self.preds.get(token)
        if self.panoptic is None:
            self.panoptic = g_inst is not None and p_inst is not None
            if not self.panoptic:
                log.info("RayPQ skipped: %s", "the GT has no instances (Occ3D gts, not a sparseocc build-gt)"
                         if g_inst is None else "the predictions carry no instance grid")
        if self.panoptic and (g_inst is None or p_inst is None):
            which = "GT" if g_inst is None else "prediction"
            raise ValueError(f"sample {token}: the {which} has no instance grid "
                             "but earlier samples had one")
        rays = cast_sample(self.cfg, origins, g_sem, p_sem, g_inst if self.panoptic else None,
                           p_inst if self.panoptic else None, parallel=self.parallel)
        return sample_counts(self.cfg, rays), len(origins), token


# ----------------------------------------------------------------------------- score --ray


def add_ray_arguments(p) -> None:
    ray = p.add_argument_group("SparseOcc's RayIoU / RayPQ (docs/ray_metrics.md)")
    ray.add_argument("--ray", action="store_true", help="also compute RayIoU (and RayPQ with instance GT)")
    ray.add_argument("--ray-gt", metavar="DIR",
                     help="labels.npz tree <scene>/<sample_token>/labels.npz: a `build-gt --convention "
                          "sparseocc` output (RayIoU and RayPQ) or the Occ3D gts (RayIoU); default: the GT "
                          "store's directory when it was built in the sparseocc convention")
    ray.add_argument("--ray-preds", metavar="DIR",
                     help="SparseOcc-format predictions <sample_token>.npz (pred, optional pano_inst) "
                          "instead of PREDS' instances")
    ray.add_argument("--ray-background", metavar="DIR",
                     help="SparseOcc-format folder whose `pred` semantics lie under PREDS' painted instances")
    ray.add_argument("--ray-origins", metavar="PKL|DIR",
                     help="keyframe poses: an infos .pkl or a nuScenes dataroot "
                          "(default: --infos, else --nusc)")


def score_rays(args, store, store_path: Path, preds, protocol: Protocol) -> tuple[dict, dict]:
    """The ``ray`` block of metrics_summary.json and the inputs it read, for ``score --ray``."""
    from guide_bench.core.fileio import sha256_file
    from guide_bench.formats.ray_origins import load_poses
    from metrics.ray import compute

    cfg = ray_config(protocol)
    gt_dir = args.ray_gt
    if gt_dir is None:
        if store.meta.get("convention") != "sparseocc":
            raise ValueError("--ray needs --ray-gt DIR (the Occ3D gts or a sparseocc build-gt output): "
                             f"the GT store {store_path} was built in the "
                             f"{store.meta.get('convention')!r} convention")
        gt_dir = store_path.parent
    origins = args.ray_origins or args.infos or args.nusc
    if origins is None:
        raise ValueError("--ray needs the keyframe poses: --ray-origins (infos .pkl or nuScenes dataroot), "
                         "--infos or --nusc")
    if args.ray_preds and args.ray_background:
        raise ValueError("--ray-preds and --ray-background exclude each other")
    gt = GTSource(gt_dir, cfg)
    if args.ray_preds:
        source = SparseOccPredictions(args.ray_preds, cfg)
        kind = "sparseocc folder"
    else:
        bg = SparseOccPredictions(args.ray_background, cfg) if args.ray_background else None
        source = PaintedPredictions(preds, protocol, cfg, bg)
        kind = "painted instances" + (" over a background" if bg else " over free space")
    poses = load_poses(origins, getattr(args, "version", "v1.0-trainval"))
    # Gaussian predictions are splatted as they are read, on numba's threads already
    threads = 1 if getattr(preds, "has_gaussians", False) and not args.ray_preds else None
    stats = evaluate_rays(store, gt, source, poses, cfg, progress=not args.no_progress, threads=threads)
    block = compute(stats)
    block["predictions"] = kind
    inputs = {"gt": str(Path(gt_dir).resolve()), "origins": str(Path(origins).resolve()),
              "predictions": str(Path(args.ray_preds).resolve()) if args.ray_preds else "PREDS"}
    if Path(origins).is_file():
        inputs["origins_sha256"] = sha256_file(origins)
    if args.ray_background:
        inputs["background"] = str(Path(args.ray_background).resolve())
    return block, inputs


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
