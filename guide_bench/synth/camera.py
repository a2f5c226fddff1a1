"""Camera images of the synthetic world: one ray per pixel against the shapes the labels come from.

Every pixel's ray leaves the camera centre and is intersected with the same oriented boxes the
lidar sweep and the Occ3D voxels are made of (``render._Layout.shapes()``: static world, then
object parts, with ``voxel.ray_box``) and with the ground plane at ``GROUND_Z``; the nearest hit
is shaded. The look is deliberately simple but not a label map:

- ground: its Occ3D class (the same rule as ``render.ground_classes``) picks a base colour,
  modulated by a two-scale value-noise texture and road markings (lane dashes, centre line,
  edge lines, zebra crossings at a cross street, paving seams on sidewalks and plazas);
- sky: a vertical gradient; far surfaces fade into the horizon haze;
- one sun per scene: Lambertian shading of box faces plus ambient light;
- soft contact shadows: a blurred, sun-shifted footprint map of all shapes on the ground;
- per-instance colours drawn around the class's palette; vehicles show their front (headlights,
  dark windscreen) and back (red tail lights), heads have a face at the front;
- mild sensor noise (a per-pixel integer hash, identical for any thread count).

``render_cameras`` (numba, parallel over rows, tile-binned boxes) and
``tests/camera_reference.py`` (numpy, every box against every pixel) give identical pixels.
The kernel uses only + - * / sqrt and floor on values prepared once in Python, so the two
agree bit for bit.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from guide_bench.core.protocol import Protocol
from guide_bench.synth import sensors
from guide_bench.synth.voxel import fill_boxes, ray_box
from guide_bench.synth.world import GROUND_Z, LANE_W, Scene

TILE = 16  # pixels per side of a culling tile
NEAR = 0.05  # boxes with a corner closer than this to the image plane are tested on every pixel
SHADOW_RES = 0.2  # m per cell of the contact-shadow map
SHADOW_HALF = 64.0  # the map covers +-SHADOW_HALF m around the ego car
NOISE_TILE = 256

# materials of a shape (how its colour varies over its faces)
PLAIN, BODY, CABIN, TYRE, STRIPES, CONE, HEAD, FACADE, FOLIAGE, BUSBOX, TRUCKBOX = range(11)

# box attribute columns: centre, half sizes, yaw cos/sin, camera origin in the box frame, distance bound
_CX, _CY, _CZ, _HL, _HW, _HH, _C, _S, _OX, _OY, _OZ, _NEAR = range(12)


@dataclass
class CameraImage:
    channel: str
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 camera z of the surface hit (inf: sky)
    shape: np.ndarray  # (H, W) int32 index into the layout's shapes; -1 ground, -2 sky
    camera: sensors.Camera


# ------------------------------------------------------------------- colours (prepared in numpy)

def _rgb(*c):
    return np.array(c, float) / 255.0


PALETTES = {
    "vehicle.car": [_rgb(225, 225, 222), _rgb(160, 163, 168), _rgb(30, 30, 34), _rgb(80, 82, 88),
                    _rgb(150, 25, 25), _rgb(35, 60, 120), _rgb(40, 75, 55), _rgb(190, 175, 140)],
    "vehicle.truck": [_rgb(230, 230, 225), _rgb(200, 110, 30), _rgb(50, 90, 150), _rgb(60, 110, 60)],
    "vehicle.bus.rigid": [_rgb(190, 40, 35), _rgb(225, 228, 215), _rgb(40, 110, 180)],
    "vehicle.bus.bendy": [_rgb(190, 40, 35), _rgb(40, 110, 180)],
    "vehicle.trailer": [_rgb(200, 200, 195), _rgb(140, 140, 135), _rgb(170, 60, 40)],
    "vehicle.construction": [_rgb(240, 185, 20), _rgb(230, 140, 20)],
    "vehicle.emergency.police": [_rgb(25, 35, 80), _rgb(235, 235, 235)],
    "vehicle.emergency.ambulance": [_rgb(240, 240, 230), _rgb(240, 220, 60)],
    "vehicle.motorcycle": [_rgb(25, 25, 28), _rgb(170, 30, 30), _rgb(40, 70, 160)],
    "vehicle.bicycle": [_rgb(200, 40, 40), _rgb(40, 140, 200), _rgb(40, 160, 80), _rgb(230, 200, 40)],
    "human.pedestrian.personal_mobility": [_rgb(40, 40, 40), _rgb(60, 160, 90)],
    "human.pedestrian.construction_worker": [_rgb(250, 130, 20), _rgb(200, 230, 40)],
    "human.pedestrian.police_officer": [_rgb(25, 30, 60)],
    "human.pedestrian.stroller": [_rgb(40, 40, 60), _rgb(120, 40, 60), _rgb(60, 90, 60)],
    "human.pedestrian.wheelchair": [_rgb(60, 60, 65)],
    "movable_object.trafficcone": [_rgb(250, 110, 15)],
    "movable_object.barrier": [_rgb(210, 30, 30), _rgb(240, 200, 20)],
    "movable_object.pushable_pullable": [_rgb(40, 110, 60), _rgb(90, 90, 95), _rgb(40, 70, 140)],
    "movable_object.debris": [_rgb(120, 100, 80), _rgb(100, 100, 100)],
    "static_object.bicycle_rack": [_rgb(150, 155, 160)],
    "animal": [_rgb(120, 80, 45), _rgb(200, 180, 140), _rgb(40, 35, 30)],
}
CLOTHES = [_rgb(200, 40, 40), _rgb(40, 70, 150), _rgb(230, 230, 230), _rgb(40, 40, 45), _rgb(60, 130, 70),
           _rgb(220, 180, 60), _rgb(150, 80, 150), _rgb(120, 90, 60)]
TROUSERS = [_rgb(30, 35, 60), _rgb(30, 30, 30), _rgb(170, 150, 120), _rgb(80, 80, 85)]
FACADES = [_rgb(205, 190, 160), _rgb(170, 170, 172), _rgb(160, 80, 60), _rgb(225, 222, 215),
           _rgb(220, 205, 140), _rgb(120, 125, 135)]
DARK = _rgb(45, 45, 48)
TYRE_RGB = _rgb(22, 22, 24)
SKIN = [_rgb(230, 190, 160), _rgb(190, 140, 100), _rgb(120, 80, 55)]
GREEN = _rgb(55, 110, 40)
TRUNK = _rgb(90, 65, 40)
POLE = _rgb(115, 118, 122)


def _jitter(rng, rgb, amount=0.12):
    """A colour near ``rgb``: brightness and per-channel jitter (instances differ, classes stay)."""
    c = rgb * rng.uniform(1 - amount, 1 + amount) + rng.normal(0, 0.5 * amount * 0.3, 3)
    return np.clip(c, 0.02, 1.0)


def _pick(rng, palette):
    return palette[int(rng.integers(len(palette)))]


def _instance_look(scene: Scene, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Colours (P, 3) and materials (P,) of instance i's parts (catalog.shape_parts order)."""
    inst = scene.instances[i]
    rng = np.random.default_rng([zlib.crc32(scene.name.encode()), i, 7])
    cat = inst.category
    n = len(inst.parts)
    main = _jitter(rng, _pick(rng, PALETTES.get(cat, CLOTHES)))
    col = np.tile(main, (n, 1))
    mat = np.full(n, PLAIN, np.int64)
    if cat.startswith("vehicle.") and cat not in ("vehicle.bicycle", "vehicle.motorcycle"):
        mat[0] = BODY
        big = cat.startswith("vehicle.bus")
        mat[1] = BUSBOX if big else TRUCKBOX if cat in (
            "vehicle.truck", "vehicle.construction", "vehicle.emergency.ambulance") else CABIN
        if cat == "vehicle.trailer":
            mat[1] = PLAIN
        col[2:4], mat[2:4] = TYRE_RGB, TYRE
        if cat == "vehicle.construction":
            col[-1] = DARK
    elif cat in ("vehicle.bicycle", "vehicle.motorcycle", "human.pedestrian.personal_mobility"):
        col[0:2], mat[0:2] = TYRE_RGB, TYRE
        col[3] = DARK
        if n > 4:
            col[4] = _jitter(rng, _pick(rng, CLOTHES))
            col[5], mat[5] = _jitter(rng, _pick(rng, SKIN), 0.06), HEAD
    elif cat in ("human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker",
                 "human.pedestrian.police_officer"):
        if n >= 3:
            col[0] = _jitter(rng, _pick(rng, TROUSERS))
            if cat in ("human.pedestrian.adult", "human.pedestrian.child"):
                col[1] = _jitter(rng, _pick(rng, CLOTHES))
            col[2], mat[2] = _jitter(rng, _pick(rng, SKIN), 0.06), HEAD
            col[3:] = _jitter(rng, _pick(rng, CLOTHES + [DARK]))
    elif cat == "movable_object.trafficcone":
        mat[1] = CONE
    elif cat == "movable_object.barrier":
        mat[0] = STRIPES
        col[1:] = DARK
    return col, mat


def _static_look(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Colours and materials of all of the scene's static boxes."""
    p = scene.protocol
    rng = np.random.default_rng([zlib.crc32(scene.name.encode()), 11])
    sb = scene.static_boxes
    n = len(sb)
    col = np.zeros((n, 3))
    mat = np.full(n, PLAIN, np.int64)
    facade = _jitter_all(rng, FACADES, n)
    green = np.clip(GREEN[None] * rng.uniform(0.7, 1.3, (n, 1)) + rng.normal(0, 0.03, (n, 3)), 0.02, 1)
    for j in range(n):
        thin = sb[j, 3] < 1.0 and sb[j, 4] < 1.0
        if scene.static_classes[j] == p.occ3d_index("vegetation"):
            trunk = thin and sb[j, 2] - 0.5 * sb[j, 5] < GROUND_Z + 0.5
            col[j], mat[j] = (TRUNK, PLAIN) if trunk else (green[j], FOLIAGE)
        elif thin:
            col[j] = POLE
        else:
            col[j], mat[j] = facade[j], FACADE
    return col, mat


def _jitter_all(rng, palette, n):
    idx = rng.integers(len(palette), size=n)
    base = np.array(palette)[idx]
    return np.clip(base * rng.uniform(0.85, 1.15, (n, 1)) + rng.normal(0, 0.02, (n, 3)), 0.02, 1)


@dataclass
class SceneLook:
    """Per-scene constants of the renderer (colours, sun, textures); computed once per scene."""
    static_color: np.ndarray
    static_material: np.ndarray
    instance_color: list[np.ndarray]
    instance_material: list[np.ndarray]
    sun_global_yaw: float
    sun_elevation: float
    noise: np.ndarray  # (NOISE_TILE, NOISE_TILE) float64 in [0, 1], tileable
    seed: int


def scene_look(scene: Scene) -> SceneLook:
    h = zlib.crc32(scene.name.encode())
    rng = np.random.default_rng([h, 3])
    cols, mats = zip(*[_instance_look(scene, i) for i in range(len(scene.instances))]) if scene.instances \
        else ((), ())
    sc, sm = _static_look(scene)
    return SceneLook(sc, sm, list(cols), list(mats), float(rng.uniform(-np.pi, np.pi)),
                     float(rng.uniform(np.deg2rad(35), np.deg2rad(65))), _noise_tile(rng), int(h))


def _noise_tile(rng) -> np.ndarray:
    """Tileable value noise: smooth blobs (32-cell period) plus fine grain."""
    coarse = rng.random((NOISE_TILE // 16, NOISE_TILE // 16))
    x = np.arange(NOISE_TILE) / 16.0
    i0 = np.floor(x).astype(int)
    f = x - i0
    f = f * f * (3 - 2 * f)
    i1 = (i0 + 1) % coarse.shape[0]
    rows = coarse[i0] * (1 - f)[:, None] + coarse[i1] * f[:, None]
    smooth = rows[:, i0] * (1 - f)[None] + rows[:, i1] * f[None]
    fine = rng.random((NOISE_TILE, NOISE_TILE))
    return np.ascontiguousarray(0.65 * smooth + 0.35 * fine)


# ------------------------------------------------------------------- per-sample inputs


@dataclass
class _Inputs:
    """Everything the kernel and the numpy reference read, in the ego frame of one sample."""
    boxes: np.ndarray  # (N, 7) shapes
    color: np.ndarray  # (N, 3)
    material: np.ndarray  # (N,) int64
    owner: np.ndarray  # (N,) instance index in scene.instances, -1 static
    road: np.ndarray  # float64 parameters of the road-frame transform and the street layout
    strips: np.ndarray  # (S, 5) side, u0, u1, class, limit
    classes: np.ndarray  # int64 ground class codes: terrain, free, sidewalk, driveable, other_flat
    sun: np.ndarray  # (3,) unit vector to the sun, ego frame
    shadow: np.ndarray  # (M, M) float64 light factor on the ground (1 = no shadow)
    noise: np.ndarray
    seed: int


def _ground_codes(p: Protocol) -> np.ndarray:
    return np.array([p.occ3d_index(c) for c in ("terrain", "free", "sidewalk", "driveable_surface",
                                                "other_flat")], np.int64)


def sample_inputs(scene: Scene, layout, look: SceneLook, k: int) -> _Inputs:
    boxes = layout.shapes()
    color = [look.static_color[layout.static_index]]
    material = [look.static_material[layout.static_index]]
    owner = [np.full(len(layout.static_boxes), -1, np.int64)]
    for i in layout.ann:
        color.append(look.instance_color[i])
        material.append(look.instance_material[i])
        owner.append(np.full(len(look.instance_material[i]), i, np.int64))
    ex, ey, eyaw = layout.ego
    lanes = {s: int(round(h // LANE_W)) for s, h in ((1, scene.left_half), (-1, scene.right_half))}
    cross = scene.cross if scene.cross is not None else (0.0, 0.0)
    road = np.array([ex, ey, np.cos(eyaw), np.sin(eyaw), scene.origin[0], scene.origin[1],
                     np.cos(scene.theta0), np.sin(scene.theta0), scene.left_half, scene.right_half,
                     scene.sidewalk, float(scene.cross is not None), cross[0], cross[1], float(scene.median),
                     lanes[1], lanes[-1], GROUND_Z], np.float64)
    strips = np.array([(side, *strip) for side in (1, -1) for strip in scene.strips[side]],
                      np.float64).reshape(-1, 5)
    sun_yaw = look.sun_global_yaw - eyaw
    el = look.sun_elevation
    sun = np.array([np.cos(el) * np.cos(sun_yaw), np.cos(el) * np.sin(sun_yaw), np.sin(el)])
    return _Inputs(np.ascontiguousarray(boxes, np.float64),
                   np.ascontiguousarray(np.concatenate(color), np.float64),
                   np.concatenate(material).astype(np.int64), np.concatenate(owner), road, strips,
                   _ground_codes(scene.protocol), sun, _shadow_map(boxes, sun), look.noise,
                   int((look.seed * 1_000_003 + k * 7919) % (1 << 31)))


class _FlatGrid:
    """A one-layer grid for ``voxel.fill_boxes`` (the contact-shadow map)."""

    def __init__(self):
        self.range_min = (-SHADOW_HALF, -SHADOW_HALF, -1000.0)
        self.voxel_size = SHADOW_RES


def _shadow_map(boxes, sun) -> np.ndarray:
    """Light factor on the ground: footprints of the shapes near the ground, shifted away from the
    sun by a fraction of their height and blurred (soft contact shadows)."""
    from scipy.ndimage import gaussian_filter

    m = int(round(2 * SHADOW_HALF / SHADOW_RES))
    flat = np.zeros((m, m, 1), np.uint8)
    owner = np.zeros((m, m, 1), np.int32)
    bottom = boxes[:, 2] - 0.5 * boxes[:, 5] - GROUND_Z
    for low, value in ((False, 1), (True, 2)):  # crowns first (light shadow), then contact
        sel = (bottom < 0.6) == low
        if not sel.any():
            continue
        b = boxes[sel].copy()
        horiz = sun[:2] / max(np.linalg.norm(sun[:2]), 1e-9)
        # the blob sits half a shadow length away from the sun (shadow length = height / tan(elevation))
        shift = np.minimum(b[:, 5] + bottom[sel], 4.0) * 0.5 * np.linalg.norm(sun[:2]) / max(sun[2], 0.2)
        b[:, 0] -= shift * horiz[0]
        b[:, 1] -= shift * horiz[1]
        b[:, 2], b[:, 5] = 0.0, 1e4
        fill_boxes(flat, owner, b, np.full(len(b), value), np.zeros(len(b)), _FlatGrid())
    dark = np.where(flat[:, :, 0] == 2, 0.6, np.where(flat[:, :, 0] == 1, 0.3, 0.0))
    return np.ascontiguousarray(1.0 - gaussian_filter(dark, sigma=1.5, mode="constant"))


# ------------------------------------------------------------------- camera culling (numpy)

def _box_corners(boxes):
    sgn = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    lx = 0.5 * boxes[:, None, 3] * sgn[None, :, 0]
    ly = 0.5 * boxes[:, None, 4] * sgn[None, :, 1]
    lz = 0.5 * boxes[:, None, 5] * sgn[None, :, 2]
    return np.stack([boxes[:, None, 0] + c[:, None] * lx - s[:, None] * ly,
                     boxes[:, None, 1] + s[:, None] * lx + c[:, None] * ly, boxes[:, None, 2] + lz], -1)


def box_table(boxes, origin) -> np.ndarray:
    """(N, 12) per-box constants: centre, half sizes, yaw cos/sin, ray origin in the box frame and a
    lower bound of the distance from ``origin`` to the box."""
    n = len(boxes)
    out = np.zeros((n, 12))
    out[:, 0:3] = boxes[:, 0:3]
    out[:, 3:6] = 0.5 * boxes[:, 3:6]
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    out[:, _C], out[:, _S] = c, s
    dx, dy = origin[0] - boxes[:, 0], origin[1] - boxes[:, 1]
    out[:, _OX] = c * dx + s * dy
    out[:, _OY] = -s * dx + c * dy
    out[:, _OZ] = origin[2] - boxes[:, 2]
    r = np.sqrt((out[:, 3:6] ** 2).sum(1))
    dist = np.sqrt(dx * dx + dy * dy + out[:, _OZ] ** 2)
    out[:, _NEAR] = np.maximum(dist - r, 0.0) * (1 - 1e-9) - 1e-6
    return out


_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1])


def _tile_lists(boxes, table, camera, width, height):
    """Boxes per TILE x TILE pixel tile, each list ordered by distance bound (CSR arrays).

    A box's pixel rectangle is the bounding box of its projection clipped to z >= NEAR in the
    camera frame (corners in front, plus the points where its edges cross the near plane).
    """
    tw, th = -(-width // TILE), -(-height // TILE)
    corners = _box_corners(boxes)  # (N, 8, 3) ego
    cam = (corners - camera.translation) @ camera.rotation  # camera frame
    a, b = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]  # (N, 12, 3) edge end points
    za, zb = a[..., 2], b[..., 2]
    cross = (za - NEAR) * (zb - NEAR) < 0
    f = np.where(cross, (NEAR - za) / np.where(cross, zb - za, 1.0), 0.0)
    clip = a + f[..., None] * (b - a)
    pts = np.concatenate([cam, np.where(cross[..., None], clip, np.nan)], 1)
    front = pts[..., 2] >= NEAR * (1 - 1e-9)
    pts = np.where(front[..., None], pts, np.nan)
    k = camera.intrinsic
    with np.errstate(invalid="ignore", divide="ignore"):
        u = k[0, 0] * pts[..., 0] / pts[..., 2] + k[0, 2]
        v = k[1, 1] * pts[..., 1] / pts[..., 2] + k[1, 2]
    visible = front.any(1)
    u, v = np.where(visible[:, None], u, 0), np.where(visible[:, None], v, 0)
    umin, umax = np.nanmin(u, 1), np.nanmax(u, 1)
    vmin, vmax = np.nanmin(v, 1), np.nanmax(v, 1)
    keep = visible & (umax >= -1) & (umin <= width + 1) & (vmax >= -1) & (vmin <= height + 1)
    big = 1e9
    x0 = np.clip(np.floor(np.clip(umin, -big, big) - 1) // TILE, 0, tw - 1).astype(np.int64)
    x1 = np.clip(np.floor(np.clip(umax, -big, big) + 1) // TILE, 0, tw - 1).astype(np.int64)
    y0 = np.clip(np.floor(np.clip(vmin, -big, big) - 1) // TILE, 0, th - 1).astype(np.int64)
    y1 = np.clip(np.floor(np.clip(vmax, -big, big) + 1) // TILE, 0, th - 1).astype(np.int64)
    order = np.argsort(table[:, _NEAR], kind="stable")
    order = order[keep[order]].astype(np.int64)
    start, items = _bin(order, x0, x1, y0, y1, tw, th)
    return start, items, tw


@njit(cache=True, inline="always")
def _bin(order, x0, x1, y0, y1, tw, th):
    count = np.zeros(tw * th + 1, np.int64)
    for i in order:
        for ty in range(y0[i], y1[i] + 1):
            for tx in range(x0[i], x1[i] + 1):
                count[ty * tw + tx + 1] += 1
    start = np.cumsum(count)
    fill = start[:-1].copy()
    items = np.empty(start[-1], np.int64)
    for i in order:
        for ty in range(y0[i], y1[i] + 1):
            for tx in range(x0[i], x1[i] + 1):
                t = ty * tw + tx
                items[fill[t]] = i
                fill[t] += 1
    return start, items


# ------------------------------------------------------------------- shading (numba, scalar)

SKY_HORIZON = np.array([0.80, 0.85, 0.90])
SKY_ZENITH = np.array([0.35, 0.55, 0.85])
AMBIENT, DIFFUSE = 0.5, 0.6


@njit(cache=True, inline="always")
def _frac(x):
    return x - np.floor(x)


@njit(cache=True, inline="always")
def _noise(tex, x, y):
    """Bilinear, tileable lookup of the noise tile at texel coordinates (x, y)."""
    n = tex.shape[0]
    fx, fy = np.floor(x), np.floor(y)
    ax, ay = x - fx, y - fy
    i0 = int(fx) % n
    j0 = int(fy) % n
    i1 = (i0 + 1) % n
    j1 = (j0 + 1) % n
    return ((tex[i0, j0] * (1.0 - ax) + tex[i1, j0] * ax) * (1.0 - ay)
            + (tex[i0, j1] * (1.0 - ax) + tex[i1, j1] * ax) * ay)


@njit(cache=True, inline="always")
def ground_class(u, v, road, strips, codes):
    """Occ3D ground class at road-frame (u, v): ``render.ground_classes`` for one point."""
    cls = codes[0]
    unseen = False
    for j in range(strips.shape[0]):
        side = strips[j, 0]
        if v * side >= 0 and u >= strips[j, 1] and u < strips[j, 2]:
            cls = int(strips[j, 3])
            if abs(v) > strips[j, 4]:
                unseen = True
    half = road[8] if v >= 0 else road[9]
    av = abs(v)
    walk = av < half + road[10]
    on_road = av < half
    du = abs(u - road[12])
    if road[11] > 0:
        walk = walk or du < road[13] + road[10]
        on_road = on_road or du < road[13]
    if unseen and not walk:
        cls = codes[1]
    if walk:
        cls = codes[2]
    if on_road:
        cls = codes[3]
    if road[14] > 0 and av < 0.8 and (road[11] <= 0 or du >= road[13]):
        cls = codes[4]
    return cls


@njit(cache=True, inline="always")
def road_uv(x, y, road):
    """Ego-frame ground point -> road frame (u, v), through the global frame."""
    gx = road[0] + road[2] * x - road[3] * y
    gy = road[1] + road[3] * x + road[2] * y
    du = gx - road[4]
    dv = gy - road[5]
    return road[6] * du + road[7] * dv, -road[7] * du + road[6] * dv


@njit(cache=True, inline="always")
def _ground_albedo(u, v, cls, t, road, codes, noise):
    """Ground colour at road-frame (u, v): class colour, texture, markings."""
    grain = _noise(noise, u * 20.0, v * 20.0)  # 5 cm texels
    blotch = _noise(noise, u * 0.7 + 91.0, v * 0.7 + 17.0)  # ~1.4 m blobs
    fade = 1.0 / (1.0 + t / 12.0)  # far grain averages out in a real pixel
    av = abs(v)
    half = road[8] if v >= 0 else road[9]
    lanes = road[15] if v >= 0 else road[16]
    in_cross = road[11] > 0 and abs(u - road[12]) < road[13]
    if cls == codes[3]:  # driveable
        r, g, b = 0.27, 0.27, 0.29
        m = 0.0
        if not in_cross:
            for kk in range(1, int(lanes) + 1):
                line = kk * 3.5
                if abs(av - line) < 0.07:
                    if kk < lanes:
                        if _frac(u / 9.0) < 0.35:
                            m = 0.85  # dashed lane separator
                    elif half - line > 1.0:
                        m = 0.8  # solid edge line beside the parking lane
            if road[14] <= 0 and abs(av - 0.12) < 0.06:
                r, g, b = 0.75, 0.62, 0.15  # double yellow centre line
            if road[11] > 0:
                dz = abs(u - road[12]) - road[13]
                if 1.0 < dz < 4.0 and av < half and _frac(v / 1.2) < 0.5:
                    m = 0.85  # zebra crossing
        if m > 0:
            r, g, b = m, m, m * 0.98
        patch = _noise(noise, u * 0.08 + 40.0, v * 0.08 + 3.0)  # ~12 m asphalt patches
        s = 0.62 + 0.3 * patch + 0.25 * blotch + 0.5 * (grain - 0.5) * fade
    elif cls == codes[2]:  # sidewalk: paving slabs, a kerb stone
        r, g, b = 0.60, 0.58, 0.54
        seam = _frac(u / 1.5) < 0.04 or _frac(v / 1.5) < 0.04
        if seam:
            r, g, b = 0.45, 0.44, 0.42
        if av - half < 0.3 and av >= half:
            r, g, b = 0.72, 0.72, 0.70
        s = 0.8 + 0.25 * blotch + 0.4 * (grain - 0.5) * fade
    elif cls == codes[4]:  # other_flat: plaza pavers
        r, g, b = 0.60, 0.45, 0.38
        if _frac(u / 0.6) < 0.06 or _frac(v / 0.6) < 0.06:
            r, g, b = 0.45, 0.36, 0.32
        s = 0.8 + 0.25 * blotch + 0.4 * (grain - 0.5) * fade
    elif cls == codes[1]:  # ground no sensor sees (behind facades)
        r, g, b = 0.30, 0.32, 0.22
        s = 0.9
    else:  # terrain: grass and soil
        r, g, b = 0.33, 0.44, 0.18
        s = 0.55 + 0.7 * blotch + 0.6 * (grain - 0.5) * fade
        r = r + 0.12 * (1.0 - blotch)
    return r * s, g * s, b * s


@njit(cache=True, inline="always")
def _box_albedo(mat, r, g, b, lx, ly, lz, hl, hw, hh, axis, sign, noise):
    """Albedo of a shape's face at local hit (lx, ly, lz); axis/sign: the face's outward normal."""
    front = axis == 0 and sign > 0
    back = axis == 0 and sign < 0
    zr = lz / hh  # -1 bottom .. 1 top
    yr = ly / hw
    if mat == BODY:
        if front and zr > -0.1:
            if abs(yr) > 0.55:
                return 1.0, 0.97, 0.85  # headlights
            if abs(yr) < 0.4:
                return 0.1, 0.1, 0.11  # grille
        if back and zr > -0.1 and abs(yr) > 0.55:
            return 0.75, 0.05, 0.05  # tail lights
        if axis != 2 and zr < -0.6:
            return r * 0.5, g * 0.5, b * 0.5  # sills
    elif mat == CABIN:
        if (front or back) and abs(yr) < 0.85 and zr > -0.7:
            return (0.07, 0.09, 0.12) if front else (0.13, 0.15, 0.18)  # windscreen, rear window
        if axis == 1 and zr > -0.6 and abs(lx / hl) < 0.85 and abs(_frac(lx / hl + 0.5) - 0.5) > 0.04:
            return 0.12, 0.14, 0.17  # side windows with a pillar between
    elif mat == BUSBOX:
        if front and zr > -0.6 and abs(yr) < 0.9:
            return 0.07, 0.09, 0.12
        if axis == 1 and zr > -0.5 and _frac(lx / 1.6) < 0.8:
            return 0.12, 0.14, 0.17
        if back and zr > 0.2 and abs(yr) < 0.8:
            return 0.13, 0.15, 0.18
    elif mat == TRUCKBOX:
        if front and zr > -0.3 and abs(yr) < 0.85:
            return 0.07, 0.09, 0.12
    elif mat == TYRE:
        return r, g, b
    elif mat == STRIPES:
        if _frac((ly + hw) / 0.5) < 0.5:
            return 0.92, 0.92, 0.9
    elif mat == CONE:
        if zr > -0.1 and zr < 0.3:
            return 0.95, 0.95, 0.95
    elif mat == HEAD:
        if (front and abs(yr) < 0.8 and zr < 0.5) or (axis == 1 and lx > 0.0 and zr < 0.3):
            return r, g, b  # face / cheeks
        return 0.12, 0.08, 0.06  # hair (top and back)
    elif mat == FACADE:
        if axis != 2:
            along = ly if axis == 0 else lx
            height = lz + hh
            width = hw if axis == 0 else hl
            if width > 1.5 and height > 1.6 and _frac(along / 3.0) > 0.25 and _frac(along / 3.0) < 0.75 \
                    and _frac((height - 1.0) / 3.2) > 0.3 and _frac((height - 1.0) / 3.2) < 0.8:
                return 0.18, 0.22, 0.28  # windows
        s = 0.92 + 0.16 * _noise(noise, lx * 4.0 + lz * 3.0, ly * 4.0 - lz * 2.0)
        return r * s, g * s, b * s
    elif mat == FOLIAGE:
        s = 0.55 + 0.9 * _noise(noise, lx * 6.0 + lz * 5.0 + 33.0, ly * 6.0 - lz * 4.0 + 71.0)
        return r * s, g * s, b * s
    return r, g, b


@njit(cache=True, inline="always")
def _hash(x):
    """A 32-bit integer hash (values kept below 2**32 so int64 arithmetic never overflows)."""
    x = ((x >> 16) ^ x) * 0x45D9F3B
    x = x & 0xFFFFFFFF
    x = ((x >> 16) ^ x) * 0x45D9F3B
    x = x & 0xFFFFFFFF
    return (x >> 16) ^ x


@njit(cache=True, inline="always")
def shade(dx, dy, dz, t, idx, axis, gcls, origin, table, color, material, road, codes, sun, shadow,
          noise, seed, px, py):
    """Colour (0-255 floats) of the pixel (px, py) whose ray (unit d) hit shape idx at t.

    idx >= 0: a shape, entered through slab ``axis``; -1: the ground (class gcls); -2: the sky.
    """
    if idx == -2:
        f = min(max(dz * 3.0, 0.0), 1.0)
        r = SKY_HORIZON[0] * (1.0 - f) + SKY_ZENITH[0] * f
        g = SKY_HORIZON[1] * (1.0 - f) + SKY_ZENITH[1] * f
        b = SKY_HORIZON[2] * (1.0 - f) + SKY_ZENITH[2] * f
    else:
        x = origin[0] + t * dx
        y = origin[1] + t * dy
        z = origin[2] + t * dz
        if idx == -1:
            u, v = road_uv(x, y, road)
            r, g, b = _ground_albedo(u, v, gcls, t, road, codes, noise)
            light = AMBIENT + DIFFUSE * sun[2]
            sx = (x + SHADOW_HALF) / SHADOW_RES - 0.5
            sy = (y + SHADOW_HALF) / SHADOW_RES - 0.5
            m = shadow.shape[0]
            if sx >= 0 and sy >= 0 and sx < m - 1 and sy < m - 1:
                fx, fy = np.floor(sx), np.floor(sy)
                ax, ay = sx - fx, sy - fy
                i, j = int(fx), int(fy)
                light *= ((shadow[i, j] * (1.0 - ax) + shadow[i + 1, j] * ax) * (1.0 - ay)
                          + (shadow[i, j + 1] * (1.0 - ax) + shadow[i + 1, j + 1] * ax) * ay)
        else:
            c, s = table[idx, _C], table[idx, _S]
            ox, oy, oz = x - table[idx, _CX], y - table[idx, _CY], z - table[idx, _CZ]
            lx = c * ox + s * oy
            ly = -s * ox + c * oy
            if axis == 0:
                ld = c * dx + s * dy
            elif axis == 1:
                ld = -s * dx + c * dy
            else:
                ld = dz
            sign = -1.0 if ld > 0 else 1.0
            r, g, b = _box_albedo(material[idx], color[idx, 0], color[idx, 1], color[idx, 2], lx, ly, oz,
                                  table[idx, _HL], table[idx, _HW], table[idx, _HH], axis, sign, noise)
            if axis == 0:
                nx, ny, nz = sign * c, sign * s, 0.0
            elif axis == 1:
                nx, ny, nz = -sign * s, sign * c, 0.0
            else:
                nx, ny, nz = 0.0, 0.0, sign
            lam = nx * sun[0] + ny * sun[1] + nz * sun[2]
            light = AMBIENT + DIFFUSE * max(lam, 0.0)
            if nz < 0:
                light *= 0.6  # undersides see little sky
            hb = z - road[17]  # near the ground: a little occlusion from the ground contact
            if hb < 0.3:
                light *= 0.75 + hb / 1.2
        r, g, b = r * light, g * light, b * light
        haze = t / (t + 180.0)
        r = r * (1.0 - haze) + SKY_HORIZON[0] * haze
        g = g * (1.0 - haze) + SKY_HORIZON[1] * haze
        b = b * (1.0 - haze) + SKY_HORIZON[2] * haze
    h = _hash(_hash(seed + px) + py)
    nr = ((h & 255) + ((h >> 8) & 255)) / 255.0 - 1.0
    ng = (((h >> 16) & 255) + ((h >> 24) & 255)) / 255.0 - 1.0
    h2 = _hash(h + 1)
    nb = ((h2 & 255) + ((h2 >> 8) & 255)) / 255.0 - 1.0
    return r * 255.0 + 3.0 * nr, g * 255.0 + 3.0 * ng, b * 255.0 + 3.0 * nb


@njit(cache=True, inline="always")
def to_u8(x):
    return np.uint8(min(max(np.floor(x + 0.5), 0.0), 255.0))


@njit(cache=True, inline="always")
def pixel_ray(rot, kinv, px, py):
    """Unit ego-frame direction through pixel (px, py)'s centre, and the camera z of a unit step."""
    cx = (px + 0.5 - kinv[0]) / kinv[1]
    cy = (py + 0.5 - kinv[2]) / kinv[3]
    dx = rot[0, 0] * cx + rot[0, 1] * cy + rot[0, 2]
    dy = rot[1, 0] * cx + rot[1, 1] * cy + rot[1, 2]
    dz = rot[2, 0] * cx + rot[2, 1] * cy + rot[2, 2]
    n = np.sqrt(dx * dx + dy * dy + dz * dz)
    return dx / n, dy / n, dz / n, 1.0 / n


@njit(parallel=True, cache=True)
def _render(origin, rot, kinv, width, height, table, start, items, tw, color, material, road, strips,
            codes, sun, shadow, noise, seed, rgb, depth, shape):
    ground_z = road[17]
    for py in prange(height):
        trow = py // TILE
        for px in range(width):
            dx, dy, dz, zstep = pixel_ray(rot, kinv, px, py)
            best = np.inf
            best_i = -2
            best_axis = -1
            if dz < 0:
                best = (ground_z - origin[2]) / dz
                best_i = -1
            tile = trow * tw + px // TILE
            for e in range(start[tile], start[tile + 1]):
                i = items[e]
                if table[i, _NEAR] > best:
                    break
                c, s = table[i, _C], table[i, _S]
                t, ax = ray_box(table[i, _OX], table[i, _OY], table[i, _OZ],
                                c * dx + s * dy, -s * dx + c * dy, dz,
                                table[i, _HL], table[i, _HW], table[i, _HH], best)
                if t > 0 and (t < best or (t == best and i < best_i)):
                    best, best_i, best_axis = t, i, ax
            gcls = -1
            if best_i == -1:
                x = origin[0] + best * dx
                y = origin[1] + best * dy
                u, v = road_uv(x, y, road)
                gcls = ground_class(u, v, road, strips, codes)
            r, g, b = shade(dx, dy, dz, best, best_i, best_axis, gcls, origin, table, color, material, road,
                            codes, sun, shadow, noise, seed, px, py)
            rgb[py, px, 0] = to_u8(r)
            rgb[py, px, 1] = to_u8(g)
            rgb[py, px, 2] = to_u8(b)
            depth[py, px] = best * zstep if best_i != -2 else np.inf
            shape[py, px] = best_i


def kinv_params(camera) -> np.ndarray:
    k = camera.intrinsic
    return np.array([k[0, 2], k[0, 0], k[1, 2], k[1, 1]], np.float64)


def render_camera(inputs: _Inputs, camera: sensors.Camera, width: int, height: int,
                  index: int) -> CameraImage:
    """One camera image of a sample (numba kernel)."""
    origin = np.ascontiguousarray(camera.translation, np.float64)
    table = box_table(inputs.boxes, origin)
    start, items, tw = _tile_lists(inputs.boxes, table, camera, width, height)
    rgb = np.empty((height, width, 3), np.uint8)
    depth = np.empty((height, width), np.float32)
    shape = np.empty((height, width), np.int32)
    _render(origin, np.ascontiguousarray(camera.rotation, np.float64), kinv_params(camera), width, height,
            table, start, items, tw, inputs.color, inputs.material, inputs.road, inputs.strips,
            inputs.classes, inputs.sun, inputs.shadow, inputs.noise, camera_seed(inputs, index),
            rgb, depth, shape)
    return CameraImage(camera.channel, rgb, depth, shape, camera)


def camera_seed(inputs: _Inputs, index: int) -> int:
    return int((inputs.seed + 104_729 * (index + 1)) % (1 << 31))


def render_cameras(scene: Scene, frame, look: SceneLook, k: int,
                   size=sensors.IMAGE_SIZE) -> list[CameraImage]:
    """The six camera images of sample k (``frame`` from ``render.render``: its layout)."""
    inputs = sample_inputs(scene, frame.layout, look, k)
    return [render_camera(inputs, cam, size[0], size[1], j) for j, cam in enumerate(sensors.cameras(size))]
