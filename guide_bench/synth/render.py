"""Render one sample of a scene: Occ3D semantics, lidar and camera masks, lidar point counts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from guide_bench.synth import sensors, voxel
from guide_bench.synth.world import GROUND_Z, RENDER_RANGE, Scene


@dataclass
class Frame:
    semantics: np.ndarray  # uint8 (X, Y, Z)
    mask_lidar: np.ndarray
    mask_camera: np.ndarray
    ego: tuple[float, float, float]  # global x, y, yaw of the ego car
    ann: list[int]  # instance indices (into scene.instances) annotated in this sample, in order
    boxes_global: np.ndarray  # (A, 7) x, y, z, l, w, h, yaw of each annotation
    num_lidar_pts: np.ndarray  # (A,)
    n_voxels: np.ndarray  # (A,) voxels the object owns in the grid
    n_visible: np.ndarray  # (A,) of those inside mask_camera
    layout: _Layout | None = None  # the shapes of the sample (ego frame), for the camera renderer
    sweep: LidarSweep | None = None  # the sweep that gives num_lidar_pts


def _ego_transform(ego):
    """Global -> ego frame of a yaw-only pose (x, y, yaw)."""
    x, y, yaw = ego
    c, s = np.cos(yaw), np.sin(yaw)

    def apply(px, py):
        dx, dy = px - x, py - y
        return c * dx + s * dy, -s * dx + c * dy
    return apply


def ground_classes(scene: Scene, u, v) -> np.ndarray:
    """Occ3D ground class at road-frame points (u, v)."""
    p = scene.protocol
    out = np.full(np.shape(u), p.occ3d_index("terrain"), np.uint8)
    unseen = np.zeros(np.shape(u), bool)
    for side in (1, -1):
        on_side = (v * side) >= 0
        for u0, u1, cls, limit in scene.strips[side]:
            sel = on_side & (u >= u0) & (u < u1)
            out[sel] = cls
            unseen |= sel & (np.abs(v) > limit)
    half = np.where(v >= 0, scene.left_half, scene.right_half)
    av = np.abs(v)
    walk = av < half + scene.sidewalk
    road = av < half
    if scene.cross is not None:
        du = np.abs(u - scene.cross[0])
        walk |= du < scene.cross[1] + scene.sidewalk
        road |= du < scene.cross[1]
    # ground behind the facades is never seen by the lidar, so Occ3D leaves it free
    out[unseen & ~walk] = p.occ3d_index("free")
    out[walk] = p.occ3d_index("sidewalk")
    out[road] = p.occ3d_index("driveable_surface")
    if scene.median:
        island = av < 0.8
        if scene.cross is not None:  # the median stops at the cross street
            island &= np.abs(u - scene.cross[0]) >= scene.cross[1]
        out[island] = p.occ3d_index("other_flat")
    return out


def _ego_boxes(boxes_road, scene, to_ego):
    """Road-frame boxes (N, 7) -> ego-frame boxes."""
    gx, gy = scene.to_global(boxes_road[:, 0], boxes_road[:, 1])
    ex, ey = to_ego(gx, gy)
    out = boxes_road.copy()
    out[:, 0], out[:, 1] = ex, ey
    return out


@dataclass
class LidarSweep:
    points: np.ndarray  # (N, 3) ego frame: returns of one 32-beam sweep
    ring: np.ndarray  # (N,) beam index, 0 = lowest
    hit: np.ndarray  # (N,) index into the layout's shapes (static boxes, then parts), -1 = ground


@dataclass
class _Layout:
    ego: tuple[float, float, float]
    static_boxes: np.ndarray  # (S, 7) ego frame
    static_classes: np.ndarray
    parts: np.ndarray  # (P, 7) ego frame
    part_classes: np.ndarray
    part_owner: np.ndarray  # position of the part's instance in ``ann``
    ann: list[int]
    ann_boxes: np.ndarray  # (A, 7) global frame
    static_index: np.ndarray  # (S,) index of each static box in scene.static_boxes

    def shapes(self) -> np.ndarray:
        """All shapes of the sample, static boxes first: what the lidar and the cameras see."""
        return np.concatenate([self.static_boxes, self.parts])


def _layout(scene: Scene, k: int, ann: list[int]) -> _Layout:
    """Everything of sample k in its ego frame; only the instances in ``ann`` are present."""
    from guide_bench.synth.catalog import occ3d_class

    u_e, v_e, yaw_e = scene.ego_road_pose(k)
    gx, gy = scene.to_global(u_e, v_e)
    ego = (float(gx), float(gy), float(scene.theta0 + yaw_e))
    to_ego = _ego_transform(ego)
    t = scene.time(k)
    sb = scene.static_boxes
    near = np.hypot(sb[:, 0] - u_e, sb[:, 1] - v_e) < RENDER_RANGE + 0.5 * np.hypot(sb[:, 3], sb[:, 4])
    static = _ego_boxes(sb[near], scene, to_ego)
    static[:, 6] += scene.theta0 - ego[2]
    parts, part_cls, part_owner = [np.zeros((0, 7))], [], []
    ann_boxes = np.zeros((len(ann), 7))
    for j, i in enumerate(ann):
        inst = scene.instances[i]
        pu, pv = inst.position(t)
        ox, oy = scene.to_global(pu, pv)
        oyaw = scene.theta0 + inst.yaw
        ln, w, h = inst.size
        ann_boxes[j] = (ox, oy, GROUND_Z + inst.z0 + 0.5 * h, ln, w, h, oyaw)
        pr = inst.parts
        co, so = np.cos(oyaw), np.sin(oyaw)
        px, py = ox + co * pr[:, 0] - so * pr[:, 1], oy + so * pr[:, 0] + co * pr[:, 1]
        ex_, ey_ = to_ego(px, py)
        parts.append(np.stack([ex_, ey_, GROUND_Z + inst.z0 + pr[:, 2], pr[:, 3], pr[:, 4], pr[:, 5],
                               pr[:, 6] + oyaw - ego[2]], 1))
        part_cls += [occ3d_class(inst.category, scene.protocol)] * len(pr)
        part_owner += [j] * len(pr)
    return _Layout(ego, static, scene.static_classes[near], np.concatenate(parts),
                   np.array(part_cls, np.uint8), np.array(part_owner, np.int32), ann, ann_boxes,
                   np.flatnonzero(near))


def _ego_ann_boxes(lay: _Layout) -> np.ndarray:
    out = lay.ann_boxes.copy()
    if len(out):
        out[:, 0], out[:, 1] = _ego_transform(lay.ego)(lay.ann_boxes[:, 0], lay.ann_boxes[:, 1])
        out[:, 6] -= lay.ego[2]
    return out


def sweep_counts(scene: Scene, k: int, candidates: list[int]) -> np.ndarray:
    """num_lidar_pts of the ``candidates`` at sample k if exactly they were present."""
    lay = _layout(scene, k, candidates)
    sweep = lidar_sweep(np.array(sensors.LIDAR_TRANSLATION), lay.shapes())
    return _count_points(sweep, _ego_ann_boxes(lay))


def render(scene: Scene, k: int) -> Frame:
    """Sample k: the annotated instances (``k in inst.samples``), ground and static world, on the
    grid of the scene's protocol."""
    p = scene.protocol
    grid = p.grid
    free = p.occ3d_index("free")
    lay = _layout(scene, k, [i for i, inst in enumerate(scene.instances) if k in inst.samples])
    ego = lay.ego

    # ground: every column gets its class in the lowest layer, terrain bumps reach the next one
    lo = np.asarray(grid.range_min)
    vs = grid.voxel_size
    cx = lo[0] + (np.arange(grid.shape[0]) + 0.5) * vs
    cy = lo[1] + (np.arange(grid.shape[1]) + 0.5) * vs
    ex, ey = np.meshgrid(cx, cy, indexing="ij")
    c, s = np.cos(ego[2]), np.sin(ego[2])
    gxs, gys = ego[0] + c * ex - s * ey, ego[1] + s * ex + c * ey
    c0, s0 = np.cos(scene.theta0), np.sin(scene.theta0)
    du, dv = gxs - scene.origin[0], gys - scene.origin[1]
    ru, rv = c0 * du + s0 * dv, -s0 * du + c0 * dv
    ground = ground_classes(scene, ru, rv)
    sem = np.full(grid.shape, free, np.uint8)
    layers = int(np.floor((GROUND_Z - lo[2]) / vs + 0.5))
    sem[:, :, :layers] = ground[:, :, None]
    terrain = p.occ3d_index("terrain")
    bumps = (ground == terrain) & (np.sin(0.7 * ru + 1.3) * np.sin(0.9 * rv) > 0.55)
    sem[:, :, layers][bumps] = terrain
    owner = np.full(grid.shape, -1, np.int32)

    # static world (voxel centres inside), then objects (every voxel their parts overlap)
    no_owner = np.full(len(lay.static_boxes), -1)
    voxel.fill_boxes(sem, owner, lay.static_boxes, lay.static_classes, no_owner, grid)
    voxel.fill_boxes(sem, owner, lay.parts, lay.part_classes, lay.part_owner, grid, overlap=True)
    _hollow(sem, owner, free, lay.shapes(), grid)

    # lidar: the mask from the dense rays through the voxels; num_lidar_pts from one real sweep
    # traced against the true shapes (continuous, to 80 m), counted inside the annotated boxes
    occupied = sem != free
    lidar_origin = np.array(sensors.LIDAR_TRANSLATION)
    mask_lidar, _ = voxel.cast_rays(occupied, lidar_origin, sensors.lidar_rays(), grid)
    sweep = lidar_sweep(lidar_origin, lay.shapes())
    n_pts = _count_points(sweep, _ego_ann_boxes(lay))

    mask_camera = np.zeros(grid.shape, np.uint8)
    for camera in sensors.cameras():
        voxel.cast_rays(occupied, camera.translation, sensors.camera_rays(camera), grid, mask_camera)

    n = len(lay.ann)
    own = owner.ravel()
    sel = own >= 0
    n_vox = np.bincount(own[sel], minlength=n)[:n]
    n_vis = np.bincount(own[sel], weights=mask_camera.ravel()[sel], minlength=n)[:n]
    return Frame(sem, mask_lidar, mask_camera, ego, lay.ann, lay.ann_boxes, n_pts,
                 n_vox.astype(np.int64), n_vis.astype(np.int64), lay, sweep)


def _hollow(sem, owner, free, shapes, grid) -> None:
    """Free the voxels no sensor could ever see: occupied voxels with all six neighbours occupied
    whose whole cube lies inside one shape.

    Occ3D builds its labels from lidar points, so object and building interiors are empty; the
    ground layer and the grid's border stay (a neighbour outside the grid counts as free). The
    second condition keeps voxels that hold a visible surface although all their neighbours are
    occupied (a cabin's side just above the body's top, where the body's voxels stick out).
    """
    occ = sem != free
    inner = occ.copy()
    inner[0, :, :] = inner[-1, :, :] = False
    inner[:, 0, :] = inner[:, -1, :] = False
    inner[:, :, 0] = inner[:, :, -1] = False
    inner[1:-1] &= occ[:-2] & occ[2:]
    inner[:, 1:-1] &= occ[:, :-2] & occ[:, 2:]
    inner[:, :, 1:-1] &= occ[:, :, :-2] & occ[:, :, 2:]
    within = np.zeros(sem.shape, np.uint8)
    n = len(shapes)
    voxel.fill_boxes(within, np.zeros(sem.shape, np.int32), shapes, np.ones(n), np.zeros(n), grid,
                     within=True)
    inner &= within.astype(bool)
    sem[inner] = free
    owner[inner] = -1


def lidar_sweep(origin, shapes) -> LidarSweep:
    """One 32-beam sweep (nearest hit on any shape or the ground, up to 80 m), ego frame."""
    elev = sensors.lidar_sweep_elevations()
    n_az = sensors.LIDAR_AZIMUTHS
    t, hit = voxel.trace_sweep(origin, elev, n_az, shapes, GROUND_Z, sensors.LIDAR_MAX_RANGE,
                               return_hits=True)
    d = sensors.lidar_rays()[sensors.lidar_sweep_rays()]  # the sweep's rays, in trace_sweep's order
    ok = t < sensors.LIDAR_MAX_RANGE
    points = origin + d[ok] * t[ok, None]
    ring = np.repeat(np.arange(len(elev)), n_az)[ok]
    return LidarSweep(points, ring, hit[ok])


def _count_points(sweep: LidarSweep, ann_boxes) -> np.ndarray:
    """num_lidar_pts: points of the sweep per box (a point counts for every box that contains it)."""
    tol = np.array([0, 0, 0, 0.01, 0.01, 0.01, 0])  # a point on a face is inside its box
    return voxel.count_in_boxes(sweep.points, ann_boxes + tol)
