"""A plain numpy ray caster: the slow, obviously-correct reference for metrics.ray_cast.

Written from RAYMETRICS.md and the released CUDA kernel's structure: every ray walks its
whole path (all rays one voxel per iteration, vectorised over rays), the voxels inside the
grid and their exit parameters are recorded, and only afterwards is the first occupied one
picked (the fast caster instead stops at the first occupied voxel).
"""

from __future__ import annotations

import numpy as np

MAX_STEP = 1000


def reference_cast(occ: np.ndarray, shape, origins_vox: np.ndarray, ends_vox: np.ndarray, voxel_size: float):
    """Same contract as metrics.ray_cast.cast_rays: (T * R,) float32 metres, (T * R,) int64 voxels."""
    nx, ny, nz = shape
    occ = np.asarray(occ).reshape(-1)
    T, R = ends_vox.shape[:2]
    o = np.repeat(origins_vox.astype(np.float64), R, axis=0)  # (N, 3)
    e = ends_vox.reshape(-1, 3).astype(np.float64)
    r = e - o
    norm = np.sqrt(r[:, 0] * r[:, 0] + r[:, 1] * r[:, 1] + r[:, 2] * r[:, 2])
    d = r / norm[:, None]
    v = np.trunc(o).astype(np.int64)  # int(): toward zero
    step = np.where(d >= 0, 1, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_max = np.where(d != 0, (v + (step > 0) - o) / d, np.finfo(np.float64).max)
        t_delta = np.where(d != 0, step / d, np.finfo(np.float64).max)
    n = len(o)
    was_inside = np.zeros(n, bool)
    hit = np.zeros(n, bool)
    out_d = np.full(n, -1.0)
    out_f = np.zeros(n, np.int64)
    live = np.arange(n)  # rays still walking
    for _ in range(MAX_STEP + 1):
        vl = v[live]
        inside = ((vl >= 0) & (vl < [nx, ny, nz])).all(axis=1)
        keep = inside | ~was_inside[live]  # left the grid after being in it: the walk is over
        live, vl, inside = live[keep], vl[keep], inside[keep]
        if not len(live):
            break
        f = (vl[:, 0] * ny + vl[:, 1]) * nz + vl[:, 2]
        tx, ty, tz = t_max[live, 0], t_max[live, 1], t_max[live, 2]
        axis = np.where(tx < ty, np.where(tx < tz, 0, 2), np.where(ty < tz, 1, 2))
        exit_d = t_max[live, axis]
        v[live, axis] += step[live, axis]
        t_max[live, axis] += t_delta[live, axis]
        rec = live[inside]
        was_inside[rec] = True
        # the recorded path: the last inside voxel so far, unless an occupied one came first
        take = inside & ~hit[live]
        out_d[live[take]] = exit_d[take]
        out_f[live[take]] = f[take]
        hit[live[take]] = occ[f[take]] != 0
    dist = (out_d.astype(np.float32) * np.float32(voxel_size)).astype(np.float32)
    return dist, out_f
