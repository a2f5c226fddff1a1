"""Slow, obviously correct references for the synthetic world's kernels (tests and benchmarks)."""

from __future__ import annotations

import numpy as np


def cast_rays_reference(occupied, origin, dirs, grid):
    """All rays in lock step (numpy): the voxels each ray crosses up to its first occupied voxel.

    An independent re-implementation of the visibility rule: a ray that ends on an occupied voxel
    inside the grid marks every voxel it crossed and that one; a ray that leaves the grid marks nothing.
    """
    lo = np.asarray(grid.range_min)
    vs = grid.voxel_size
    shape = np.array(grid.shape)
    n = len(dirs)
    idx = np.tile(np.floor((origin - lo) / vs).astype(np.int64), (n, 1))
    with np.errstate(divide="ignore", invalid="ignore"):
        step = np.sign(dirs).astype(np.int64)
        t_step = np.where(dirs != 0, vs / np.abs(dirs), np.inf)
        bound = lo + (idx + (step > 0)) * vs
        t_next = np.where(dirs != 0, (bound - origin) / dirs, np.inf)
    path = [idx.copy()]
    active = np.ones(n, bool)
    ended_hit = np.zeros(n, bool)
    length = np.zeros(n, np.int64)  # voxels crossed while active
    for _ in range(int(shape.sum()) + 3):
        cur = path[-1]
        occ_now = active & occupied[cur[:, 0], cur[:, 1], cur[:, 2]]
        ended_hit |= occ_now
        length[active] += 1
        active &= ~occ_now
        if not active.any():
            break
        tx, ty, tz = t_next.T
        axis = np.where((tx <= ty) & (tx <= tz), 0, np.where(ty <= tz, 1, 2))
        nxt = cur.copy()
        rows = np.flatnonzero(active)
        nxt[rows, axis[rows]] += step[rows, axis[rows]]
        t_next[rows, axis[rows]] += t_step[rows, axis[rows]]
        out = ((nxt < 0) | (nxt >= shape)).any(1)
        active &= ~out
        nxt[out] = cur[out]
        path.append(nxt)
    mask = np.zeros(occupied.shape, np.uint8)
    for k, vox in enumerate(path):
        sel = ended_hit & (length > k)
        mask[vox[sel, 0], vox[sel, 1], vox[sel, 2]] = 1
    return mask


def _centres(grid):
    lo = np.asarray(grid.range_min)
    return [lo[a] + (np.arange(grid.shape[a]) + 0.5) * grid.voxel_size for a in range(3)]


def fill_reference(boxes, grid, overlap):
    """Per voxel and box, brute force: centre inside (inclusive), or square/rectangle separating axes.

    Voxel = index of the last box that covers it, 255 if none (``voxel.fill_boxes`` with classes
    0..N-1 into a grid of 255).
    """
    xs, ys, zs = np.meshgrid(*_centres(grid), indexing="ij")
    out = np.full(grid.shape, 255, np.uint8)
    hv = 0.5 * grid.voxel_size * (1 - 1e-6) if overlap else 0.0
    for i, (cx, cy, cz, ln, w, h, yaw) in enumerate(boxes):
        dx, dy, dz = xs - cx, ys - cy, zs - cz
        c, s = np.cos(yaw), np.sin(yaw)
        u, v = c * dx + s * dy, -s * dx + c * dy
        grow = hv * (abs(c) + abs(s))
        ok = (np.abs(u) <= 0.5 * ln + grow) & (np.abs(v) <= 0.5 * w + grow)
        ok &= np.abs(dx) <= 0.5 * (ln * abs(c) + w * abs(s)) + hv
        ok &= np.abs(dy) <= 0.5 * (ln * abs(s) + w * abs(c)) + hv
        ok &= np.abs(dz) <= 0.5 * h + hv
        out[ok] = i
    return out
