"""One synthetic scene: a street with its ground, roadside buildings and vegetation, and objects.

Everything is laid out in a *road frame* (u along the street, v to its left, z up from the
ground) that maps to the global frame by one rotation and translation. The ego car drives along
the street; objects stand in rows, crowds and construction zones or move along straight tracks
at constant velocity, so each instance is seen over a contiguous run of samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from guide_bench.core.protocol import Protocol
from guide_bench.synth import catalog

# Height of the ground surface in the global and ego frames. Occ3D's nuScenes labels put the
# ground in the lowest voxel layer (z in [-1.0, -0.6]); the synthetic ground follows that.
GROUND_Z = -0.6
LANE_W = 3.5
PARK_W = 2.4
ANNOTATION_RANGE = 60.0  # annotate an object while its centre is this close to the ego car
RENDER_RANGE = 75.0


@dataclass
class Instance:
    category: str
    attribute: str
    size: tuple[float, float, float]  # l, w, h
    parts: np.ndarray  # (P, 7) object frame: x, y, z above ground, l, w, h, yaw
    p0: tuple[float, float]  # road-frame position at t = 0
    vel: tuple[float, float]  # road-frame velocity (m/s)
    yaw: float  # road-frame heading
    z0: float = 0.0  # height of the object's bottom above the ground
    samples: list[int] = field(default_factory=list)  # annotated sample indices

    def position(self, t: float) -> tuple[float, float]:
        return self.p0[0] + self.vel[0] * t, self.p0[1] + self.vel[1] * t


@dataclass
class Scene:
    name: str
    n_samples: int
    theta0: float
    origin: tuple[float, float]
    ego_speed: float
    ego_v: float
    wobble: tuple[float, float, float]  # amplitude (rad), period (s), phase
    left_half: float  # road extent on the v > 0 side (travel lanes + parking)
    right_half: float
    sidewalk: float
    median: bool
    cross: tuple[float, float] | None  # (u, half width) of a cross street
    strips: dict[int, list[tuple]]  # side -> (u0, u1, ground class, limit |v| of observed ground)
    static_boxes: np.ndarray  # (M, 7) road frame: u, v, z centre, l, w, h, yaw
    static_classes: np.ndarray  # (M,) uint8 Occ3D class
    instances: list[Instance]
    protocol: Protocol  # the Occ3D classes and the grid the scene is labelled in

    def time(self, k: int) -> float:
        return 0.5 * k

    def ego_road_pose(self, k: int) -> tuple[float, float, float]:
        t = self.time(k)
        a, period, phase = self.wobble
        return self.ego_speed * t, self.ego_v, a * np.sin(2 * np.pi * t / period + phase)

    def to_global(self, u, v):
        c, s = np.cos(self.theta0), np.sin(self.theta0)
        return self.origin[0] + c * u - s * v, self.origin[1] + s * u + c * v


# --------------------------------------------------------------------------- layout


class _Builder:
    def __init__(self, rng: np.random.Generator, density: float, protocol: Protocol):
        self.rng = rng
        self.density = density
        self.protocol = protocol
        self.instances: list[Instance] = []
        self.static: list[tuple] = []
        self.static_cls: list[int] = []

    def add_static(self, u, v, z0, ln, w, h, cls, yaw=0.0):
        self.static.append((u, v, GROUND_Z + z0 + 0.5 * h, ln, w, h, yaw))
        self.static_cls.append(cls)

    def cls(self, name: str) -> int:
        """The Occ3D semantic index of a class name."""
        return self.protocol.occ3d_index(name)

    def add(self, category, p0, yaw, vel=(0.0, 0.0), attribute=None, size=None, z0=0.0) -> Instance:
        rng = self.rng
        if attribute is None:
            allowed = catalog.allowed_attributes(category)
            attribute = allowed[0] if allowed else ""
        size = size or catalog.sample_size(rng, category)
        parts = np.array(catalog.shape_parts(rng, category, size, attribute), float).reshape(-1, 7)
        inst = Instance(category, attribute, size, parts, (float(p0[0]), float(p0[1])),
                        (float(vel[0]), float(vel[1])), float(yaw), z0)
        self.instances.append(inst)
        return inst


def _choose(rng, table: dict[str, float]) -> str:
    keys = list(table)
    p = np.array([table[k] for k in keys], float)
    return keys[int(rng.choice(len(keys), p=p / p.sum()))]


PARKED_MIX = {"vehicle.car": 0.86, "vehicle.truck": 0.05, "vehicle.emergency.police": 0.008,
              "vehicle.emergency.ambulance": 0.002, "vehicle.trailer": 0.02, "vehicle.construction": 0.01,
              "vehicle.motorcycle": 0.035, "vehicle.bicycle": 0.015}
TRAFFIC_MIX = {"vehicle.car": 0.78, "vehicle.truck": 0.1, "vehicle.bus.rigid": 0.045,
               "vehicle.bus.bendy": 0.006, "vehicle.motorcycle": 0.03, "vehicle.bicycle": 0.02,
               "vehicle.construction": 0.008, "vehicle.trailer": 0.006, "vehicle.emergency.police": 0.004,
               "vehicle.emergency.ambulance": 0.001}
WALKER_MIX = {"human.pedestrian.adult": 0.93, "human.pedestrian.child": 0.02,
              "human.pedestrian.police_officer": 0.006, "stroller": 0.012,
              "human.pedestrian.wheelchair": 0.004, "human.pedestrian.personal_mobility": 0.006,
              "dog": 0.006, "human.pedestrian.construction_worker": 0.01}


# parked beside the ego car's start in a showcase scene, so a small dataset has every class
SHOWCASE = ("vehicle.motorcycle", "vehicle.bicycle", "vehicle.construction", "vehicle.motorcycle",
            "vehicle.truck", "vehicle.trailer", "vehicle.bus.rigid")


def build_scene(name: str, n_samples: int, rng: np.random.Generator, density: float, protocol: Protocol,
                showcase: bool = False) -> Scene:
    """Lay out one scene: street geometry, static world and all object instances, labelled with
    the Occ3D classes of ``protocol``.

    ``showcase``: park one of each rarer vehicle class near the start and open a construction zone
    (the tiny preset uses it so that every detection class has ground truth).
    """
    ego_speed = float(rng.choice([0.0, rng.uniform(2, 6), rng.uniform(6, 11)], p=[0.15, 0.35, 0.5]))
    lanes = int(rng.choice([1, 2], p=[0.45, 0.55]))
    p_park = float(np.clip(0.25 + 0.2 * density, 0.1, 0.9))
    park = {1: showcase or rng.random() < p_park, -1: showcase or rng.random() < p_park}
    half = {s: lanes * LANE_W + (PARK_W if park[s] else 0.0) for s in (1, -1)}
    sidewalk = float(rng.uniform(2.0, 4.5))
    length = ego_speed * 0.5 * (n_samples - 1)
    u_lo, u_hi = -RENDER_RANGE - 10, length + RENDER_RANGE + 10
    cross = None
    if rng.random() < 0.4:
        cross = (float(rng.uniform(-10, length + 25)), float(rng.uniform(5.0, 8.0)))
    b = _Builder(rng, density, protocol)
    strips = {s: _roadside(b, s, half[s], sidewalk, u_lo, u_hi, cross) for s in (1, -1)}
    ego_v = -0.5 * LANE_W
    _parked_rows(b, park, half, u_lo, u_hi, cross, list(SHOWCASE) if showcase else [])
    _traffic(b, lanes, ego_speed, ego_v, u_lo, u_hi, length)
    _sidewalk_life(b, half, sidewalk, u_lo, u_hi, cross)
    if showcase or rng.random() < min(0.9, 0.3 + 0.25 * density):
        _construction_zone(b, half, rng.uniform(-20, length + 30) if not showcase else 8.0, lanes)
    if rng.random() < 0.35:
        _bicycle_rack(b, half, sidewalk, rng.uniform(-30, length + 30))
    for _ in range(rng.poisson(0.4 * density)):
        b.add("movable_object.debris", (rng.uniform(u_lo, u_hi), rng.uniform(-half[-1], half[1])),
              rng.uniform(-np.pi, np.pi))
    order = rng.permutation(len(b.instances))  # annotation order: not grouped by kind
    scene = Scene(
        name=name, n_samples=n_samples, theta0=float(rng.uniform(-np.pi, np.pi)),
        origin=(float(rng.uniform(300, 2500)), float(rng.uniform(300, 2500))), ego_speed=ego_speed,
        ego_v=ego_v, wobble=(float(rng.uniform(0, 0.03)), float(rng.uniform(8, 20)),
                             float(rng.uniform(0, 2 * np.pi))),
        left_half=half[1], right_half=half[-1], sidewalk=sidewalk,
        median=bool(lanes == 2 and rng.random() < 0.3), cross=cross, strips=strips,
        static_boxes=np.array(b.static, float).reshape(-1, 7),
        static_classes=np.array(b.static_cls, np.uint8), instances=[b.instances[i] for i in order],
        protocol=protocol)
    _assign_samples(scene)
    return scene


def _roadside(b: _Builder, side: int, half: float, sidewalk: float, u_lo, u_hi, cross):
    """Buildings, vegetation, poles and ground strips beyond one sidewalk; returns the strips."""
    rng = b.rng
    manmade, vegetation = b.cls("manmade"), b.cls("vegetation")
    edge = half + sidewalk
    strips = []
    u = u_lo
    while u < u_hi:
        seg = float(rng.uniform(10, 35))
        kind = _choose(rng, {"building": 0.35, "green": 0.45, "plaza": 0.2})
        u1 = min(u + seg, u_hi)
        in_cross = cross is not None and (
            u1 > cross[0] - cross[1] - sidewalk and u < cross[0] + cross[1] + sidewalk)
        strips.append((u, u1, b.cls("other_flat") if kind == "plaza" else b.cls("terrain")))
        if not in_cross:
            if kind == "building":
                setback = rng.uniform(0, 3)
                _facade(b, u, u1 - rng.uniform(0.5, 6), side, edge + setback, rng.uniform(3.5, 20))
                limit = edge + setback + 0.4
            elif kind == "green":
                x = u + rng.uniform(1, 6)
                while x < u1:
                    _tree(b, x, side * (edge + rng.uniform(1, 5)))
                    x += rng.uniform(4, 9)
                for _ in range(rng.poisson(2)):
                    s = rng.uniform(0.8, 3)
                    b.add_static(rng.uniform(u, u1), side * (edge + rng.uniform(1, 8)), 0, s, s,
                                 rng.uniform(0.5, 1.6), vegetation, rng.uniform(0, np.pi))
                if rng.random() < 0.4:
                    b.add_static(0.5 * (u + u1), side * (edge + 0.5), 0, u1 - u, 0.8, 1.2, vegetation)
                far = edge + rng.uniform(10, 16)
                _facade(b, u, u1 - 1, side, far, rng.uniform(5, 15))
                limit = far + 0.4
            else:
                limit = edge + rng.uniform(6, 12)
                if rng.random() < 0.5:
                    b.add_static(0.5 * (u + u1), side * limit, 0, u1 - u, 0.2, 1.5, manmade)
        else:
            limit = 1e3
        strips[-1] = strips[-1] + (limit,)
        u = u1
    # poles and street trees along the sidewalk edge
    x = u_lo + rng.uniform(0, 10)
    while x < u_hi:
        if cross is None or abs(x - cross[0]) > cross[1] + 1:
            if rng.random() < 0.5:
                _tree(b, x, side * (half + sidewalk - 0.6))
            else:
                b.add_static(x, side * (half + 0.4), 0, 0.3, 0.3, rng.uniform(3, 7), manmade)
        x += rng.uniform(10, 25)
    return strips


def _facade(b: _Builder, u0, u1, side, v_front, height):
    """A building as Occ3D sees it: the lidar-facing shell only (front and side walls, a roof if low)."""
    if u1 - u0 < 2:
        return
    manmade = b.cls("manmade")
    t, depth = 0.8, 6.0
    b.add_static(0.5 * (u0 + u1), side * (v_front + 0.5 * t), -0.4, u1 - u0, t, height + 0.4, manmade)
    for x in (u0 + 0.5 * t, u1 - 0.5 * t):
        b.add_static(x, side * (v_front + 0.5 * depth), -0.4, t, depth, height + 0.4, manmade)
    if height < 6:
        b.add_static(0.5 * (u0 + u1), side * (v_front + 0.5 * depth), height - 0.4, u1 - u0, depth, 0.4,
                     manmade)


def _tree(b: _Builder, u, v):
    rng = b.rng
    veg = b.cls("vegetation")
    trunk = rng.uniform(2.6, 4.0)  # crowns above the lidar (2.4 m): street trees are pruned high
    crown = rng.uniform(2.5, 5.5)
    b.add_static(u, v, 0, 0.5, 0.5, trunk + 0.2, veg)
    b.add_static(u, v, trunk, crown, crown * rng.uniform(0.8, 1.0), rng.uniform(2.5, 5.0), veg,
                 rng.uniform(0, np.pi / 2))


def _parked_rows(b: _Builder, park, half, u_lo, u_hi, cross, forced):
    rng = b.rng
    fill = float(np.clip(0.1 + 0.25 * b.density, 0.1, 0.85))
    for side in (1, -1):
        if not park[side]:
            continue
        v = side * (half[side] - 0.5 * PARK_W)
        u = u_lo + rng.uniform(0, 5)
        while u < u_hi:
            cat = _choose(rng, PARKED_MIX)
            force = side == 1 and forced and u > 4.0
            if force:
                cat = forced.pop(0)
            elif cross is not None and abs(u - cross[0]) < cross[1] + 6:
                u += 4.0
                continue
            if cat in ("vehicle.motorcycle", "vehicle.bicycle"):   # a few side by side
                n = int(rng.integers(2, 5))
                attr = "cycle.without_rider"
                for _ in range(n):
                    if force or rng.random() < fill:
                        b.add(cat, (u + 0.4, v + side * 0.3), side * np.pi / 2 + rng.normal(0, 0.1),
                              attribute=attr)
                    u += rng.uniform(0.8, 1.1)
                u += rng.uniform(0.3, 1.5)
                continue
            size = catalog.sample_size(rng, cat)
            if force or rng.random() < fill:
                yaw = (0.0 if rng.random() < 0.8 else np.pi) + rng.normal(0, 0.03)
                b.add(cat, (u + 0.5 * size[0], v + rng.normal(0, 0.1)), yaw, attribute="vehicle.parked",
                      size=size)
            u += size[0] + rng.uniform(0.25, 2.5)


def _traffic(b: _Builder, lanes, ego_speed, ego_v, u_lo, u_hi, length):
    rng = b.rng
    for side in (1, -1):          # side -1 lanes drive towards +u (the ego direction)
        for k in range(lanes):
            v = side * (k + 0.5) * LANE_W
            ego_lane = side == -1 and k == 0
            if ego_lane:
                speed = ego_speed
            else:
                speed = float(rng.choice([0.0, rng.uniform(3, 14)], p=[0.2, 0.8]))
            direction = 1.0 if side == -1 else -1.0
            vel = (direction * speed, 0.0)
            # objects are spread over the range the ego car will see, shifted back by their travel
            span_lo, span_hi = u_lo - speed * 0.5 * 40, u_hi + speed * 0.5 * 40
            u = span_lo + rng.uniform(0, 10)
            mean_gap = 18.0 / max(b.density, 0.2) if speed > 0 else 3.0 + 6.0 / max(b.density, 0.2)
            while u < span_hi:
                cat = _choose(rng, TRAFFIC_MIX)
                size = catalog.sample_size(rng, cat)
                if ego_lane and -size[0] - 10 < u < 12:
                    u += 12.0
                    continue
                moving = speed > 0.3
                if cat in ("vehicle.bicycle", "vehicle.motorcycle"):
                    attr = "cycle.with_rider"
                else:
                    attr = "vehicle.moving" if moving else "vehicle.stopped"
                yaw = 0.0 if direction > 0 else np.pi
                cu = u + 0.5 * size[0]
                if cat == "vehicle.trailer":  # a truck pulling it
                    b.add("vehicle.truck", (cu + direction * (0.5 * size[0] + 3.6), v), yaw, vel, attr,
                          size=(6.0, size[1], 3.4))
                    u += 7.0
                off = rng.normal(0, 0.15) + (side * 1.1 if cat == "vehicle.bicycle" else 0.0)
                b.add(cat, (cu, v + off), yaw + rng.normal(0, 0.01), vel, attr, size=size)
                u += size[0] + 2.0 + rng.exponential(mean_gap)


def _pedestrian(b: _Builder, p, yaw, vel, attribute=None):
    cat = _choose(b.rng, WALKER_MIX)
    if cat == "stroller":
        b.add("human.pedestrian.adult", p, yaw, vel, attribute)
        d = 0.85
        return b.add("human.pedestrian.stroller", (p[0] + d * np.cos(yaw), p[1] + d * np.sin(yaw)), yaw, vel)
    if cat == "dog":
        b.add("human.pedestrian.adult", p, yaw, vel, attribute)
        return b.add("animal", (p[0] + 0.3 * np.cos(yaw) - 0.6 * np.sin(yaw),
                                p[1] + 0.3 * np.sin(yaw) + 0.6 * np.cos(yaw)), yaw, vel)
    if cat in ("human.pedestrian.wheelchair", "human.pedestrian.personal_mobility"):
        attribute = ""
    if cat == "human.pedestrian.personal_mobility":
        vel = (vel[0] * 2.5, vel[1] * 2.5)
    return b.add(cat, p, yaw, vel, attribute)


def _sidewalk_life(b: _Builder, half, sidewalk, u_lo, u_hi, cross):
    rng = b.rng
    n_walkers = rng.poisson(b.density * (u_hi - u_lo) / 30.0)
    for _ in range(n_walkers):
        side = 1 if rng.random() < 0.5 else -1
        p = (rng.uniform(u_lo, u_hi), side * (half[side] + rng.uniform(0.5, sidewalk - 0.5)))
        if rng.random() < 0.3:
            _pedestrian(b, p, rng.uniform(-np.pi, np.pi), (0.0, 0.0), "pedestrian.standing")
        else:
            sp = rng.uniform(0.8, 1.7) * (1 if rng.random() < 0.5 else -1)
            _pedestrian(b, p, 0.0 if sp > 0 else np.pi, (sp, 0.0), "pedestrian.moving")
    # crowds: dense groups at a corner, a bus stop, a plaza
    for _ in range(rng.poisson(0.5 * b.density)):
        side = 1 if rng.random() < 0.5 else -1
        cu = rng.uniform(u_lo + 40, u_hi - 40)
        cv = side * (half[side] + 0.5 * sidewalk + rng.uniform(-0.3, 2.0))
        n = 3 + rng.poisson(4 * b.density)
        spacing = rng.uniform(0.55, 0.9)
        cols = max(2, int(np.ceil(np.sqrt(n * 1.5))))
        moving = rng.random() < 0.35
        vel = (rng.choice([-1.1, 1.1]) if moving else 0.0, 0.0)
        for i in range(n):
            du = (i % cols - 0.5 * cols) * spacing + rng.normal(0, 0.1)
            dv = (i // cols - 0.5 * n / cols) * spacing * side + rng.normal(0, 0.1)
            attr = "pedestrian.moving" if moving else (
                "pedestrian.sitting_lying_down" if rng.random() < 0.05 else "pedestrian.standing")
            yaw = (0.0 if vel[0] >= 0 else np.pi) if moving else rng.uniform(-np.pi, np.pi)
            _pedestrian(b, (cu + du, cv + dv), yaw, vel, attr)
    # people crossing the street at the intersection or a crosswalk
    if cross is not None:
        for _ in range(rng.poisson(2.0 * b.density)):
            sp = rng.uniform(0.9, 1.6) * (1 if rng.random() < 0.5 else -1)
            p = (cross[0] - cross[1] - rng.uniform(0.5, 2.0), rng.uniform(-20, 20))
            _pedestrian(b, p, np.pi / 2 if sp > 0 else -np.pi / 2, (0.0, sp), "pedestrian.moving")
    # barrier lines along the kerb (footpath works, event fences)
    for _ in range(rng.poisson(0.35 * b.density)):
        side = 1 if rng.random() < 0.5 else -1
        u = rng.uniform(u_lo + 20, u_hi - 20)
        for _ in range(int(rng.integers(3, 11))):
            size = catalog.sample_size(rng, "movable_object.barrier")
            b.add("movable_object.barrier", (u + 0.5 * size[1], side * (half[side] + 0.35)),
                  np.pi / 2 + rng.normal(0, 0.03), size=size)
            u += size[1] + rng.uniform(0.0, 0.3)
    # bins and carts at the kerb, sometimes two touching
    for _ in range(rng.poisson(0.6 * b.density * (u_hi - u_lo) / 60.0)):
        side = 1 if rng.random() < 0.5 else -1
        u = rng.uniform(u_lo, u_hi)
        v = side * (half[side] + sidewalk - 0.4)
        for j in range(int(rng.integers(1, 4))):
            b.add("movable_object.pushable_pullable", (u + j * 0.72, v), rng.normal(0, 0.05))


def _construction_zone(b: _Builder, half, u0, lanes):
    """Barriers end to end along a lane edge, cones along them, a machine and workers inside."""
    rng = b.rng
    side = 1 if rng.random() < 0.5 else -1
    v_line = side * (half[side] - rng.uniform(2.0, 3.0))
    n = int(rng.integers(4, 14))
    u = u0
    for _ in range(n):
        size = catalog.sample_size(rng, "movable_object.barrier")
        b.add("movable_object.barrier", (u + 0.5 * size[1], v_line + rng.normal(0, 0.05)),
              np.pi / 2 + rng.normal(0, 0.03), size=size)
        u += size[1] + rng.uniform(0.0, 0.35)
    x = u0 + rng.uniform(0, 1)
    while x < u:
        b.add("movable_object.trafficcone", (x, v_line - side * rng.uniform(0.5, 0.8)), rng.uniform(0, np.pi))
        x += rng.uniform(1.2, 3.0)
    inside = v_line + side * 0.5 * (half[side] - abs(v_line))
    if rng.random() < 0.6:
        b.add("vehicle.construction", (0.5 * (u0 + u), inside), rng.normal(0, 0.2),
              attribute="vehicle.parked")
    for _ in range(int(rng.integers(1, 5))):
        b.add("human.pedestrian.construction_worker", (rng.uniform(u0, u), inside + rng.normal(0, 0.5)),
              rng.uniform(-np.pi, np.pi), attribute="pedestrian.standing")
    if rng.random() < 0.5:
        b.add("movable_object.debris", (rng.uniform(u0, u), inside), rng.uniform(0, np.pi))


def _bicycle_rack(b: _Builder, half, sidewalk, u0):
    rng = b.rng
    side = 1 if rng.random() < 0.5 else -1
    size = catalog.sample_size(rng, "static_object.bicycle_rack")
    v = side * (half[side] + min(sidewalk - 0.5 * size[1], 0.5 * size[1] + 0.3))
    b.add("static_object.bicycle_rack", (u0, v), 0.0, size=size)
    x = u0 - 0.5 * size[0] + 0.35
    while x < u0 + 0.5 * size[0] - 0.2:
        if rng.random() < 0.75:
            b.add("vehicle.bicycle", (x, v + rng.normal(0, 0.05)), np.pi / 2 + rng.normal(0, 0.05),
                  attribute="cycle.without_rider")
        x += rng.uniform(0.55, 0.8)


def annotate_seen(scene: Scene, counts: dict[tuple[int, int], int]) -> None:
    """Keep the annotations of each instance from the first to the last sample the lidar saw it.

    As in nuScenes, an object is labelled once it has lidar points, and through short occlusions
    in between (those annotations have 0 points); an object never seen is not in the dataset at
    all. ``counts[(i, k)]`` = points of instance i at sample k, for every (i, k in its candidates).
    """
    n = scene.n_samples
    for i, inst in enumerate(scene.instances):
        seen = [k for k in inst.samples if counts.get((i, k), 0) > 0]
        if not seen:
            inst.samples = []
            continue
        k0, k1 = seen[0], seen[-1]
        if k0 == k1:  # a single annotation has no devkit velocity: extend to a neighbour
            k1 = k0 + 1 if k0 + 1 < n else k0
            k0 = k0 - 1 if k1 == k0 else k0
        inst.samples = list(range(k0, k1 + 1))


def _assign_samples(scene: Scene) -> None:
    """Candidate samples of each instance: the contiguous run where it is near the ego car."""
    n = scene.n_samples
    ego = np.array([scene.ego_road_pose(k)[:2] for k in range(n)])
    t = np.array([scene.time(k) for k in range(n)])
    for inst in scene.instances:
        pos = np.stack([inst.p0[0] + inst.vel[0] * t, inst.p0[1] + inst.vel[1] * t], 1)
        near = np.flatnonzero(np.hypot(*(pos - ego).T) < ANNOTATION_RANGE)
        if len(near) == 0:
            inst.samples = []
            continue
        inst.samples = list(range(int(near[0]), int(near[-1]) + 1))
