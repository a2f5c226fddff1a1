"""Index layout of the box state and small rotation helpers shared by the modules.

Box state (11): ``x, y, z, log l, log w, log h, sin yaw, cos yaw, vx, vy, vz`` in the ego frame;
index 3 is the length along the heading. Gaussian state (10): ``xyz (or offset), scale (3),
quaternion w, x, y, z``.
"""

from __future__ import annotations

import torch

X, Y, Z, L, W, H, SIN, COS, VX, VY, VZ = range(11)
POS = [X, Y, Z]
SIZE = [L, W, H]
YAW = [SIN, COS]
VEL = [VX, VY, VZ]
REFINED = [X, Y, Z, L, W, H, SIN, COS]   # added to the anchor by the refinement


def yaw_matrix(box: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotation about z from the (sin, cos) of a box state (not normalised)."""
    s, c = box[..., SIN], box[..., COS]
    zero, one = torch.zeros_like(s), torch.ones_like(s)
    return torch.stack([c, -s, zero, s, c, zero, zero, zero, one], dim=-1).reshape(*s.shape, 3, 3)


def quat_matrix(q: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotation matrix R(q) of unit quaternions (w, x, y, z)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(*q.shape[:-1], 3, 3)


def gaussian_covariance(scale: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
    """The released covariance ``(S R)^T (S R) = R^T S^2 R``: principal axes are the rows of R(q)."""
    r = quat_matrix(quat)
    sr = scale[..., :, None] * r
    return sr.transpose(-1, -2) @ sr
