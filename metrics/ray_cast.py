"""Lidar-like rays through a semantic grid, as SparseOcc's RayIoU casts them (docs/ray_metrics.md).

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

from guide_bench.core.errors import UserError
from metrics._ray_walk import MAX_FACES, walk_range

N_AZIMUTH = 360
F32 = np.float32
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


@njit(cache=True, parallel=True, error_model="numpy")
def _cast(occ, want, nx, ny, nz, origins, ends, vs, dist, voxel):
    n = ends.shape[0] * ends.shape[1]
    n_chunks = (n + _CHUNK - 1) // _CHUNK
    for c in prange(n_chunks):
        lo = c * _CHUNK
        walk_range(occ, want, nx, ny, nz, origins, ends, vs, dist, voxel, lo, min(n, lo + _CHUNK))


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


@njit(cache=True, nogil=True, error_model="numpy")
def _bad_ray(origins, ends):
    """The first problem of the rays as a code: 1 not finite, 2 of zero length, 0 none."""
    R = ends.shape[1]
    e = ends.reshape(-1)
    for t in range(origins.shape[0]):
        x, y, z = origins[t, 0], origins[t, 1], origins[t, 2]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            return 1
        for i in range(3 * t * R, 3 * (t + 1) * R, 3):
            if not (np.isfinite(e[i]) and np.isfinite(e[i + 1]) and np.isfinite(e[i + 2])):
                return 1
            if e[i] == x and e[i + 1] == y and e[i + 2] == z:
                return 2
    return 0


@njit(cache=True, nogil=True)
def occupancy_bits(a, b, free):
    """Per voxel: bit 0 ``a != free``, bit 1 ``b != free`` (flat label grids; b may be empty)."""
    out = np.empty(len(a), np.uint8)
    for i in range(len(a)):
        out[i] = (a[i] != free) | ((len(b) > 0 and b[i] != free) << 1)
    return out


def check_rays(origins_vox: np.ndarray, ends_vox: np.ndarray) -> None:
    """ValueError unless every origin and end point is finite and no ray has zero length."""
    bad = _bad_ray(origins_vox, ends_vox)
    if bad:
        raise UserError("ray origins or end points are not finite" if bad == 1
                         else "a ray has zero length (end point equals its origin)")


def cast_rays(grids, shape, origins_vox: np.ndarray, ends_vox: np.ndarray,
              voxel_size: float, parallel: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Cast every ray of every origin through one or more flat C-order ``[x, y, z]`` occupancy
    grids (a list of up to 8; one walk per ray serves two of them).

    ``origins_vox`` (T, 3) and ``ends_vox`` (T, R, 3) are float32 voxel units (to_voxel_units).
    Returns (G, T * R) float32 distances in metres and (G, T * R) int64 flat voxel indices.
    ``parallel``: rays on numba's threads; False: on the calling thread, without the GIL.
    """
    nx, ny, nz = (int(s) for s in shape)
    if not all(0 < s <= MAX_FACES for s in (nx, ny, nz)):
        raise UserError(f"grid {tuple(shape)}: each dimension must be 1 to {MAX_FACES}")
    grids = [np.asarray(g).reshape(-1) for g in grids]
    if not 1 <= len(grids) <= 8:
        raise UserError(f"cast_rays takes 1 to 8 occupancy grids, got {len(grids)}")
    n_vox = nx * ny * nz
    for k, g in enumerate(grids):
        if g.size != n_vox:
            raise UserError(f"occupancy grid {k} has {g.size} voxels, grid {tuple(shape)} needs {n_vox}")
    origins_vox = np.ascontiguousarray(origins_vox, dtype=F32)
    ends_vox = np.ascontiguousarray(ends_vox, dtype=F32)
    T = len(origins_vox)
    if origins_vox.shape != (T, 3) or ends_vox.ndim != 3 or ends_vox.shape[0] != T or ends_vox.shape[2] != 3:
        raise UserError(f"origins {origins_vox.shape} and end points {ends_vox.shape}: "
                         "expected (T, 3) and (T, R, 3)")
    check_rays(origins_vox, ends_vox)
    n = T * ends_vox.shape[1]
    dist, voxel = np.empty((len(grids), n), F32), np.empty((len(grids), n), np.int64)
    for k in range(0, len(grids), 2):  # the walker follows two grids (bits 0 and 1)
        pair = grids[k:k + 2]
        bits = occupancy_bits(pair[0], pair[1] if len(pair) == 2 else pair[0][:0], 0)  # occupied: != 0
        walk(bits, len(pair), shape, origins_vox, ends_vox, voxel_size, dist[k:k + 2], voxel[k:k + 2],
             parallel)
    return dist, voxel


def walk(bits: np.ndarray, n_grids: int, shape, origins_vox: np.ndarray, ends_vox: np.ndarray,
         voxel_size: float, dist: np.ndarray, voxel: np.ndarray, parallel: bool = True) -> None:
    """cast_rays for checked inputs: the rays through bits 0 (and 1, ``n_grids`` = 2) of the
    uint8 grid ``bits`` into ``dist`` and ``voxel`` (n_grids, T * R)."""
    nx, ny, nz = (int(s) for s in shape)
    n = ends_vox.shape[0] * ends_vox.shape[1]
    if not (bits.dtype == np.uint8 and bits.shape == (nx * ny * nz,) and n_grids in (1, 2)
            and all(0 < s <= MAX_FACES for s in (nx, ny, nz))
            and dist.shape == voxel.shape == (n_grids, n) and dist.dtype == F32 and voxel.dtype == np.int64):
        raise UserError("walk: bits must be a flat uint8 grid, dist and voxel (n_grids, T * R) "
                         "float32 and int64")
    if n:
        args = (bits, (1 << n_grids) - 1, nx, ny, nz, origins_vox, ends_vox, F32(voxel_size), dist, voxel)
        if parallel:
            _cast(*args)
        else:
            walk_range(*args, 0, n)
