"""Sensor rig of the synthetic ego car: LIDAR_TOP and six cameras with nuScenes-like calibration.

Mounting positions and intrinsics are rounded values of a real nuScenes log. Rotations are pure
yaw (plus the fixed camera axis permutation), so a box that is yaw-only in the global frame
stays yaw-only in every sensor frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from guide_bench.core.errors import UserError

IMAGE_SIZE = (1600, 900)

# channel -> (translation in the ego frame, yaw of the optical axis in degrees, focal, cx, cy)
CAMERAS = {
    "CAM_FRONT": ((1.70, 0.016, 1.51), 0.0, 1266.4, 816.3, 491.5),
    "CAM_FRONT_RIGHT": ((1.55, -0.494, 1.50), -55.0, 1260.8, 808.0, 495.3),
    "CAM_FRONT_LEFT": ((1.58, 0.501, 1.51), 55.0, 1272.6, 826.6, 479.8),
    "CAM_BACK": ((0.03, 0.003, 1.58), 180.0, 809.2, 829.2, 481.8),
    "CAM_BACK_LEFT": ((1.04, 0.485, 1.59), 110.0, 1256.7, 817.8, 452.0),
    "CAM_BACK_RIGHT": ((1.01, -0.480, 1.56), -110.0, 1259.5, 807.3, 501.2),
}
LIDAR_TRANSLATION = (0.943713, 0.0, 1.84023)
LIDAR_YAW = -np.pi / 2  # the nuScenes LIDAR_TOP x axis points to the right of the car

# Velodyne HDL-32E-like pattern: 32 beams from -30.67 to +10.67 degrees. Occ3D's masks come from
# many aggregated sweeps, so the mask rays interleave LIDAR_DENSIFY elevations per beam gap; every
# LIDAR_DENSIFY-th elevation is a real beam (the single sweep that gives num_lidar_pts).
LIDAR_BEAMS = 32
LIDAR_DENSIFY = 2
LIDAR_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, (LIDAR_BEAMS - 1) * LIDAR_DENSIFY + 1)
LIDAR_AZIMUTHS = 1080
CAMERA_PIXEL_STRIDE = 8


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quat_z(yaw: float) -> list[float]:
    """Quaternion [w, x, y, z] of a rotation by ``yaw`` about z."""
    return [float(np.cos(0.5 * yaw)), 0.0, 0.0, float(np.sin(0.5 * yaw))]


def quat_from_matrix(m: np.ndarray) -> list[float]:
    """Quaternion [w, x, y, z] of a rotation matrix (m proper, trace method with branches)."""
    t = np.trace(m)
    if t > 0:
        s = 2.0 * np.sqrt(t + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    if q[0] < 0:
        q = -q
    return [float(v) for v in q / np.linalg.norm(q)]


# camera axes (x right, y down, z forward) expressed in a forward-looking ego frame
_CAM_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class Camera:
    channel: str
    translation: np.ndarray  # (3,) camera centre in the ego frame
    rotation: np.ndarray  # (3, 3) camera -> ego
    intrinsic: np.ndarray  # (3, 3)


def cameras(size: tuple[int, int] = IMAGE_SIZE) -> list[Camera]:
    """The six cameras; ``size`` (width, height) scales the intrinsics of the 1600 x 900 rig
    (same field of view: pixel coordinates scale with the image, pixel centres at i + 0.5)."""
    sx, sy = size[0] / IMAGE_SIZE[0], size[1] / IMAGE_SIZE[1]
    out = []
    for channel, (t, yaw_deg, f, cx, cy) in CAMERAS.items():
        rot = rot_z(np.deg2rad(yaw_deg)) @ _CAM_AXES
        k = np.array([[f * sx, 0.0, cx * sx], [0.0, f * sy, cy * sy], [0.0, 0.0, 1.0]])
        out.append(Camera(channel, np.array(t, float), rot, k))
    return out


def parse_camera_size(text: str) -> tuple[int, int]:
    """'WxH' -> (W, H); a clear error for anything else."""
    try:
        w, h = (int(x) for x in str(text).lower().split("x"))
    except ValueError:
        raise UserError(f"camera size must look like 1600x900 (WIDTHxHEIGHT), got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise UserError(f"camera size {w}x{h} is outside 16..8192 pixels per side")
    return w, h


def lidar_rotation() -> np.ndarray:
    return rot_z(LIDAR_YAW)


@cache
def _lidar_rays() -> np.ndarray:
    el = np.deg2rad(LIDAR_ELEVATIONS_DEG)[:, None]
    az = (np.arange(LIDAR_AZIMUTHS) + 0.5) * (2 * np.pi / LIDAR_AZIMUTHS)
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) * np.ones_like(az)], -1)
    d = np.ascontiguousarray(d.reshape(-1, 3))
    d.flags.writeable = False
    return d


def lidar_rays() -> np.ndarray:
    """Unit ray directions (N, 3) in the ego frame, elevation-major (see ``lidar_sweep_rays``)."""
    return _lidar_rays()


LIDAR_MAX_RANGE = 80.0


def lidar_sweep_elevations() -> np.ndarray:
    """Elevations (radians) of the 32 real beams."""
    return np.deg2rad(LIDAR_ELEVATIONS_DEG[::LIDAR_DENSIFY])


def lidar_sweep_rays() -> np.ndarray:
    """Boolean (N,) over ``lidar_rays()``: the rays of one real 32-beam sweep."""
    beam = np.arange(len(LIDAR_ELEVATIONS_DEG)) % LIDAR_DENSIFY == 0
    return np.repeat(beam, LIDAR_AZIMUTHS)


def camera_rays(camera: Camera, stride: int = CAMERA_PIXEL_STRIDE) -> np.ndarray:
    """Unit directions (N, 3) in the ego frame of rays through every ``stride``-th pixel centre."""
    return _camera_rays(camera.channel, stride)


@cache
def _camera_rays(channel: str, stride: int) -> np.ndarray:
    camera = next(c for c in cameras() if c.channel == channel)
    w, h = IMAGE_SIZE
    u, v = np.meshgrid(np.arange(stride / 2, w, stride), np.arange(stride / 2, h, stride))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 0)
    d = camera.rotation @ (np.linalg.inv(camera.intrinsic) @ pix)
    d = np.ascontiguousarray((d / np.linalg.norm(d, axis=0)).T)
    d.flags.writeable = False
    return d
