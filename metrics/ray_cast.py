"""Lidar-like rays through a semantic grid, as SparseOcc's RayIoU casts them (RAYMETRICS.md).

Rays: 39 pitches x 360 azimuths of unit directions (float32) from each origin. Casting is a
voxel walk (Amanatides-Woo) in voxel units: origin and end point ``origin + direction`` are
rounded to float32, the walk runs in float64, starts in the voxel ``int()`` of the origin
(truncation toward zero), takes at most 1001 steps, and ends at the first occupied voxel
(label != free) or when it leaves the grid. Its distance is where the ray exits that voxel
(the far face), ``f32(f32(t) * f32(0.4))`` in metres. A ray that hits nothing returns the
grid-exit distance and the last voxel inside; one that never enters the grid returns
distance ``-1 * 0.4`` and voxel (0, 0, 0), as the CUDA kernel leaves its outputs.
Equal step parameters step z before y before x, so a ray through an edge or a corner
visits the neighbour voxels at zero length (and can hit them).
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
from numba import njit, prange

MAX_STEP = 1000  # the kernel breaks once its step count exceeds this: 1001 steps
N_AZIMUTH = 360
F32 = np.float32
_BIG = np.finfo(np.float64).max  # DBL_MAX: an axis the ray never steps along
_CHUNK = 1024  # rays per parallel task


@cache
def _lidar_rays() -> np.ndarray:
    pitch = [-(math.pi / 2 - math.atan(k + 1)) for k in range(10)]
    while pitch[-1] < 0.21:  # the nuScenes lidar's upper field of view
        pitch.append(pitch[-1] + (pitch[-1] - pitch[-2]))
    out = []
    for p in pitch:  # scalar numpy calls, one direction at a time, as the released loop does
        for deg in np.arange(0, N_AZIMUTH, 1):
            a = np.deg2rad(deg)
            out.append((np.cos(p) * np.cos(a), np.cos(p) * np.sin(a), np.sin(p)))
    rays = np.array(out, dtype=F32)
    rays.setflags(write=False)
    return rays


def lidar_rays() -> np.ndarray:
    """(14040, 3) float32 unit directions, pitch-major (39 pitches from -45 to +12.55 deg)."""
    return _lidar_rays()


def to_voxel_units(points_m: np.ndarray, range_min, voxel_size: float) -> np.ndarray:
    """``f32((p - range_min) / f32(voxel_size))`` with the subtraction and division in float64."""
    lo = np.asarray(range_min, F32).astype(np.float64)
    return ((np.asarray(points_m, np.float64) - lo) / np.float64(F32(voxel_size))).astype(F32)


def ray_endpoints(origins_m: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """(T, R, 3) float64 end points ``origin + direction`` (float32 directions, float64 origins)."""
    rays = np.asarray(rays, F32).astype(np.float64)
    return rays[None, :, :] + np.asarray(origins_m, np.float64)[:, None, :]


@njit(cache=True, inline="always", error_model="numpy")
def _axis(o, d):
    """Step sign, first boundary parameter and parameter per voxel along one axis."""
    step = 1 if d >= 0.0 else -1
    if d != 0.0:
        v = int(o)
        bound = v + (0 if step < 0 else 1)
        return step, (bound - o) / d, step / d
    return step, _BIG, _BIG


@njit(cache=True, inline="always", error_model="numpy")
def _cast_one(occ, want, nx, ny, nz, xo, yo, zo, xe, ye, ze, out_d, out_f, n):
    """Walk one ray through a grid of occupancy bits; for every bit in ``want`` (bit k: grid
    k occupied) write the exit distance (voxel units) and flat index of its first occupied
    voxel to ``out_d[n, k]``, ``out_f[n, k]``, or those of the last voxel inside if it has
    none, or (-1, 0) if the ray never enters the grid. The path does not depend on the
    occupancy, so one walk serves every grid: it ends when all of them are hit.

    Outside the grid (an origin beyond it) every step checks all three axes; once inside,
    only the axis just stepped can leave it, and the flat index moves with the voxel."""
    nbits = out_d.shape[1]
    rx, ry, rz = xe - xo, ye - yo, ze - zo
    norm = math.sqrt(rx * rx + ry * ry + rz * rz)
    dx, dy, dz = rx / norm, ry / norm, rz / norm
    sx, tx, ddx = _axis(xo, dx)
    sy, ty, ddy = _axis(yo, dy)
    sz, tz, ddz = _axis(zo, dz)
    vx, vy, vz = int(xo), int(yo), int(zo)
    for k in range(nbits):
        out_d[n, k] = -1.0
        out_f[n, k] = 0
    steps = 0
    while not (0 <= vx < nx and 0 <= vy < ny and 0 <= vz < nz):  # not yet in the grid
        if tx < ty:
            if tx < tz:
                vx += sx
                tx += ddx
            else:
                vz += sz
                tz += ddz
        elif ty < tz:
            vy += sy
            ty += ddy
        else:
            vz += sz
            tz += ddz
        steps += 1
        if steps > MAX_STEP:
            return
    f = (vx * ny + vy) * nz + vz
    fx, fy = sx * ny * nz, sy * nz
    found = 0
    while True:  # in the grid: f is the current voxel
        if tx < ty:
            if tx < tz:
                d = tx
                tx += ddx
                vx += sx
                out = vx < 0 or vx >= nx
                step_f = fx
            else:
                d = tz
                tz += ddz
                vz += sz
                out = vz < 0 or vz >= nz
                step_f = sz
        elif ty < tz:
            d = ty
            ty += ddy
            vy += sy
            out = vy < 0 or vy >= ny
            step_f = fy
        else:
            d = tz
            tz += ddz
            vz += sz
            out = vz < 0 or vz >= nz
            step_f = sz
        steps += 1
        new = occ[f] & want & ~found
        if new:
            for k in range(nbits):
                if new & (1 << k):
                    out_d[n, k] = d
                    out_f[n, k] = f
            found |= new
        if found == want or out or steps > MAX_STEP:
            for k in range(nbits):
                if not found & (1 << k):  # no hit: the last voxel inside
                    out_d[n, k] = d
                    out_f[n, k] = f
            return
        f += step_f


@njit(cache=True, inline="always", error_model="numpy")
def _cast_ray(occ, want, nx, ny, nz, origins, ends, vs, dist, voxel, walk_d, n):
    """Ray n (origin n // R, direction n % R): its distances in metres, float32 as the kernel."""
    R = ends.shape[1]
    t, r = n // R, n % R
    _cast_one(occ, want, nx, ny, nz, np.float64(origins[t, 0]), np.float64(origins[t, 1]),
              np.float64(origins[t, 2]), np.float64(ends[t, r, 0]), np.float64(ends[t, r, 1]),
              np.float64(ends[t, r, 2]), walk_d, voxel, n)
    for k in range(dist.shape[1]):
        dist[n, k] = np.float32(np.float32(walk_d[n, k]) * vs)


@njit(cache=True, nogil=True, error_model="numpy")
def _cast_range(occ, want, nx, ny, nz, origins, ends, vs, dist, voxel, walk_d, lo, hi):
    for n in range(lo, hi):
        _cast_ray(occ, want, nx, ny, nz, origins, ends, vs, dist, voxel, walk_d, n)


@njit(cache=True, parallel=True, error_model="numpy")
def _cast(occ, want, nx, ny, nz, origins, ends, vs, dist, voxel):
    # prange over chunks of rays, each a plain loop over _cast_range (the calling-thread kernel's
    # loop); as fast as a prange over single rays (measured), one loop body for both kernels
    walk_d = np.empty(dist.shape, np.float64)
    n = ends.shape[0] * ends.shape[1]
    n_chunks = (n + _CHUNK - 1) // _CHUNK
    for c in prange(n_chunks):
        _cast_range(occ, want, nx, ny, nz, origins, ends, vs, dist, voxel, walk_d, c * _CHUNK,
                    min(n, (c + 1) * _CHUNK))


@njit(cache=True, nogil=True, error_model="numpy")
def _cast_serial(occ, want, nx, ny, nz, origins, ends, vs, dist, voxel):
    """_cast on the calling thread, without the GIL: evaluate_rays runs samples on threads."""
    walk_d = np.empty(dist.shape, np.float64)
    n = ends.shape[0] * ends.shape[1]
    _cast_range(occ, want, nx, ny, nz, origins, ends, vs, dist, voxel, walk_d, 0, n)


@njit(cache=True, nogil=True, error_model="numpy")
def _end_points(origins_m, rays, lo, vs, out):
    for t in range(out.shape[0]):
        for r in range(out.shape[1]):
            for a in range(3):
                out[t, r, a] = np.float32((np.float64(rays[r, a]) + origins_m[t, a] - lo[a]) / vs)


def lidar_end_points(origins_m: np.ndarray, rays: np.ndarray, range_min, voxel_size: float) -> np.ndarray:
    """``to_voxel_units(ray_endpoints(origins_m, rays), ...)`` in one pass without the GIL:
    (T, R, 3) float32 voxel units."""
    origins_m = np.ascontiguousarray(origins_m, np.float64).reshape(-1, 3)
    rays = np.ascontiguousarray(rays, F32).reshape(-1, 3)
    out = np.empty((len(origins_m), len(rays), 3), F32)
    _end_points(origins_m, rays, np.asarray(range_min, F32).astype(np.float64),
                np.float64(F32(voxel_size)), out)
    return out


def cast_rays(grids, shape, origins_vox: np.ndarray, ends_vox: np.ndarray,
              voxel_size: float, parallel: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Cast every ray of every origin through one or more flat C-order ``[x, y, z]`` occupancy
    grids (a list of up to 8; one walk per ray serves all of them).

    ``origins_vox`` (T, 3) and ``ends_vox`` (T, R, 3) are float32 voxel units (to_voxel_units).
    Returns (G, T * R) float32 distances in metres and (G, T * R) int64 flat voxel indices.
    ``parallel``: rays on numba's threads; False: on the calling thread, without the GIL.
    """
    nx, ny, nz = (int(s) for s in shape)
    grids = [np.asarray(g).reshape(-1) for g in grids]
    if not 1 <= len(grids) <= 8:
        raise ValueError(f"cast_rays takes 1 to 8 occupancy grids, got {len(grids)}")
    bits = np.zeros(nx * ny * nz, np.uint8)
    for k, g in enumerate(grids):
        if g.size != bits.size:
            raise ValueError(f"occupancy grid {k} has {g.size} voxels, grid {tuple(shape)} needs {bits.size}")
        bits |= (g != 0).astype(np.uint8) << k
    origins_vox = np.ascontiguousarray(origins_vox, dtype=F32)
    ends_vox = np.ascontiguousarray(ends_vox, dtype=F32)
    T = len(origins_vox)
    if origins_vox.shape != (T, 3) or ends_vox.ndim != 3 or ends_vox.shape[0] != T or ends_vox.shape[2] != 3:
        raise ValueError(f"origins {origins_vox.shape} and end points {ends_vox.shape}: "
                         "expected (T, 3) and (T, R, 3)")
    if not (np.isfinite(origins_vox).all() and np.isfinite(ends_vox).all()):
        raise ValueError("ray origins or end points are not finite")
    if (ends_vox == origins_vox[:, None, :]).all(axis=2).any():
        raise ValueError("a ray has zero length (end point equals its origin)")
    n, G = T * ends_vox.shape[1], len(grids)
    dist, voxel = np.empty((n, G), F32), np.empty((n, G), np.int64)
    if n:
        kernel = _cast if parallel else _cast_serial
        kernel(bits, np.uint8((1 << G) - 1), nx, ny, nz, origins_vox, ends_vox, F32(voxel_size), dist, voxel)
    return np.ascontiguousarray(dist.T), np.ascontiguousarray(voxel.T)
