"""Render one sample of a scene: Occ3D semantics, lidar and camera masks, lidar point counts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from guide_bench.protocol import load_protocol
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
    p = load_protocol()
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
        island = (av < 0.8) & ~(np.abs(u - scene.cross[0]) < scene.cross[1] if scene.cross else False)
        out[island] = p.occ3d_index("other_flat")
    return out


def _ego_boxes(boxes_road, scene, to_ego):
    """Road-frame boxes (N, 7) -> ego-frame boxes."""
    gx, gy = scene.to_global(boxes_road[:, 0], boxes_road[:, 1])
    ex, ey = to_ego(gx, gy)
    out = boxes_road.copy()
    out[:, 0], out[:, 1] = ex, ey
    return out


def render(scene: Scene, k: int) -> Frame:
    p = load_protocol()
    grid = p.grid
    free = p.occ3d_index("free")
    u_e, v_e, yaw_e = scene.ego_road_pose(k)
    gx, gy = scene.to_global(u_e, v_e)
    ego = (float(gx), float(gy), float(scene.theta0 + yaw_e))
    to_ego = _ego_transform(ego)
    t = scene.time(k)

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

    # static world near the ego car
    sb = scene.static_boxes
    if len(sb):
        near = np.hypot(sb[:, 0] - u_e, sb[:, 1] - v_e) < RENDER_RANGE + 0.5 * np.hypot(sb[:, 3], sb[:, 4])
        boxes = _ego_boxes(sb[near], scene, to_ego)
        boxes[:, 6] += scene.theta0 - ego[2]
        voxel.fill_boxes(sem, owner, boxes, scene.static_classes[near], np.full(int(near.sum()), -1), grid)

    # objects: parts of every instance near the ego car; annotation boxes of the annotated ones
    ann = [i for i, inst in enumerate(scene.instances) if k in inst.samples]
    parts, part_cls, part_owner = [], [], []
    ann_boxes = np.zeros((len(ann), 7))
    from guide_bench.synth.catalog import occ3d_class
    ann_pos = {i: j for j, i in enumerate(ann)}
    for i, inst in enumerate(scene.instances):
        pu, pv = inst.position(t)
        if np.hypot(pu - u_e, pv - v_e) > RENDER_RANGE and i not in ann_pos:
            continue
        ox, oy = scene.to_global(pu, pv)
        oyaw = scene.theta0 + inst.yaw
        ln, w, h = inst.size
        if i in ann_pos:
            ann_boxes[ann_pos[i]] = (ox, oy, GROUND_Z + inst.z0 + 0.5 * h, ln, w, h, oyaw)
        if np.hypot(pu - u_e, pv - v_e) > RENDER_RANGE:
            continue
        pr = inst.parts
        co, so = np.cos(oyaw), np.sin(oyaw)
        px, py = ox + co * pr[:, 0] - so * pr[:, 1], oy + so * pr[:, 0] + co * pr[:, 1]
        ex_, ey_ = to_ego(px, py)
        part = np.stack([ex_, ey_, GROUND_Z + inst.z0 + pr[:, 2], pr[:, 3], pr[:, 4], pr[:, 5],
                         pr[:, 6] + oyaw - ego[2]], 1)
        parts.append(part)
        part_cls += [occ3d_class(inst.category)] * len(pr)
        part_owner += [ann_pos.get(i, -2)] * len(pr)
    if parts:
        voxel.fill_boxes(sem, owner, np.concatenate(parts), np.array(part_cls), np.array(part_owner), grid,
                         overlap=True)

    _hollow(sem, owner, free)

    # lidar: the mask from the dense rays; points of one real sweep = its rays that hit the object
    occupied = sem != free
    lidar_origin = np.array(sensors.LIDAR_TRANSLATION)
    mask_lidar, hits = voxel.cast_rays(occupied, lidar_origin, sensors.lidar_rays(), grid)
    hit = hits[sensors.lidar_sweep_rays() & (hits >= 0)]
    hit_owner = owner.ravel()[hit]
    n_pts = np.bincount(hit_owner[hit_owner >= 0], minlength=len(ann))[: len(ann)].astype(np.int64)
    ego_ann = ann_boxes.copy()
    if len(ann):
        ego_ann[:, 0], ego_ann[:, 1] = to_ego(ann_boxes[:, 0], ann_boxes[:, 1])
        ego_ann[:, 6] -= ego[2]
    n_pts += _far_points(ego_ann, lidar_origin, grid, scene, k)

    cam = np.zeros(grid.shape, np.uint8)
    for camera in sensors.cameras():
        voxel.cast_rays(occupied, camera.translation, sensors.camera_rays(camera), grid, cam)
    mask_camera = cam

    n_vox = np.zeros(len(ann), np.int64)
    n_vis = np.zeros(len(ann), np.int64)
    own = owner.ravel()
    sel = own >= 0
    if len(ann):
        n_vox = np.bincount(own[sel], minlength=len(ann))[: len(ann)]
        n_vis = np.bincount(own[sel], weights=mask_camera.ravel()[sel], minlength=len(ann))[: len(ann)]
    return Frame(sem, mask_lidar, mask_camera, ego, ann, ann_boxes, n_pts,
                 n_vox.astype(np.int64), n_vis.astype(np.int64))


def _hollow(sem, owner, free) -> None:
    """Free the voxels no sensor could ever see: occupied voxels with all six neighbours occupied.

    Occ3D builds its labels from lidar points, so object and building interiors are empty; the
    ground layer and the grid's border stay (a neighbour outside the grid counts as free).
    """
    occ = sem != free
    inner = occ.copy()
    inner[0, :, :] = inner[-1, :, :] = False
    inner[:, 0, :] = inner[:, -1, :] = False
    inner[:, :, 0] = inner[:, :, -1] = False
    inner[1:-1] &= occ[:-2] & occ[2:]
    inner[:, 1:-1] &= occ[:, :-2] & occ[:, 2:]
    inner[:, :, 1:-1] &= occ[:, :, :-2] & occ[:, :, 2:]
    sem[inner] = free
    owner[inner] = -1


def _far_points(ego_boxes, origin, grid, scene, k) -> np.ndarray:
    """Lidar points of objects whose centre lies outside the grid, from their angular size.

    The voxel ray cast only sees inside the grid; beyond it a box of width w and height h at range
    r gets about (w / r / d_azimuth) x (h / r / d_elevation) points (no occlusion modelled).
    """
    out = np.zeros(len(ego_boxes), np.int64)
    lo, hi = np.asarray(grid.range_min), np.asarray(grid.range_max)
    d_az = 2 * np.pi / sensors.LIDAR_AZIMUTHS
    d_el = np.deg2rad(np.diff(sensors.LIDAR_ELEVATIONS_DEG).mean())
    for j, b in enumerate(ego_boxes):
        if lo[0] <= b[0] < hi[0] and lo[1] <= b[1] < hi[1]:
            continue
        r = np.hypot(b[0] - origin[0], b[1] - origin[1])
        width = 0.5 * (b[3] + b[4])
        n = (width / r / d_az) * (b[5] / r / d_el)
        out[j] = int(n)
    return out
