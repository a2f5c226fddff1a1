"""Speed of the numba splat (guide_bench.splat) against a vectorised numpy implementation
of the same truncated computation, on nuScenes-like frames (docs/splat.md).

    python -m benchmarks splat [--quick]
"""

from __future__ import annotations

import math
import time

import numpy as np

from benchmarks.harness import Comparison, Timing, compare
from guide_bench import _splat_kernels as _k
from guide_bench import splat as sp
from guide_bench.protocol import load_protocol

# nuScenes val class mix (fractions) and mean box sizes (l, w, h), GUIDE class order.
CLASS_MIX = {
    "car": 0.42, "truck": 0.07, "construction_vehicle": 0.012, "bus": 0.015, "trailer": 0.02,
    "barrier": 0.12, "motorcycle": 0.011, "bicycle": 0.01, "pedestrian": 0.19, "traffic_cone": 0.08,
}
MEAN_LWH = {
    "car": (4.63, 1.95, 1.73), "truck": (6.93, 2.51, 2.84), "construction_vehicle": (6.37, 2.85, 3.19),
    "bus": (10.9, 2.94, 3.47), "trailer": (12.3, 2.90, 3.87), "barrier": (0.50, 2.53, 0.98),
    "motorcycle": (2.11, 0.77, 1.47), "bicycle": (1.70, 0.60, 1.28), "pedestrian": (0.73, 0.67, 1.77),
    "traffic_cone": (0.41, 0.41, 1.07),
}


def quat_mul(a, b):
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], -1)


def nuscenes_like_frame(n, k, seed=0):
    """n instances of k Gaussians: boxes of the nuScenes class mix and sizes spread over the
    grid, Gaussians inside each box with scales ~ box size / (2 k^(1/3)), yaw-aligned."""
    rng = np.random.default_rng(seed)
    classes = load_protocol().detection_classes
    frac = np.array([CLASS_MIX[c] for c in classes])
    labels = rng.choice(len(classes), size=n, p=frac / frac.sum())
    lwh = np.array([MEAN_LWH[classes[c]] for c in labels]) * rng.lognormal(0, 0.1, (n, 3))
    yaw = rng.uniform(-np.pi, np.pi, n)
    centre = np.stack([rng.uniform(-38, 38, n), rng.uniform(-38, 38, n), -1.0 + lwh[:, 2] / 2 + 0.3], 1)
    boxes = np.concatenate([centre, lwh, yaw[:, None]], 1)
    local = rng.uniform(-0.5, 0.5, (n, k, 3)) * lwh[:, None, :]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    means = np.stack([c * local[..., 0] - s * local[..., 1] + centre[:, None, 0],
                      s * local[..., 0] + c * local[..., 1] + centre[:, None, 1],
                      local[..., 2] + centre[:, None, 2]], -1)
    scales = lwh[:, None, :] / (2 * k ** (1 / 3)) * rng.lognormal(0, 0.25, (n, k, 3))
    qyaw = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)[:, None, :]
    jitter = rng.normal(0, 0.15, (n, k, 4))
    jitter[..., 0] = 1.0
    rotations = quat_mul(np.broadcast_to(qyaw, (n, k, 4)), jitter)
    return means, scales, rotations, labels, boxes
