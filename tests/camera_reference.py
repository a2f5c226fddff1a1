"""Plain numpy reference of the camera renderer (tests and the render benchmark only).

Geometry is independent of the kernel: every shape is intersected with every pixel's ray
(vectorized slab test, no tiles, no distance-ordered early exit), and the ground class comes
from ``render.ground_classes`` (the function the Occ3D labels use), not from the kernel's
scalar copy of it. Shading then runs ``camera.shade``'s Python source pixel by pixel.
"""

from __future__ import annotations

import numpy as np

from guide_bench.synth import camera as C
from guide_bench.synth.render import ground_classes


def ray_boxes_reference(origin, d, boxes):
    """Nearest entry (t, index, axis) of rays d (M, 3) from ``origin`` into boxes (N, 7);
    index -1 where none is hit. Boxes containing the origin are not hit (as the kernel)."""
    table = C.box_table(np.asarray(boxes, np.float64).reshape(-1, 7), np.asarray(origin, np.float64))
    m = len(d)
    best = np.full(m, np.inf)
    best_i = np.full(m, -1, np.int64)
    best_axis = np.full(m, -1, np.int64)
    for i in range(len(table)):
        t, ax = _slab(table[i], d[:, 0], d[:, 1], d[:, 2], best)
        take = (t > 0) & (t < best)
        best = np.where(take, t, best)
        best_i = np.where(take, i, best_i)
        best_axis = np.where(take, ax, best_axis)
    return best, best_i, best_axis


def _slab(row, dx, dy, dz, t_max):
    c, s = row[C.COL_COS], row[C.COL_SIN]
    lx = c * dx + s * dy
    ly = -s * dx + c * dy
    t0 = np.zeros_like(dx)
    t1 = t_max.copy()
    axis = np.full(dx.shape, -1, np.int64)
    ok = np.ones(dx.shape, bool)
    for k, (o, d, h) in enumerate(((row[C.COL_OX], lx, row[C.COL_HL]), (row[C.COL_OY], ly, row[C.COL_HW]),
                                   (row[C.COL_OZ], dz, row[C.COL_HH]))):
        par = np.abs(d) < 1e-12
        ok &= ~(par & (abs(o) > h))
        safe = np.where(par, 1.0, d)
        ta = (-h - o) / safe
        tb = (h - o) / safe
        lo, hi = np.minimum(ta, tb), np.maximum(ta, tb)
        upd = ~par & (lo > t0)
        t0 = np.where(upd, lo, t0)
        axis = np.where(upd, k, axis)
        t1 = np.where(par, t1, np.minimum(t1, hi))
    ok &= (t0 <= t1) & (t0 > 0)
    return np.where(ok, t0, -1.0), axis


def render_reference(scene, inputs, camera, width, height, index):
    """(rgb, depth, shape) of one camera, as ``camera.render_camera`` returns them."""
    origin = np.ascontiguousarray(camera.translation, np.float64)
    rot = camera.rotation
    k = C.kinv_params(camera)
    py, px = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    cx = (px + 0.5 - k[0]) / k[1]
    cy = (py + 0.5 - k[2]) / k[3]
    dx = rot[0, 0] * cx + rot[0, 1] * cy + rot[0, 2]
    dy = rot[1, 0] * cx + rot[1, 1] * cy + rot[1, 2]
    dz = rot[2, 0] * cx + rot[2, 1] * cy + rot[2, 2]
    n = np.sqrt(dx * dx + dy * dy + dz * dz)
    dx, dy, dz, zstep = dx / n, dy / n, dz / n, 1.0 / n
    ground_z = inputs.road[17]
    with np.errstate(divide="ignore"):
        best = np.where(dz < 0, (ground_z - origin[2]) / np.where(dz < 0, dz, -1.0), np.inf)
    best_i = np.where(dz < 0, -1, -2).astype(np.int64)
    best_axis = np.full(best.shape, -1, np.int64)
    table = C.box_table(inputs.boxes, origin)
    for i in range(len(table)):
        t, ax = _slab(table[i], dx, dy, dz, best)
        take = (t > 0) & ((t < best) | ((t == best) & (i < best_i)))
        best = np.where(take, t, best)
        best_i = np.where(take, i, best_i)
        best_axis = np.where(take, ax, best_axis)
    gx = origin[0] + best * dx
    gy = origin[1] + best * dy
    u, v = C.road_uv.py_func(np.where(best_i == -1, gx, 0.0), np.where(best_i == -1, gy, 0.0), inputs.road)
    gcls = np.where(best_i == -1, ground_classes(scene, u, v), -1)
    seed = C.camera_seed(inputs, index)
    rgb = np.zeros((height, width, 3))
    for y in range(height):
        for x in range(width):
            rgb[y, x] = C.shade.py_func(
                dx[y, x], dy[y, x], dz[y, x], best[y, x], int(best_i[y, x]), int(best_axis[y, x]),
                int(gcls[y, x]), origin, table, inputs.color, inputs.material, inputs.road, inputs.classes,
                inputs.sun, inputs.shadow, inputs.noise, seed, x, y)
    rgb = np.clip(np.floor(rgb + 0.5), 0, 255).astype(np.uint8)
    depth = np.where(best_i == -2, np.inf, best * zstep).astype(np.float32)
    return rgb, depth, best_i.astype(np.int32)
