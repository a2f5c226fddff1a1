"""The training cache of one split: everything a step needs, already in model coordinates.

Built once per (dataset, split, image size) so that a training step never decodes a JPEG or
projects a point (docs/model.md, "The training cache"):

- ``images.u8``: memory-mapped uint8 ``[S, 6, H, W, 3]`` (RGB, resized/cropped to the
  config's image size by ``guide_bench.model.data``);
- ``depth.f16``: memory-mapped float16 ``[S, 6, H/8, W/8]`` lidar depth targets (the LIDAR_TOP
  keyframe sweep projected into each camera; nearest return per cell; 0 = no return);
- ``meta.npz``: projection matrices, image sizes, poses, timestamps, scene and sample tokens,
  and the GT: per sample the detection boxes in the ego frame as 10-d targets ``[x, y, z,
  log l, log w, log h, sin yaw, cos yaw, vx, vy]`` with class ids in GUIDE order, and per box
  the GT instance's voxels (from build-gt's GT store, matched by annotation token) and
  mask_camera on a crop around the box centre (bit-packed), for the voxel loss.

``clips()`` cuts the samples into scene-ordered clips for the temporal instance bank, and
``kmeans_anchors()`` gives the instance bank's anchors from the train GT centres.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.fileio import atomic_write, write_npz
from guide_bench.core.protocol import Protocol

log = logging.getLogger(__name__)

CACHE_FORMAT = "guide-bench-train-cache"
CACHE_VERSION = 1
DEPTH_STRIDE = 8
VOX_CROP = (28, 28, 12)  # voxels of the voxel-loss crop around each GT centre (11.2 x 11.2 x 4.8 m)


@dataclass(frozen=True)
class FrameGT:
    labels: np.ndarray  # (M,) int64 GUIDE class index
    targets: np.ndarray  # (M, 10) float32
    vox_origin: np.ndarray  # (M, 3) int64
    vox_target: np.ndarray  # (M, *VOX_CROP) bool
    vox_mask: np.ndarray  # (M, *VOX_CROP) bool


# ---------------------------------------------------------------- GT in model coordinates


def box_targets(boxes_ego: np.ndarray, vel_ego: np.ndarray) -> np.ndarray:
    """(M, 10) targets from ego boxes [x, y, z, l, w, h, yaw] and velocities (M, 2)."""
    b = np.asarray(boxes_ego, dtype=np.float64).reshape(-1, 7)
    v = np.asarray(vel_ego, dtype=np.float64).reshape(-1, 2)
    t = np.concatenate([b[:, :3], np.log(b[:, 3:6]), np.sin(b[:, 6:7]), np.cos(b[:, 6:7]), v], axis=1)
    return t.astype(np.float32)


def lidar_boxes_to_ego(info: dict) -> tuple[np.ndarray, np.ndarray]:
    """An info's gt_boxes / gt_velocity (LIDAR_TOP frame) in the ego frame."""
    from guide_bench.core.geometry import quat_to_matrix, yaw_of_quat  # noqa: PLC0415

    r = quat_to_matrix(np.asarray(info["lidar2ego_rotation"], dtype=np.float64))
    t = np.asarray(info["lidar2ego_translation"], dtype=np.float64)
    b = np.asarray(info["gt_boxes"], dtype=np.float64).reshape(-1, 7)
    out = b.copy()
    out[:, :3] = b[:, :3] @ r.T + t
    out[:, 6] = _wrap(b[:, 6] + yaw_of_quat(info["lidar2ego_rotation"]))
    v = np.asarray(info.get("gt_velocity", np.zeros((len(b), 2))), dtype=np.float64).reshape(-1, 2)
    v = np.nan_to_num(v)
    v3 = np.concatenate([v, np.zeros((len(v), 1))], axis=1) @ r.T
    return out, v3[:, :2]


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def frame_gt(info: dict, store, s: int | None, protocol: Protocol, crop=VOX_CROP) -> FrameGT:
    """GT of one info: detection-class boxes with lidar points; voxels from GT store sample s."""
    from guide_bench.model.splat_torch import crop_around, crop_targets  # noqa: PLC0415

    names = np.asarray(info["gt_names"]).reshape(-1)
    cls_index = {c: i for i, c in enumerate(protocol.detection_classes)}
    npts = np.asarray(info.get("num_lidar_pts", np.ones(len(names))), dtype=np.int64).reshape(-1)
    keep = np.array([n in cls_index for n in names], dtype=bool) & (npts > 0)
    boxes, vel = lidar_boxes_to_ego(info)
    boxes, vel, names = boxes[keep], vel[keep], names[keep]
    labels = np.array([cls_index[n] for n in names], dtype=np.int64)
    targets = box_targets(boxes, vel)
    grid = protocol.grid
    origin = crop_around(boxes[:, :3], grid, crop) if len(boxes) else np.zeros((0, 3), np.int64)
    vox_lists = [np.zeros(0, np.int64)] * len(boxes)
    mask = np.zeros((len(boxes), *crop), dtype=bool)
    if store is not None and s is not None and len(boxes):
        toks = np.asarray(info.get("ann_tokens", [""] * len(keep))).reshape(-1)[keep]
        sl = store.instances(s)
        by_tok = {str(t): n for t, n in zip(store.inst_ann_token[sl], range(sl.start, sl.stop))}
        empty = np.zeros(0, np.int64)
        vox_lists = [store.voxels(by_tok[str(t)]) if str(t) in by_tok else empty for t in toks]
        cam = store.camera_mask(s).reshape(grid.shape)
        mask = _crop_dense(cam, origin, crop)
    target = crop_targets(vox_lists, origin, crop, grid)
    return FrameGT(labels, targets, origin.astype(np.int64), target, mask)


def _crop_dense(dense: np.ndarray, origin: np.ndarray, size) -> np.ndarray:
    """(N, *size) crops of a dense bool grid (False outside it)."""
    out = np.zeros((len(origin), *size), dtype=bool)
    for i, o in enumerate(origin):
        src, dst = [], []
        for a in range(3):
            a0, a1 = max(int(o[a]), 0), min(int(o[a]) + size[a], dense.shape[a])
            if a1 <= a0:
                break
            src.append(slice(a0, a1))
            dst.append(slice(a0 - int(o[a]), a1 - int(o[a])))
        else:
            out[(i, *dst)] = dense[tuple(src)]
    return out


# ---------------------------------------------------------------- lidar depth


def read_lidar_points(path: str | os.PathLike) -> np.ndarray:
    """(P, 3) points of a nuScenes ``.pcd.bin`` (float32 x, y, z, intensity, ring)."""
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 5:
        raise UserError(f"{path}: not a nuScenes .pcd.bin (size {raw.size} floats is not a multiple of 5)")
    return raw.reshape(-1, 5)[:, :3].astype(np.float64)


def depth_targets(points_ego: np.ndarray, projection_mat: np.ndarray, image_wh: np.ndarray,
                  stride: int = DEPTH_STRIDE) -> np.ndarray:
    """(6, H/stride, W/stride) nearest lidar depth per cell of each camera (0 = none)."""
    n_cam = projection_mat.shape[0]
    w, h = int(image_wh[0, 0]), int(image_wh[0, 1])
    hs, ws = h // stride, w // stride
    out = np.full((n_cam, hs, ws), np.inf)
    homo = np.concatenate([points_ego, np.ones((len(points_ego), 1))], axis=1)
    for c in range(n_cam):
        p = homo @ projection_mat[c].T
        z = p[:, 2]
        ok = z > 0.1
        u = p[ok, 0] / z[ok] / stride
        v = p[ok, 1] / z[ok] / stride
        zz = z[ok]
        inside = (u >= 0) & (u < ws) & (v >= 0) & (v < hs)
        ui, vi = u[inside].astype(np.int64), v[inside].astype(np.int64)
        np.minimum.at(out[c], (vi, ui), zz[inside])
    out[~np.isfinite(out)] = 0.0
    return out


# ---------------------------------------------------------------- the cache


class TrainCache:
    """A built cache, memory-mapped. ``frame(i)`` gives one sample's model inputs + GT."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        man_path = self.path / "manifest.json"
        if not man_path.exists():
            raise FileNotFoundError(f"{self.path}: no training cache here (manifest.json missing)")
        self.manifest = json.loads(man_path.read_text())
        if self.manifest.get("format") != CACHE_FORMAT or self.manifest.get("version") != CACHE_VERSION:
            raise UserError(f"{man_path}: not a {CACHE_FORMAT} v{CACHE_VERSION}")
        s, (w, h) = self.manifest["n_samples"], self.manifest["image_size"]
        self.images = np.memmap(self.path / "images.u8", dtype=np.uint8, mode="r", shape=(s, 6, h, w, 3))
        hs, ws = self.manifest["depth_shape"]
        self.depth = np.memmap(self.path / "depth.f16", dtype=np.float16, mode="r", shape=(s, 6, hs, ws))
        with np.load(self.path / "meta.npz", allow_pickle=False) as z:
            self.meta = {k: z[k] for k in z.files}
        self.crop = tuple(self.manifest["vox_crop"])
        self.n_samples = s

    def __len__(self) -> int:
        return self.n_samples

    @property
    def scene(self) -> np.ndarray:
        return self.meta["scene_token"]

    def gt(self, i: int) -> FrameGT:
        m = self.meta
        a, b = int(m["gt_offsets"][i]), int(m["gt_offsets"][i + 1])
        n_bits = int(np.prod(self.crop))

        def unpack(x):
            return np.unpackbits(x[a:b], axis=1, count=n_bits).astype(bool).reshape(b - a, *self.crop)

        return FrameGT(m["gt_labels"][a:b], m["gt_targets"][a:b], m["gt_vox_origin"][a:b],
                       unpack(m["gt_vox_target"]), unpack(m["gt_vox_mask"]))

    def frame(self, i: int) -> dict:
        m = self.meta
        return {"img": np.asarray(self.images[i]), "projection_mat": m["projection_mat"][i],
                "image_wh": m["image_wh"][i], "T_global": m["T_global"][i], "timestamp": m["timestamp"][i],
                "scene_token": str(m["scene_token"][i]), "sample_token": str(m["sample_token"][i]),
                "depth": np.asarray(self.depth[i], dtype=np.float32), "gt": self.gt(i)}


def build_cache(frames, infos_by_token: dict, store, out_dir, image_size, dataroot,
                protocol: Protocol, progress: bool = True, crop=VOX_CROP) -> TrainCache:
    """Write the cache from an iterable of model frames (``guide_bench.model.data`` dicts: uint8
    ``img [6, H, W, 3]``, ``projection_mat``, ``image_wh``, ``T_global``, ``timestamp``,
    ``scene_token``, ``sample_token``), their infos (for GT boxes and the lidar path) and the
    split's GT store (None: no voxel targets), with the classes and grid of ``protocol``. Written
    to ``out_dir`` atomically (manifest last).
    """
    from tqdm import tqdm  # noqa: PLC0415

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "manifest.json").unlink(missing_ok=True)
    frames = list(frames) if not hasattr(frames, "__len__") else frames
    s_total = len(frames)
    w, h = int(image_size[0]), int(image_size[1])
    hs, ws = h // DEPTH_STRIDE, w // DEPTH_STRIDE
    images = np.memmap(out / "images.u8", dtype=np.uint8, mode="w+", shape=(max(s_total, 1), 6, h, w, 3))
    depth = np.memmap(out / "depth.f16", dtype=np.float16, mode="w+", shape=(max(s_total, 1), 6, hs, ws))
    store_index = {} if store is None else {str(t): i for i, t in enumerate(store.sample_token)}
    keys = ("projection_mat", "image_wh", "T_global", "timestamp", "scene_token", "sample_token")
    meta = {k: [] for k in keys}
    gts = []
    bar = tqdm(frames, total=s_total, desc="train cache", unit="sample", disable=not progress)
    for i, fr in enumerate(bar):
        img = np.asarray(fr["img"])
        if img.shape != (6, h, w, 3) or img.dtype != np.uint8:
            raise UserError(f"sample {fr['sample_token']}: img must be uint8 (6, {h}, {w}, 3), got "
                             f"{img.dtype} {img.shape}")
        images[i] = img
        for k in keys:
            meta[k].append(np.asarray(fr[k]))
        tok = str(fr["sample_token"])
        info = infos_by_token.get(tok)
        if info is None:
            raise UserError(f"sample {tok}: not in the infos")
        pts = read_lidar_points(_resolve(dataroot, info["lidar_path"]))
        pts_ego = _lidar_to_ego(pts, info)
        depth[i] = depth_targets(pts_ego, np.asarray(fr["projection_mat"], np.float64),
                                 np.asarray(fr["image_wh"]))
        gts.append(frame_gt(info, store, store_index.get(tok), protocol, crop))
    images.flush()
    depth.flush()
    arrays = {k: np.stack(v) if v else np.zeros(0) for k, v in meta.items()}
    arrays["scene_token"] = arrays["scene_token"].astype(str)
    arrays["sample_token"] = arrays["sample_token"].astype(str)
    arrays["projection_mat"] = arrays["projection_mat"].astype(np.float32)
    arrays["image_wh"] = arrays["image_wh"].astype(np.float32)
    arrays["T_global"] = arrays["T_global"].astype(np.float64)
    arrays["timestamp"] = arrays["timestamp"].astype(np.float64)
    counts = [len(g.labels) for g in gts]
    arrays["gt_offsets"] = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def cat(name, tail, dtype):
        parts = [getattr(g, name) for g in gts]
        return np.concatenate(parts).astype(dtype) if parts else np.zeros((0, *tail), dtype)

    arrays["gt_labels"] = cat("labels", (), np.int64)
    arrays["gt_targets"] = cat("targets", (10,), np.float32)
    arrays["gt_vox_origin"] = cat("vox_origin", (3,), np.int64)
    n_bits = int(np.prod(crop))
    for name in ("vox_target", "vox_mask"):
        flat = cat(name, tuple(crop), bool).reshape(-1, n_bits)
        arrays[f"gt_{name}"] = np.packbits(flat, axis=1)
    write_npz(out / "meta.npz", arrays)
    manifest = {"format": CACHE_FORMAT, "version": CACHE_VERSION, "n_samples": s_total,
                "image_size": [w, h], "depth_shape": [hs, ws], "depth_stride": DEPTH_STRIDE,
                "vox_crop": list(crop), "protocol": protocol.name, "dataroot": str(dataroot),
                "has_voxels": store is not None, "n_gt": int(arrays["gt_offsets"][-1])}
    with atomic_write(out / "manifest.json", "w") as f:
        json.dump(manifest, f, indent=1)
    return TrainCache(out)


def _resolve(dataroot, p) -> Path:
    p = Path(p)
    return p if p.is_absolute() else Path(dataroot) / p


def _lidar_to_ego(pts: np.ndarray, info: dict) -> np.ndarray:
    from guide_bench.core.geometry import quat_to_matrix  # noqa: PLC0415

    r = quat_to_matrix(np.asarray(info["lidar2ego_rotation"], dtype=np.float64))
    return pts @ r.T + np.asarray(info["lidar2ego_translation"], dtype=np.float64)


# ---------------------------------------------------------------- clips and anchors


def clips(scene_tokens, timestamps, clip_len: int) -> list[list[int]]:
    """Sample indices cut into clips of ``clip_len`` consecutive frames of one scene, in
    timestamp order (a scene's tail shorter than clip_len is a shorter clip)."""
    scene_tokens = np.asarray(scene_tokens)
    order = np.lexsort((np.asarray(timestamps), scene_tokens))
    out, cur = [], []
    for i in order.tolist():
        if cur and (scene_tokens[cur[-1]] != scene_tokens[i] or len(cur) == clip_len):
            out.append(cur)
            cur = []
        cur.append(i)
    if cur:
        out.append(cur)
    return out


def kmeans_anchors(centres: np.ndarray, k: int, seed: int = 0, iters: int = 25) -> np.ndarray:
    """(k, 11) instance-bank anchors: k-means (Lloyd, k-means++ init) of the GT centres, size
    log 1, sin 0 cos 1, zero velocity."""
    x = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    if len(x) == 0:
        raise UserError("kmeans_anchors: no GT centres (is the split empty?)")
    if len(x) < k:
        x = np.concatenate([x, x[rng.integers(0, len(x), k - len(x))] + rng.normal(0, 0.5, (k - len(x), 3))])
    c = [x[rng.integers(len(x))]]
    d2 = ((x - c[0]) ** 2).sum(1)
    for _ in range(k - 1):
        p = d2 / d2.sum() if d2.sum() > 0 else None
        c.append(x[rng.choice(len(x), p=p)])
        d2 = np.minimum(d2, ((x - c[-1]) ** 2).sum(1))
    c = np.stack(c)
    for _ in range(iters):
        lab = ((x[:, None] - c[None]) ** 2).sum(-1).argmin(1)
        for j in range(k):
            if (lab == j).any():
                c[j] = x[lab == j].mean(0)
    anchors = np.zeros((k, 11), dtype=np.float32)
    anchors[:, :3] = c
    anchors[:, 7] = 1.0
    return anchors



def ensure_cache(cache_dir, nusc, infos_path, split: str, gt, config, protocol: Protocol,
                 progress: bool = True) -> TrainCache:
    """The cache of a split at the config's image size and the protocol's classes and grid: reused
    when it exists for the same inputs, else built from the infos (GT boxes, lidar paths), the
    images (decoded and resized by ``guide_bench.model.data``, the same code predict uses) and
    the GT store (voxel targets)."""
    from guide_bench.core.safe_pickle import safe_load  # noqa: PLC0415
    from guide_bench.formats.gt_store import read_gt_store  # noqa: PLC0415
    from guide_bench.model.data import records_from_infos  # noqa: PLC0415

    cache_dir, nusc, infos_path = Path(cache_dir), Path(nusc), Path(infos_path)
    image_size = tuple(int(v) for v in config.image_size)
    want = {"infos": str(infos_path.resolve()), "gt": None if gt is None else str(Path(gt).resolve()),
            "image_size": list(image_size)}
    man = cache_dir / "manifest.json"
    if man.exists():
        got = json.loads(man.read_text())
        if got.get("source") == want and got.get("version") == CACHE_VERSION \
                and got.get("protocol") == protocol.name:
            log.info("training cache %s reused", cache_dir)
            return TrainCache(cache_dir)
        log.info("training cache %s is for other inputs: rebuilding", cache_dir)
    data = safe_load(infos_path)
    infos = data.get("infos") if isinstance(data, dict) else data
    if not isinstance(infos, list) or not infos:
        raise UserError(f"{infos_path}: no infos (expected a dict with a non-empty list 'infos')")
    check_infos(infos, infos_path)
    by_token = {str(i["token"]): i for i in infos}
    store = None
    if gt is not None:
        store = read_gt_store(gt)
    records = records_from_infos(infos_path, nusc)
    frames = _LazyFrames(records, image_size)
    try:
        cache = build_cache(frames, by_token, store, cache_dir, image_size, nusc, protocol, progress=progress)
    except BaseException:
        _remove_partial(cache_dir)  # a cache without its manifest is of no use to anyone
        raise
    m = json.loads(man.read_text())
    m["source"] = want
    m["split"] = split
    with atomic_write(man, "w") as f:
        json.dump(m, f, indent=1)
    return cache


# what a training cache reads from each info (GT boxes, lidar sweep, lidar -> ego)
INFO_FIELDS = ("token", "lidar_path", "gt_boxes", "gt_names", "lidar2ego_rotation", "lidar2ego_translation")
CACHE_FILES = ("images.u8", "depth.f16", "meta.npz")


def check_infos(infos: list, where) -> None:
    """One line naming the file, the sample and the field an info lacks (before any work)."""
    for i, info in enumerate(infos):
        if not isinstance(info, dict):
            raise UserError(f"{where}: infos[{i}] is a {type(info).__name__}, not a dict")
        missing = [k for k in INFO_FIELDS if k not in info]
        if missing:
            sample = info.get("token", f"infos[{i}]")
            raise UserError(f"{where}: sample {sample}: field {missing[0]} missing (training needs "
                             f"{', '.join(INFO_FIELDS)})")
        n = len(np.asarray(info["gt_names"]).reshape(-1))
        shape = np.shape(info["gt_boxes"])
        if shape != (n, 7) and not (n == 0 and np.size(info["gt_boxes"]) == 0):
            raise UserError(f"{where}: sample {info['token']}: field gt_boxes has shape {shape}, expected "
                             f"({n}, 7) for its {n} gt_names")


def _remove_partial(cache_dir: Path) -> None:
    if (cache_dir / "manifest.json").exists():
        return
    for name in CACHE_FILES:
        (cache_dir / name).unlink(missing_ok=True)
    for tmp in cache_dir.glob(".*.tmp"):
        tmp.unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        cache_dir.rmdir()  # only if nothing else is in it


class _LazyFrames:
    """Frames decoded one at a time (the whole split never sits in memory)."""

    def __init__(self, records, image_size):
        self.records, self.image_size = records, image_size

    def __len__(self):
        return len(self.records)

    def __iter__(self):
        from guide_bench.model.data import load_frame  # noqa: PLC0415

        for rec in self.records:
            yield load_frame(rec, self.image_size)
