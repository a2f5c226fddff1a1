"""The synthetic world's kernels against numpy references, and one whole sample render.

    python -m benchmarks synth [--quick]
"""

from __future__ import annotations

import numpy as np

from benchmarks.harness import compare
from guide_bench.protocol import load_protocol
from guide_bench.synth import sensors, voxel
from guide_bench.synth.render import render
from guide_bench.synth.world import build_scene


def _cast_numpy(occupied, origin, dirs, grid):
    """Lock-step numpy voxel walk of all rays (the reference for ``voxel.cast_rays``)."""
    lo, vs, shape = np.asarray(grid.range_min), grid.voxel_size, np.array(grid.shape)
    n = len(dirs)
    idx = np.tile(np.floor((origin - lo) / vs).astype(np.int64), (n, 1))
    with np.errstate(divide="ignore", invalid="ignore"):
        step = np.sign(dirs).astype(np.int64)
        t_step = np.where(dirs != 0, vs / np.abs(dirs), np.inf)
        t_next = np.where(dirs != 0, (lo + (idx + (step > 0)) * vs - origin) / dirs, np.inf)
    path, active = [idx.copy()], np.ones(n, bool)
    hit = np.zeros(n, bool)
    length = np.zeros(n, np.int64)
    for _ in range(int(shape.sum()) + 3):
        cur = path[-1]
        now = active & occupied[cur[:, 0], cur[:, 1], cur[:, 2]]
        hit |= now
        length[active] += 1
        active &= ~now
        if not active.any():
            break
        tx, ty, tz = t_next.T
        axis = np.where((tx <= ty) & (tx <= tz), 0, np.where(ty <= tz, 1, 2))
        rows = np.flatnonzero(active)
        nxt = cur.copy()
        nxt[rows, axis[rows]] += step[rows, axis[rows]]
        t_next[rows, axis[rows]] += t_step[rows, axis[rows]]
        out = ((nxt < 0) | (nxt >= shape)).any(1)
        active &= ~out
        nxt[out] = cur[out]
        path.append(nxt)
    mask = np.zeros(occupied.shape, np.uint8)
    for k, vox in enumerate(path):
        sel = hit & (length > k)
        mask[vox[sel, 0], vox[sel, 1], vox[sel, 2]] = 1
    return mask


def _fill_numpy(boxes, grid):
    lo = np.asarray(grid.range_min)
    c = [lo[a] + (np.arange(grid.shape[a]) + 0.5) * grid.voxel_size for a in range(3)]
    xs, ys, zs = np.meshgrid(*c, indexing="ij")
    out = np.zeros(grid.shape, np.uint8)
    for i, (cx, cy, cz, ln, w, h, yaw) in enumerate(boxes):
        dx, dy = xs - cx, ys - cy
        u, v = np.cos(yaw) * dx + np.sin(yaw) * dy, -np.sin(yaw) * dx + np.cos(yaw) * dy
        out[(np.abs(u) <= ln / 2) & (np.abs(v) <= w / 2) & (np.abs(zs - cz) <= h / 2)] = i + 1
    return out


def run(quick: bool = False):
    grid = load_protocol().grid
    scene = build_scene("bench", 4, np.random.default_rng(0), 1.5)
    frame = render(scene, 1)
    occupied = frame.semantics != load_protocol().occ3d_index("free")
    origin = np.array(sensors.LIDAR_TRANSLATION)
    dirs = sensors.lidar_rays()
    if quick:
        dirs = dirs[::8]

    def check_mask(fast, ref):
        if not np.array_equal(fast, ref):
            raise AssertionError(f"ray masks differ in {(fast != ref).sum()} voxels")

    out = [compare(f"cast {len(dirs)} lidar rays (numba vs numpy lock-step)",
                   lambda: voxel.cast_rays(occupied, origin, dirs, grid)[0],
                   lambda: _cast_numpy(occupied, origin, dirs, grid), check_mask,
                   repeat=5, reference_repeat=2)]
    rng = np.random.default_rng(1)
    n = 20 if quick else 100
    boxes = np.column_stack([rng.uniform(-38, 38, (n, 2)), rng.uniform(-0.5, 2.0, n),
                             rng.uniform(0.3, 5.0, (n, 3)), rng.uniform(-np.pi, np.pi, n)])

    def fill():
        sem = np.zeros(grid.shape, np.uint8)
        voxel.fill_boxes(sem, np.zeros(grid.shape, np.int32), boxes, np.arange(1, n + 1), np.arange(n), grid)
        return sem

    def check_fill(fast, ref):
        if not np.array_equal(fast, ref):
            raise AssertionError("box fills differ")

    out.append(compare(f"fill {n} oriented boxes (numba vs numpy)", fill, lambda: _fill_numpy(boxes, grid),
                       check_fill, repeat=5, reference_repeat=2))
    out.append(compare("render one sample (ground, shapes, lidar + 6 camera masks, sweep)",
                       lambda: render(scene, 2), repeat=3 if quick else 5))
    return out
