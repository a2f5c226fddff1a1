"""Numba kernels of the synthetic world: filling oriented boxes, casting rays, counting points.

A ray (Amanatides-Woo voxel walk) starts at a sensor inside the grid and visits voxels until the
first occupied one, which it visits too (Occ3D's visibility: free space up to the first
surface, and that surface). A ray that leaves the grid without hitting anything marks nothing:
through the top it saw the sky (no return), through a side (x or y face) its return lies outside
the grid.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from guide_bench.core.errors import UserError


@njit(cache=True)
def _fill_boxes(sem, owner, boxes, classes, owners, lo, vs, pad):
    """Voxels that box i covers get classes[i] and owners[i]; later boxes win.

    pad = 0: voxels whose centre is inside the box (inclusive). pad = half a voxel (minus a hair):
    every voxel the box overlaps (a separating-axis test), as Occ3D marks every voxel that holds
    a lidar point of the object.
    """
    nx, ny, nz = sem.shape
    for i in range(boxes.shape[0]):
        cx, cy, cz, ln, w, h, yaw = boxes[i]
        c, s = np.cos(yaw), np.sin(yaw)
        r = 0.5 * np.sqrt(ln * ln + w * w) + pad
        ac, as_ = abs(c), abs(s)
        ex = 0.5 * (ln * ac + w * as_) + pad
        ey = 0.5 * (ln * as_ + w * ac) + pad
        eu = 0.5 * ln + pad * (ac + as_)
        ev = 0.5 * w + pad * (ac + as_)
        ez = 0.5 * h + pad
        x0 = max(int(np.floor((cx - r - lo[0]) / vs)), 0)
        x1 = min(int(np.floor((cx + r - lo[0]) / vs)) + 1, nx)
        y0 = max(int(np.floor((cy - r - lo[1]) / vs)), 0)
        y1 = min(int(np.floor((cy + r - lo[1]) / vs)) + 1, ny)
        z0 = max(int(np.floor((cz - ez - lo[2]) / vs)), 0)
        z1 = min(int(np.floor((cz + ez - lo[2]) / vs)) + 1, nz)
        for ix in range(x0, x1):
            dx = lo[0] + (ix + 0.5) * vs - cx
            for iy in range(y0, y1):
                dy = lo[1] + (iy + 0.5) * vs - cy
                u = c * dx + s * dy
                v = -s * dx + c * dy
                if abs(u) > eu or abs(v) > ev or abs(dx) > ex or abs(dy) > ey:
                    continue
                for iz in range(z0, z1):
                    if abs(lo[2] + (iz + 0.5) * vs - cz) <= ez:
                        sem[ix, iy, iz] = classes[i]
                        owner[ix, iy, iz] = owners[i]


@njit(cache=True, inline="always")
def _axis_setup(o, d, start, lo, vs):
    """Step, parameter per voxel and first boundary parameter along one axis."""
    if d > 0:
        return 1, vs / d, (lo + (start + 1) * vs - o) / d
    if d < 0:
        return -1, -vs / d, (lo + start * vs - o) / d
    return 0, np.inf, np.inf


@njit(cache=True)
def _cast_rays(occupied, origin, dirs, lo, vs, mask, hits):
    """Mark in ``mask`` the voxels a ray crosses up to the voxel it hits (none if it hits nothing);
    hits[i] = flat index of the voxel ray i hit or -1. One walk per ray on flat indices: the
    voxels it visits are kept in ``path`` and marked only once it hits."""
    nx, ny, nz = occupied.shape
    occ, out = occupied.ravel(), mask.ravel()
    s0 = int(np.floor((origin[0] - lo[0]) / vs))
    s1 = int(np.floor((origin[1] - lo[1]) / vs))
    s2 = int(np.floor((origin[2] - lo[2]) / vs))
    if not (0 <= s0 < nx and 0 <= s1 < ny and 0 <= s2 < nz):
        return
    path = np.empty(nx + ny + nz + 1, np.int64)      # a walk moves one voxel per step, monotonically
    for r in range(dirs.shape[0]):
        sx, dtx, tx = _axis_setup(origin[0], dirs[r, 0], s0, lo[0], vs)
        sy, dty, ty = _axis_setup(origin[1], dirs[r, 1], s1, lo[1], vs)
        sz, dtz, tz = _axis_setup(origin[2], dirs[r, 2], s2, lo[2], vs)
        ix, iy, iz = s0, s1, s2
        f = (ix * ny + iy) * nz + iz
        hits[r] = -1
        n = 0
        while True:
            path[n] = f
            n += 1
            if occ[f]:
                hits[r] = f
                for k in range(n):
                    out[path[k]] = 1
                break
            if tx <= ty and tx <= tz:
                ix += sx
                tx += dtx
                if ix < 0 or ix >= nx:
                    break
                f += sx * ny * nz
            elif ty <= tz:
                iy += sy
                ty += dty
                if iy < 0 or iy >= ny:
                    break
                f += sy * nz
            else:
                iz += sz
                tz += dtz
                if iz < 0 or iz >= nz:
                    break
                f += sz


@njit(cache=True, inline="always")
def ray_box(ox, oy, oz, lx, ly, lz, hl, hw, hh, t_max):
    """Entry of a ray into an axis-aligned box (half sizes hl, hw, hh about the origin of its frame).

    The ray starts at (ox, oy, oz) with direction (lx, ly, lz), both in the box frame. Returns
    (t, axis): t > 0 the entry distance if the ray enters the box before t_max, else -1; axis
    0/1/2 the slab whose face it enters through (the face normal is -sign(direction) along it).
    A ray starting inside the box (entry at t <= 0) does not hit it. Shared by the lidar sweep
    and the camera renderer, so both see the same shapes.
    """
    t0, t1 = 0.0, t_max
    axis = -1
    for k in range(3):
        if k == 0:
            o, d, half_ext = ox, lx, hl
        elif k == 1:
            o, d, half_ext = oy, ly, hw
        else:
            o, d, half_ext = oz, lz, hh
        if abs(d) < 1e-12:
            if abs(o) > half_ext:
                return -1.0, -1
        else:
            ta = (-half_ext - o) / d
            tb = (half_ext - o) / d
            if ta > tb:
                ta, tb = tb, ta
            if ta > t0:
                t0 = ta
                axis = k
            t1 = min(t1, tb)
            if t0 > t1:
                return -1.0, -1
    if t0 > 0.0:
        return t0, axis
    return -1.0, -1


@njit(cache=True)
def _trace_sweep(origin, elev, n_az, boxes, ground_z, max_range, t_out, hit_out):
    """Range of each ray of a sweep to the nearest box (oriented, continuous) or the ground plane.

    Rays are elevation-major: ray e * n_az + a has elevation elev[e] and azimuth (a + 0.5) 2 pi / n_az.
    Each box is only tested against the azimuth bins its bounding circle covers. hit_out: index
    of the box hit, -1 for the ground or no hit.
    """
    n_el = elev.shape[0]
    d_az = 2.0 * np.pi / n_az
    ce = np.cos(elev)
    se = np.sin(elev)
    for e in range(n_el):
        for a in range(n_az):
            t = max_range
            if se[e] < 0:
                t = min(t, (ground_z - origin[2]) / se[e])
            t_out[e * n_az + a] = t
            hit_out[e * n_az + a] = -1
    for i in range(boxes.shape[0]):
        cx, cy, cz, ln, w, h, yaw = boxes[i]
        dx, dy = cx - origin[0], cy - origin[1]
        dist = np.sqrt(dx * dx + dy * dy)
        r = 0.5 * np.sqrt(ln * ln + w * w)
        if dist - r > max_range:
            continue
        if dist <= r:
            a0, a1 = 0, n_az
        else:
            phi = np.arctan2(dy, dx)
            half = np.arcsin(r / dist)
            a0 = int(np.floor((phi - half) / d_az - 0.5))
            a1 = int(np.ceil((phi + half) / d_az - 0.5)) + 1
        c, s = np.cos(yaw), np.sin(yaw)
        # origin in the box frame
        ox = c * (-dx) + s * (-dy)
        oy = -s * (-dx) + c * (-dy)
        oz = origin[2] - cz
        for ab in range(a0, a1):
            a = ab % n_az
            az = (a + 0.5) * d_az
            ca, sa = np.cos(az), np.sin(az)
            for e in range(n_el):
                gx, gy, gz = ce[e] * ca, ce[e] * sa, se[e]
                lx = c * gx + s * gy
                ly = -s * gx + c * gy
                t0, _ = ray_box(ox, oy, oz, lx, ly, gz, 0.5 * ln, 0.5 * w, 0.5 * h, t_out[e * n_az + a])
                if t0 > 0.0:
                    t_out[e * n_az + a] = t0
                    hit_out[e * n_az + a] = i


@njit(cache=True)
def _count_in_boxes(points, boxes, counts):
    """counts[j] += number of points inside box j (centre, l, w, h, yaw; inclusive faces)."""
    for j in range(boxes.shape[0]):
        cx, cy, cz, ln, w, h, yaw = boxes[j]
        c, s = np.cos(yaw), np.sin(yaw)
        r2 = 0.25 * (ln * ln + w * w)
        k = 0
        for i in range(points.shape[0]):
            dx = points[i, 0] - cx
            dy = points[i, 1] - cy
            if dx * dx + dy * dy > r2 or abs(points[i, 2] - cz) > 0.5 * h:
                continue
            if abs(c * dx + s * dy) <= 0.5 * ln and abs(-s * dx + c * dy) <= 0.5 * w:
                k += 1
        counts[j] += k


def fill_boxes(sem, owner, boxes, classes, owners, grid, overlap: bool = False, within: bool = False) -> None:
    """Write oriented boxes (N, 7: x, y, z, l, w, h, yaw in the grid frame) into ``sem``/``owner``.

    overlap=False: voxels with their centre inside a box; True: every voxel a box overlaps;
    within=True: only voxels whose whole cube lies inside a box (a negative pad: the box's
    extents shrink by the cube's half extent along each box axis).
    """
    boxes = np.ascontiguousarray(boxes, np.float64).reshape(-1, 7)
    half = 0.5 * float(grid.voxel_size)
    pad = -half * (1 + 1e-6) if within else half * (1 - 1e-6) if overlap else 0.0
    _fill_boxes(sem, owner, boxes, np.ascontiguousarray(classes, np.uint8),
                np.ascontiguousarray(owners, np.int32), np.asarray(grid.range_min, np.float64),
                float(grid.voxel_size), pad)


def cast_rays(occupied, origin, dirs, grid, mask=None):
    """Cast rays from ``origin`` (inside the grid) along ``dirs`` (N, 3); returns (mask, hits)."""
    occupied = np.ascontiguousarray(occupied, np.bool_)
    if mask is None:
        mask = np.zeros(occupied.shape, np.uint8)
    elif mask.shape != occupied.shape or mask.dtype != np.uint8 or not mask.flags.c_contiguous:
        raise UserError("mask must be a C-contiguous uint8 array of the grid's shape")
    origin = np.asarray(origin, np.float64)
    lo = np.asarray(grid.range_min, np.float64)
    inside = np.all((origin >= lo) & (origin < np.asarray(grid.range_max)))
    if not inside:
        raise UserError(f"ray origin {origin.tolist()} is outside the grid")
    hits = np.full(len(dirs), -1, np.int64)
    _cast_rays(occupied, origin, np.ascontiguousarray(dirs, np.float64), lo, float(grid.voxel_size),
               mask, hits)
    return mask, hits


def trace_sweep(origin, elevations, n_azimuths, boxes, ground_z, max_range, return_hits=False):
    """Ranges (E * A,) of a lidar sweep against oriented boxes and a ground plane (max_range: no hit).

    return_hits: also the index of the box each ray hit (-1: ground or nothing).
    """
    t = np.empty(len(elevations) * n_azimuths)
    hits = np.empty(len(t), np.int64)
    _trace_sweep(np.asarray(origin, np.float64), np.ascontiguousarray(elevations, np.float64),
                 int(n_azimuths), np.ascontiguousarray(boxes, np.float64).reshape(-1, 7), float(ground_z),
                 float(max_range), t, hits)
    return (t, hits) if return_hits else t


def count_in_boxes(points, boxes) -> np.ndarray:
    boxes = np.ascontiguousarray(boxes, np.float64).reshape(-1, 7)
    counts = np.zeros(len(boxes), np.int64)
    _count_in_boxes(np.ascontiguousarray(points, np.float64).reshape(-1, 3), boxes, counts)
    return counts
