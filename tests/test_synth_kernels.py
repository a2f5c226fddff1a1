"""The synthetic world's numba kernels against slow, obviously correct references."""

import numpy as np
import pytest

from benchmarks.reference.synth import fill_reference
from guide_bench.core.geometry import quat_to_matrix
from guide_bench.core.protocol import Grid
from guide_bench.synth import sensors, voxel

SMALL = Grid((-4.0, -4.0, -1.0), (4.0, 4.0, 2.2), 0.4, (20, 20, 8))


def walk_reference(occupied, origin, direction, grid):
    """Voxels a ray visits, one face crossing at a time, and whether it ends on an occupied voxel.

    Returns (visited list, ended) with ended in {"hit", "side", "top"}. Written independently of
    the kernel: the next crossing is recomputed from the current voxel's faces at every step.
    """
    lo = np.asarray(grid.range_min)
    vs = grid.voxel_size
    shape = grid.shape
    idx = [int(np.floor((origin[a] - lo[a]) / vs)) for a in range(3)]
    visited = []
    # crossing parameter of the next face on each axis, as the kernel accumulates it
    t_next, t_step, step = [], [], []
    for a in range(3):
        d = direction[a]
        if d > 0:
            t_next.append((lo[a] + (idx[a] + 1) * vs - origin[a]) / d)
            t_step.append(vs / d)
            step.append(1)
        elif d < 0:
            t_next.append((lo[a] + idx[a] * vs - origin[a]) / d)
            t_step.append(-vs / d)
            step.append(-1)
        else:
            t_next.append(np.inf)
            t_step.append(np.inf)
            step.append(0)
    while True:
        visited.append(tuple(idx))
        if occupied[tuple(idx)]:
            return visited, "hit"
        axis = min(range(3), key=lambda a: (t_next[a], a))  # ties: x before y before z
        idx[axis] += step[axis]
        t_next[axis] += t_step[axis]
        if not 0 <= idx[axis] < shape[axis]:
            return visited, "top" if axis == 2 else "side"


def cast_reference(occupied, origin, dirs, grid):
    mask = np.zeros(occupied.shape, np.uint8)
    hits = []
    for d in dirs:
        visited, ended = walk_reference(occupied, origin, d, grid)
        if ended == "hit":
            for v in visited:
                mask[v] = 1
            hits.append(np.ravel_multi_index(visited[-1], occupied.shape))
        else:
            hits.append(-1)
    return mask, np.array(hits)


def test_ray_hand_built_wall():
    """A wall at x voxel 15: a ray along +x from voxel (10, 10, 3) marks voxels 10..15, nothing after."""
    occ = np.zeros(SMALL.shape, bool)
    occ[15, :, :] = True
    origin = np.array([0.2, 0.2, 0.4])  # centre of voxel (10, 10, 3)
    mask, hits = voxel.cast_rays(occ, origin, np.array([[1.0, 0.0, 0.0]]), SMALL)
    assert mask.sum() == 15 - 10 + 1
    assert mask[10:16, 10, 3].all()
    assert hits[0] == np.ravel_multi_index((15, 10, 3), SMALL.shape)
    # straight up: leaves through the top without a return, marks nothing
    mask, hits = voxel.cast_rays(occ, origin, np.array([[0.0, 0.0, 1.0]]), SMALL)
    assert mask.sum() == 0 and hits[0] == -1
    # along -x: leaves through the side x = -4 without a hit, marks nothing (no return)
    mask, hits = voxel.cast_rays(occ, origin, np.array([[-1.0, 0.0, 0.0]]), SMALL)
    assert mask.sum() == 0 and hits[0] == -1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cast_rays_matches_reference(seed):
    rng = np.random.default_rng(seed)
    occ = rng.random(SMALL.shape) < 0.03
    occ[:, :, 0] = True  # a ground layer
    origin = np.array([0.13, -0.31, 0.77])
    occ[tuple(int(np.floor((origin[a] - SMALL.range_min[a]) / 0.4)) for a in range(3))] = False
    dirs = rng.standard_normal((300, 3))
    dirs[:20, 2] = 0.0  # axis-parallel components exercise the infinite steps
    dirs[20:30, :2] = 0.0
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    mask, hits = voxel.cast_rays(occ, origin, dirs, SMALL)
    ref_mask, ref_hits = cast_reference(occ, origin, dirs, SMALL)
    np.testing.assert_array_equal(hits, ref_hits)
    np.testing.assert_array_equal(mask, ref_mask)


def test_cast_rays_rejects_origin_outside():
    with pytest.raises(ValueError, match="outside the grid"):
        voxel.cast_rays(np.zeros(SMALL.shape, bool), [10.0, 0, 0], np.array([[1.0, 0, 0]]), SMALL)


@pytest.mark.parametrize("overlap", [False, True])
def test_fill_boxes_matches_reference(overlap):
    rng = np.random.default_rng(3)
    boxes = np.column_stack([rng.uniform(-4.5, 4.5, (40, 2)), rng.uniform(-1, 2.5, 40),
                             rng.uniform(0.1, 3.0, (40, 3)), rng.uniform(-np.pi, np.pi, 40)])
    sem = np.full(SMALL.shape, 255, np.uint8)
    owner = np.full(SMALL.shape, -1, np.int32)
    voxel.fill_boxes(sem, owner, boxes, np.arange(40), np.arange(40), SMALL, overlap=overlap)
    ref = fill_reference(boxes, SMALL, overlap)
    np.testing.assert_array_equal(sem, ref)
    np.testing.assert_array_equal(owner, np.where(ref == 255, -1, ref.astype(np.int32)))


def test_fill_boxes_hand_built():
    """A 0.3 m cube centred on a voxel corner: its faces stop 0.05 m short of the 8 centres around."""
    sem = np.zeros(SMALL.shape, np.uint8)
    owner = np.full(SMALL.shape, -1, np.int32)
    corner = [[0.0, 0.0, 0.2, 0.3, 0.3, 0.3, 0.0]]  # (0, 0, 0.2) is a corner of voxels 9..10 x 9..10 x 2..3
    voxel.fill_boxes(sem, owner, corner, [1], [7], SMALL)
    assert sem.sum() == 0
    voxel.fill_boxes(sem, owner, corner, [1], [7], SMALL, overlap=True)
    assert sem.sum() == 2 * 2 * 2 and (owner[9:11, 9:11, 2:4] == 7).all()
    # rotated by 45 degrees: the centres (+-0.2, +-0.2) lie 0.2 * sqrt(2) = 0.28 m along the square's
    # normals, beyond its half size 0.15 m, so still none inside
    sem[:] = 0
    voxel.fill_boxes(sem, owner, [[0.0, 0.0, 0.2, 0.3, 0.3, 0.3, np.pi / 4]], [1], [7], SMALL)
    assert sem.sum() == 0


def test_sensor_rays():
    rays = sensors.lidar_rays()
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    sweep = sensors.lidar_sweep_rays()
    assert sweep.sum() == sensors.LIDAR_BEAMS * sensors.LIDAR_AZIMUTHS
    el = np.rad2deg(np.arcsin(rays[sweep, 2]))
    assert np.isclose(el.min(), -30.67) and np.isclose(el.max(), 10.67)
    cam = sensors.cameras()[0]
    d = sensors.camera_rays(cam)
    # every ray projects back into the image
    pix = cam.intrinsic @ (cam.rotation.T @ d.T)
    u, v = pix[0] / pix[2], pix[1] / pix[2]
    assert (pix[2] > 0).all() and (u >= 0).all() and (u <= 1600).all() and (v >= 0).all() and (v <= 900).all()


def test_quaternion_round_trip():
    for cam in sensors.cameras():
        r = quat_to_matrix(sensors.quat_from_matrix(cam.rotation))
        np.testing.assert_allclose(r, cam.rotation, atol=1e-12)


def test_trace_sweep_hand_built():
    """4 azimuths (45, 135, 225, 315 degrees), elevations 0 and -30 degrees, origin 2 m above ground."""
    box = [[5.0, 5.0, 2.0, 2.0, 2.0, 2.0, 0.0]]  # its corner (4, 4) faces the 45-degree ray
    t = voxel.trace_sweep([0.0, 0.0, 2.0], np.deg2rad([0.0, -30.0]), 4, box, 0.0, 80.0)
    assert t.shape == (8,)
    assert np.isclose(t[0], 4 * np.sqrt(2))  # elevation 0, azimuth 45: enters at the corner
    assert np.allclose(t[1:4], 80.0)  # the other horizontal rays see nothing
    assert np.allclose(t[4:], 2 / np.sin(np.deg2rad(30)))  # the -30 degree rays reach the ground at 4 m


def trace_reference(origin, elev, n_az, boxes, ground_z, max_range):
    out = []
    for e in elev:
        for a in range(n_az):
            az = (a + 0.5) * 2 * np.pi / n_az
            d = np.array([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)])
            best = max_range
            if d[2] < 0:
                best = min(best, (ground_z - origin[2]) / d[2])
            for cx, cy, cz, ln, w, h, yaw in boxes:
                # ray in the box frame, then the slab interval on each axis
                r = np.array([[np.cos(yaw), np.sin(yaw), 0], [-np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
                o = r @ (np.asarray(origin) - [cx, cy, cz])
                dl = r @ d
                lo_t, hi_t = -np.inf, np.inf
                for k, half in enumerate((ln / 2, w / 2, h / 2)):
                    if dl[k] == 0:
                        if abs(o[k]) > half:
                            lo_t, hi_t = 1, 0
                        continue
                    ts = sorted(((-half - o[k]) / dl[k], (half - o[k]) / dl[k]))
                    lo_t, hi_t = max(lo_t, ts[0]), min(hi_t, ts[1])
                if lo_t <= hi_t and 0 < lo_t < best:
                    best = lo_t
            out.append(best)
    return np.array(out)


def test_trace_sweep_matches_reference():
    rng = np.random.default_rng(5)
    boxes = np.column_stack([rng.uniform(-30, 30, (60, 2)), rng.uniform(-0.5, 2.0, 60),
                             rng.uniform(0.3, 6.0, (60, 3)), rng.uniform(-np.pi, np.pi, 60)])
    elev = np.deg2rad(np.linspace(-30, 10, 9))
    origin = [0.9, 0.0, 1.84]
    t = voxel.trace_sweep(origin, elev, 180, boxes, -0.6, 80.0)
    np.testing.assert_allclose(t, trace_reference(origin, elev, 180, boxes, -0.6, 80.0), rtol=1e-9)
