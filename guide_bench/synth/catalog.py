"""The nuScenes vocabulary of the synthetic world: categories, attributes, sizes, shapes.

Sizes are (length, width, height) means and spreads close to the nuScenes annotation statistics;
frequencies follow the nuScenes trainval annotation counts (in thousands) and only weight the
"free" objects: rows, crowds and construction zones add their own members.
Shapes are lists of parts (oriented boxes in the object frame, x forward, z up from the ground);
some parts stick out of the annotated box (mirrors, open doors, carried bags, riders' heads),
as real objects do.
"""

from __future__ import annotations

import numpy as np

from guide_bench.core.protocol import Protocol

# category name -> (description, nuScenes trainval annotation count in thousands)
CATEGORIES: dict[str, tuple[str, float]] = {
    "animal": ("All animals, e.g. cats, rats, dogs, deer, birds.", 0.8),
    "human.pedestrian.adult": ("Adult subcategory.", 208.0),
    "human.pedestrian.child": ("Child subcategory.", 2.1),
    "human.pedestrian.construction_worker": ("Construction worker", 9.2),
    "human.pedestrian.personal_mobility": ("A small electric or self-propelled vehicle.", 0.7),
    "human.pedestrian.police_officer": ("Police officer.", 0.7),
    "human.pedestrian.stroller": ("Strollers.", 1.4),
    "human.pedestrian.wheelchair": ("Wheelchairs.", 0.5),
    "movable_object.barrier": ("Temporary road barrier placed in the scene.", 152.0),
    "movable_object.debris": ("Movable object that is left on the driveable surface.", 3.0),
    "movable_object.pushable_pullable": ("Objects that a pedestrian may push or pull.", 24.6),
    "movable_object.trafficcone": ("All types of traffic cone.", 97.0),
    "static_object.bicycle_rack": ("Area or device intended to park or secure the bicycles.", 2.7),
    "vehicle.bicycle": ("Human or electric powered 2-wheeled vehicle.", 11.9),
    "vehicle.bus.bendy": ("Bendy bus subcategory.", 1.8),
    "vehicle.bus.rigid": ("Rigid bus subcategory.", 14.5),
    "vehicle.car": ("Vehicle designed primarily for personal use.", 493.0),
    "vehicle.construction": ("Vehicles primarily designed for construction.", 14.7),
    "vehicle.emergency.ambulance": ("All types of ambulances.", 0.05),
    "vehicle.emergency.police": ("All types of police vehicles.", 0.6),
    "vehicle.motorcycle": ("Gasoline or electric powered 2-wheeled vehicle.", 12.6),
    "vehicle.trailer": ("Any vehicle trailer.", 24.8),
    "vehicle.truck": ("Vehicles primarily designed to haul cargo.", 88.5),
}

ATTRIBUTES: dict[str, str] = {
    "vehicle.moving": "Vehicle is moving.",
    "vehicle.stopped": (
        "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move."),
    "vehicle.parked": "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    "cycle.with_rider": "There is a rider on the bicycle or motorcycle.",
    "cycle.without_rider": "There is NO rider on the bicycle or motorcycle.",
    "pedestrian.sitting_lying_down": "The human is sitting or lying down.",
    "pedestrian.standing": "The human is standing.",
    "pedestrian.moving": "The human is moving.",
}

# token, level, description (the nuScenes visibility table)
VISIBILITIES = [
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
]

_VEHICLE = ("vehicle.moving", "vehicle.stopped", "vehicle.parked")
_CYCLE = ("cycle.with_rider", "cycle.without_rider")
_PEDESTRIAN = ("pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down")


def allowed_attributes(category: str) -> tuple[str, ...]:
    """Attributes a category may carry in nuScenes (at most one per annotation)."""
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return _CYCLE
    if category.startswith("vehicle."):
        return _VEHICLE
    if category in ("human.pedestrian.adult", "human.pedestrian.child",
                    "human.pedestrian.construction_worker", "human.pedestrian.police_officer"):
        return _PEDESTRIAN
    return ()


# category -> mean (l, w, h) and relative spread
SIZES: dict[str, tuple[tuple[float, float, float], float]] = {
    "animal": ((0.8, 0.35, 0.6), 0.25),
    "human.pedestrian.adult": ((0.73, 0.67, 1.76), 0.08),
    "human.pedestrian.child": ((0.5, 0.5, 1.2), 0.1),
    "human.pedestrian.construction_worker": ((0.75, 0.7, 1.8), 0.07),
    "human.pedestrian.personal_mobility": ((1.2, 0.6, 1.7), 0.1),
    "human.pedestrian.police_officer": ((0.73, 0.7, 1.8), 0.06),
    "human.pedestrian.stroller": ((0.95, 0.6, 1.1), 0.1),
    "human.pedestrian.wheelchair": ((1.1, 0.7, 1.3), 0.08),
    "movable_object.barrier": ((0.5, 2.5, 0.98), 0.1),
    "movable_object.debris": ((0.8, 0.6, 0.4), 0.4),
    "movable_object.pushable_pullable": ((0.7, 0.6, 1.1), 0.2),
    "movable_object.trafficcone": ((0.41, 0.41, 1.07), 0.12),
    "static_object.bicycle_rack": ((5.0, 1.8, 1.1), 0.3),
    "vehicle.bicycle": ((1.7, 0.6, 1.28), 0.08),
    "vehicle.bus.bendy": ((18.0, 2.95, 3.3), 0.04),
    "vehicle.bus.rigid": ((11.2, 2.94, 3.47), 0.08),
    "vehicle.car": ((4.62, 1.95, 1.73), 0.09),
    "vehicle.construction": ((6.4, 2.7, 3.2), 0.15),
    "vehicle.emergency.ambulance": ((6.3, 2.3, 2.7), 0.05),
    "vehicle.emergency.police": ((4.9, 1.95, 1.6), 0.05),
    "vehicle.motorcycle": ((2.1, 0.77, 1.47), 0.1),
    "vehicle.trailer": ((10.0, 2.9, 3.8), 0.2),
    "vehicle.truck": ((6.9, 2.5, 2.8), 0.2),
}


def detection_name(category: str, protocol: Protocol) -> str | None:
    """The devkit's detection name of a category (protocol mapping), None for general objects."""
    return protocol.category_to_detection.get(category)


def occ3d_class(category: str, protocol: Protocol) -> int:
    """Occ3D semantic index of the voxels of an object of this category (general objects:
    the protocol's ``build_gt.general_occ3d_class``)."""
    name = protocol.category_to_detection.get(category)
    if name is None:
        return protocol.build_gt.general_occ3d_class
    return protocol.occ3d_index(name)


def sample_size(rng: np.random.Generator, category: str) -> tuple[float, float, float]:
    (ln, w, h), spread = SIZES[category]
    f = np.clip(1.0 + spread * rng.standard_normal(3), 1 - 2.5 * spread, 1 + 2.5 * spread)
    return float(ln * f[0]), float(w * f[1]), float(h * (0.5 * f[1] + 0.5 * f[2]))


def _part(x, y, z0, ln, w, h, yaw=0.0):
    """A part: centre (x, y) in the object frame, from height z0 above ground up to z0 + h."""
    return (x, y, z0 + 0.5 * h, ln, w, h, yaw)


def shape_parts(rng: np.random.Generator, category: str, size, attribute: str) -> list[tuple]:
    """The object's true shape as parts (x, y, z_centre, l, w, h, yaw), z above the ground.

    The annotated box is (0, 0, h/2, l, w, h, 0). Parts may stick out of it by up to ~0.5 m.
    """
    ln, w, h = size
    if category.startswith("vehicle.") and category not in ("vehicle.bicycle", "vehicle.motorcycle"):
        return _vehicle_parts(rng, category, ln, w, h, attribute)
    if category in ("vehicle.bicycle", "vehicle.motorcycle", "human.pedestrian.personal_mobility"):
        return _cycle_parts(rng, ln, w, h, attribute == "cycle.with_rider"
                            or category == "human.pedestrian.personal_mobility")
    if category.startswith("human.pedestrian.") and category not in (
            "human.pedestrian.stroller", "human.pedestrian.wheelchair"):
        return _pedestrian_parts(rng, ln, w, h, attribute)
    if category == "movable_object.trafficcone":
        return [_part(0, 0, 0, ln, w, 0.08), _part(0, 0, 0.08, 0.6 * ln, 0.6 * w, h - 0.08)]
    if category == "movable_object.barrier":
        return [_part(0, 0, 0.15, ln * 0.8, w, h - 0.15), _part(0, 0.42 * w, 0, ln, 0.12 * w, 0.15),
                _part(0, -0.42 * w, 0, ln, 0.12 * w, 0.15)]
    if category == "static_object.bicycle_rack":
        n = max(2, int(ln / 0.8))
        return [_part(-0.5 * ln + (i + 0.5) * ln / n, 0, 0, 0.12, w * 0.9, 0.8) for i in range(n)] + [
            _part(0, 0, 0.7, ln, 0.12, 0.12)]
    if category == "human.pedestrian.wheelchair":
        return [_part(0, 0, 0, ln * 0.7, w, 0.6), _part(-0.1 * ln, 0, 0.6, 0.45, 0.45, h - 0.6 + 0.12)]
    if category == "human.pedestrian.stroller":
        return [_part(0.1 * ln, 0, 0.3, 0.7 * ln, w, 0.55), _part(-0.4 * ln, 0, 0.5, 0.15, w * 0.9, h - 0.5)]
    if category == "animal":
        return [_part(0, 0, 0.3 * h, ln * 0.8, w, 0.7 * h),
                _part(0.45 * ln, 0, 0.6 * h, 0.25, w * 0.8, 0.4 * h)]
    return [_part(0, 0, 0, ln, w, h)]


def _vehicle_parts(rng, category, ln, w, h, attribute):
    parts = [_part(0, 0, 0.25, ln, w, h * 0.55 - 0.25),          # body above the wheels
             _part(-0.05 * ln, 0, h * 0.55, ln * 0.62, w * 0.94, h * 0.45),   # cabin / box
             _part(0.33 * ln, 0, 0, 0.7, w * 0.95, 0.25), _part(-0.33 * ln, 0, 0, 0.7, w * 0.95, 0.25)]
    if category in ("vehicle.bus.rigid", "vehicle.bus.bendy", "vehicle.truck", "vehicle.trailer",
                    "vehicle.construction", "vehicle.emergency.ambulance"):
        parts[1] = _part(0, 0, h * 0.55, ln, w, h * 0.45)
    if category != "vehicle.trailer":
        # side mirrors: excluded from nuScenes boxes by the annotation rules
        out = 0.45 if category.startswith("vehicle.bus") else rng.uniform(0.18, 0.3)
        mx = 0.5 * ln - (0.25 if category.startswith("vehicle.bus") else 0.3 * ln)
        mz = h * (0.6 if category.startswith("vehicle.bus") else 0.55)
        for side in (1, -1):
            parts.append(_part(mx, side * (0.5 * w + 0.5 * out), mz, 0.2, out, 0.22))
    if category in ("vehicle.car", "vehicle.emergency.police") and attribute != "vehicle.moving" \
            and rng.random() < 0.15:
        side = 1 if rng.random() < 0.5 else -1                  # an open door, hinged at its front
        ang = rng.uniform(0.35, 0.6)
        dl = 1.0
        hx, hy = 0.15 * ln, side * 0.5 * w
        cx, cy = hx - 0.5 * dl * np.cos(ang), hy + side * 0.5 * dl * np.sin(ang)
        parts.append((cx, cy, 0.3 + 0.45 * h, dl, 0.1, 0.8 * h - 0.3, -side * ang))
    if category == "vehicle.construction":
        parts.append(_part(0.5 * ln + 0.2, 0, 0.2, 0.6, w * 0.9, 0.8))   # bucket in front
    return parts


def _cycle_parts(rng, ln, w, h, rider):
    parts = [_part(0.35 * ln, 0, 0, 0.5, 0.3, 0.6), _part(-0.35 * ln, 0, 0, 0.5, 0.3, 0.6),
             _part(0, 0, 0.35, 0.8 * ln, 0.4, 0.45), _part(0.38 * ln, 0, 0.8, 0.15, w * 1.3, 0.12)]
    if rider:
        top = h + rng.uniform(0.0, 0.25)  # the rider's head often tops the box
        parts += [_part(-0.05 * ln, 0, 0.7, 0.45, 0.5, top - 0.95),
                  _part(-0.05 * ln, 0, top - 0.3, 0.3, 0.3, 0.3)]
    return parts


def _pedestrian_parts(rng, ln, w, h, attribute):
    if attribute == "pedestrian.sitting_lying_down":
        return [_part(0, 0, 0, ln, w, h)]
    parts = [_part(0, 0, 0, 0.35 * ln, 0.55 * w, 0.5 * h), _part(0, 0, 0.5 * h, 0.55 * ln, 0.8 * w, 0.35 * h),
             _part(0, 0, 0.85 * h, 0.35, 0.3, 0.15 * h)]
    r = rng.random()
    if r < 0.25:    # a bag carried at the side
        side = 1 if rng.random() < 0.5 else -1
        parts.append(_part(0, side * (0.5 * w + rng.uniform(0.0, 0.2)), 0.4 * h, 0.35, 0.3, 0.4))
    elif r < 0.33:  # an umbrella over the head
        parts.append(_part(0, 0, h + 0.05, 1.0, 1.0, 0.15))
    elif r < 0.4:   # a suitcase pulled behind
        parts.append(_part(-0.5 * ln - 0.25, 0, 0, 0.35, 0.45, 0.75))
    return parts
