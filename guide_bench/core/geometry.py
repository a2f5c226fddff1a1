"""Quaternion helpers (w, x, y, z; Hamilton convention, as nuScenes and pyquaternion) and the
voxels of an oriented box."""

from __future__ import annotations

import numpy as np


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) quaternions."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, np.float64), -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations of (..., 4) quaternions, normalised first (as pyquaternion does)."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=-2)


def yaw_of_quat(q) -> float:
    """Heading (rotation about z) of a quaternion, as nuScenes' ``quaternion_yaw``."""
    w, x, y, z = q
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def rows_times(x: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``x @ m`` for (n, 3) rows and a 3x3 matrix, as three products summed in a fixed order.

    BLAS's ``@`` may round differently with the batch size, the memory alignment or the
    process (seen: 1e-16 m box differences between worker processes), which would make GT
    files depend on how a run was split; elementwise numpy arithmetic does not.
    """
    x = np.asarray(x, np.float64)
    m = np.asarray(m, np.float64)
    return x[:, 0:1] * m[0] + x[:, 1:2] * m[1] + x[:, 2:3] * m[2]


def box_voxel_mask(box, grid) -> tuple[tuple[slice, slice, slice], np.ndarray]:
    """Voxels whose centre is inside an ego-frame box (inclusive): a window and a boolean mask in it."""
    lo = np.asarray(grid.range_min)
    vs = grid.voxel_size
    shape = np.asarray(grid.shape)
    cx, cy, cz, ln, w, h, yaw = box
    r = 0.5 * np.hypot(ln, w)
    a = np.clip(np.floor((np.array([cx - r, cy - r, cz - 0.5 * h]) - lo) / vs).astype(int), 0, shape)
    b = np.clip(np.floor((np.array([cx + r, cy + r, cz + 0.5 * h]) - lo) / vs).astype(int) + 1, 0, shape)
    xs = lo[0] + (np.arange(a[0], b[0]) + 0.5) * vs - cx
    ys = lo[1] + (np.arange(a[1], b[1]) + 0.5) * vs - cy
    zs = lo[2] + (np.arange(a[2], b[2]) + 0.5) * vs - cz
    c, s = np.cos(yaw), np.sin(yaw)
    u = c * xs[:, None] + s * ys[None, :]
    v = -s * xs[:, None] + c * ys[None, :]
    inside_xy = (np.abs(u) <= 0.5 * ln) & (np.abs(v) <= 0.5 * w)
    inside = inside_xy[:, :, None] & (np.abs(zs) <= 0.5 * h)[None, None, :]
    return (slice(a[0], b[0]), slice(a[1], b[1]), slice(a[2], b[2])), inside
