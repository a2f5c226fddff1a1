"""Hand-built inputs for the build-gt tests: samples, boxes with faces on voxel centres, files."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from gt_builder.loaders import SampleInput
from guide_bench.core.geometry import voxel_centres
from guide_bench.core.protocol import load_protocol

P = load_protocol()
CX, CY, CZ = voxel_centres(P.grid)
SHAPE = P.grid.shape
OCC = {name: i for i, name in enumerate(P.occ3d_classes)}
FREE = OCC["free"]
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def box_on_centres(x, y, z, yaw_free=False):
    """Infos box (LIDAR = ego frame) whose faces lie exactly on the float32 centres of voxels
    x[0] and x[1] (and y, z): with the inclusive test it holds voxels x[0]..x[1] etc.

    yaw -pi/2 makes the devkit Box axis-aligned with an exact identity rotation, so every
    quantity of the inside test is exact in float64 (float32 centres, dyadic halves)."""
    lo = np.array([CX[x[0]], CY[y[0]], CZ[z[0]]], np.float64)
    hi = np.array([CX[x[1]], CY[y[1]], CZ[z[1]]], np.float64)
    c, size = (lo + hi) / 2, hi - lo
    # Box size (w, l, h) = infos (l, w, h) is taken along the Box's (y, x, z): l runs along y.
    return [c[0], c[1], c[2], size[1], size[0], size[2], -np.pi / 2]


def box_on_bounds(x, y, z):
    """Infos box whose faces lie on voxel boundaries: it holds voxels x[0]..x[1] etc., and
    every voxel centre is 0.2 m from its faces (no rounding question)."""
    g = P.grid
    lo = np.array(g.range_min) + np.array([x[0], y[0], z[0]]) * g.voxel_size
    hi = np.array(g.range_min) + (np.array([x[1], y[1], z[1]]) + 1) * g.voxel_size
    c, size = (lo + hi) / 2, hi - lo
    return [c[0], c[1], c[2], size[1], size[0], size[2], -np.pi / 2]


def sample(boxes, names, inst=None, npts=None, token="s0", scene="scene-0001", timestamp=0,
           l2e_q=IDENTITY, l2e_t=(0.0, 0.0, 0.0), labels_path="", lidar_token=None) -> SampleInput:
    n = len(boxes)
    return SampleInput(
        token=token, lidar_token=lidar_token or f"lidar-{token}", scene_name=scene,
        scene_token=f"st-{scene}", timestamp=timestamp,
        ego2global_translation=np.array([100.0, 200.0, 0.0]), ego2global_rotation=IDENTITY.copy(),
        lidar2ego_translation=np.asarray(l2e_t, np.float64), lidar2ego_rotation=np.asarray(l2e_q, np.float64),
        gt_boxes=np.array(boxes, np.float64).reshape(n, 7), names=np.array(names, dtype=str).reshape(n),
        instance_inds=np.array(inst if inst is not None else range(n), np.int64).reshape(n),
        num_lidar_pts=np.array(npts if npts is not None else [5] * n, np.int64).reshape(n),
        ann_tokens=np.array([f"ann-{token}-{i}" for i in range(n)], dtype=str).reshape(n),
        labels_path=labels_path, where=f"test sample {token}",
    )


def grid(fill=FREE, dtype=np.uint8):
    return np.full(SHAPE, fill, dtype)


def write_occ3d(path: Path, semantics, mask_camera=None, mask_lidar=None) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    ones = np.ones(SHAPE, np.uint8)
    np.savez_compressed(path, semantics=semantics,
                        mask_lidar=ones if mask_lidar is None else mask_lidar,
                        mask_camera=ones if mask_camera is None else mask_camera)
    return path


def info_of(s: SampleInput) -> dict:
    """The mmdet3d infos entry of a sample (what --infos reads)."""
    return {
        "token": s.token, "lidar_token": s.lidar_token, "timestamp": s.timestamp,
        "scene_token": s.scene_token, "scene_name": s.scene_name,
        "gt_boxes": s.gt_boxes, "gt_names": s.names, "instance_inds": s.instance_inds,
        "num_lidar_pts": s.num_lidar_pts, "ann_tokens": s.ann_tokens,
        "lidar2ego_translation": list(s.lidar2ego_translation),
        "lidar2ego_rotation": list(s.lidar2ego_rotation),
        "ego2global_translation": list(s.ego2global_translation),
        "ego2global_rotation": list(s.ego2global_rotation),
    }


def small_dataset(root: Path, n_samples: int = 5, seed: int = 0):
    """``n_samples`` hand-built samples over two scenes: Occ3D files + an infos pickle.
    Returns (samples, occ3d_dir, infos_path)."""
    rng = np.random.default_rng(seed)
    occ3d = root / "gts"
    samples = []
    for k in range(n_samples):
        scene = f"scene-{1 + k // 3:04d}"
        token = f"tok{k:02d}"
        sem = grid()
        sem[:, :, 0] = OCC["driveable_surface"]
        boxes, names = [], []
        for b in range(4):
            x0, y0 = rng.integers(20, 170, 2)
            dx, dy, dz = rng.integers(1, 6, 3)
            boxes.append(box_on_bounds((x0, x0 + dx), (y0, y0 + dy), (1, 1 + dz)))
            name = ["car", "pedestrian", "vehicle.truck", "movable_object.debris"][b]
            names.append(name)
            cls = OCC["truck"] if name == "vehicle.truck" else OCC.get(name, OCC["others"])
            sem[x0 - 1: x0 + dx + 2, y0: y0 + dy + 1, 1: 2 + dz] = cls
        cam = (rng.random(SHAPE) < 0.8).astype(np.uint8)
        path = write_occ3d(occ3d / scene / token / "labels.npz", sem, mask_camera=cam)
        samples.append(sample(boxes, names, inst=[10 * k + b for b in range(4)], npts=[3, 0, 2, 1],
                              token=token, scene=scene, timestamp=1_000_000 + 500_000 * (n_samples - k),
                              labels_path=str(path)))
    infos = root / "nuscenes_infos_val.pkl"
    with open(infos, "wb") as f:
        pickle.dump({"infos": [info_of(s) for s in samples], "metadata": {"version": "test"}}, f)
    return samples, occ3d, infos


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under root (relative path -> bytes), for same-bytes comparisons."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
