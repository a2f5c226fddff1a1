"""Quaternion helpers (w, x, y, z; Hamilton convention, as nuScenes and pyquaternion) and the
voxels of an oriented box (:func:`box_voxels`, the one box -> voxels of the toolkit, with its
two boundary conventions)."""

from __future__ import annotations

import numpy as np

from guide_bench.core.errors import UserError


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) quaternions."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, np.float64), -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations of (..., 4) quaternions, normalised first (as pyquaternion does)."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=-2)


def yaw_of_quat(q) -> float:
    """Heading (rotation about z) of a quaternion, as nuScenes' ``quaternion_yaw``."""
    w, x, y, z = q
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def rows_times(x: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``x @ m`` for (n, 3) rows and a 3x3 matrix, as three products summed in a fixed order.

    BLAS's ``@`` may round differently with the batch size, the memory alignment or the
    process (seen: 1e-16 m box differences between worker processes), which would make GT
    files depend on how a run was split; elementwise numpy arithmetic does not.
    """
    x = np.asarray(x, np.float64)
    m = np.asarray(m, np.float64)
    return x[:, 0:1] * m[0] + x[:, 1:2] * m[1] + x[:, 2:3] * m[2]


def box_voxel_mask(box, grid) -> tuple[tuple[slice, slice, slice], np.ndarray]:
    """The ``"centred"`` convention of :func:`box_voxels` as a window and a boolean mask in it:
    voxels whose float64 centre ``lo + (i + 0.5) * voxel_size`` is inside the ego-frame box
    ``[x, y, z, l, w, h, yaw]``, ``|u| <= l/2``, ``|v| <= w/2``, ``|dz| <= h/2`` (inclusive)."""
    lo = np.asarray(grid.range_min)
    vs = grid.voxel_size
    shape = np.asarray(grid.shape)
    cx, cy, cz, ln, w, h, yaw = box
    r = 0.5 * np.hypot(ln, w)
    a = np.clip(np.floor((np.array([cx - r, cy - r, cz - 0.5 * h]) - lo) / vs).astype(int), 0, shape)
    b = np.clip(np.floor((np.array([cx + r, cy + r, cz + 0.5 * h]) - lo) / vs).astype(int) + 1, 0, shape)
    xs = lo[0] + (np.arange(a[0], b[0]) + 0.5) * vs - cx
    ys = lo[1] + (np.arange(a[1], b[1]) + 0.5) * vs - cy
    zs = lo[2] + (np.arange(a[2], b[2]) + 0.5) * vs - cz
    c, s = np.cos(yaw), np.sin(yaw)
    u = c * xs[:, None] + s * ys[None, :]
    v = -s * xs[:, None] + c * ys[None, :]
    inside_xy = (np.abs(u) <= 0.5 * ln) & (np.abs(v) <= 0.5 * w)
    inside = inside_xy[:, :, None] & (np.abs(zs) <= 0.5 * h)[None, None, :]
    return (slice(a[0], b[0]), slice(a[1], b[1]), slice(a[2], b[2])), inside



# ----------------------------------------------------------------------------- box -> voxels

BOUNDARIES = ("points_in_box", "centred")


def voxel_centres(grid, centres_dtype: str = "float32") -> tuple[np.ndarray, ...]:
    """Voxel centres per axis as the released GT tool computes them: ``(i + 0.5) / n * size + lo``
    with every term float32 (torch.linspace then float32 arithmetic)."""
    if centres_dtype != "float32":
        raise UserError(f"build_gt.centres_dtype {centres_dtype!r}: only float32 centres are implemented")
    f = np.float32
    out = []
    for lo, hi, n in zip(grid.range_min, grid.range_max, grid.shape):
        t = (np.arange(n, dtype=f) + f(0.5)) / f(n)
        out.append(np.ascontiguousarray(t * f(hi - lo) + f(lo), dtype=f))
    return tuple(out)


def points_in_box_edges(centre: np.ndarray, rotation: np.ndarray, half: np.ndarray) -> np.ndarray:
    """(N, 15) float64 parameters of the nuScenes devkit's points_in_box test for boxes of centre
    (N, 3), rotation (N, 3, 3) and half extents (N, 3) along the rotation's columns:
    ``p1 (3), i (3), j (3), k (3), i.i, j.j, k.k``, p1 the corner the edges i, j, k start from."""
    R, c = rotation, centre
    hx, hy, hz = half[:, 0:1], half[:, 1:2], half[:, 2:3]

    def corner(sx, sy, sz):  # R @ (sx hx, sy hy, sz hz) + c, written out
        return (R[:, :, 0] * (sx * hx) + R[:, :, 1] * (sy * hy) + R[:, :, 2] * (sz * hz)) + c

    p1 = corner(1, 1, 1)
    i = corner(-1, 1, 1) - p1
    j = corner(1, -1, 1) - p1
    k = corner(1, 1, -1) - p1
    dots = [(e * e).sum(axis=1, keepdims=True) for e in (i, j, k)]
    return np.ascontiguousarray(np.concatenate([p1, i, j, k, *dots], axis=1), dtype=np.float64)


def box_index_ranges(centre: np.ndarray, rotation: np.ndarray, half: np.ndarray, grid) -> np.ndarray:
    """(N, 3, 2) inclusive voxel index range per axis of ``grid`` that holds every voxel a box can
    contain (its axis-aligned hull, padded by one voxel against rounding), clipped to the grid."""
    ext = np.einsum("nij,nj->ni", np.abs(rotation), half)
    lo, vs = np.asarray(grid.range_min), grid.voxel_size
    shape = np.asarray(grid.shape)
    first = np.floor((centre - ext - lo) / vs - 0.5).astype(np.int64) - 1
    last = np.ceil((centre + ext - lo) / vs - 0.5).astype(np.int64) + 1
    first = np.clip(first, 0, shape - 1)
    last = np.clip(last, -1, shape - 1)
    bad = ~np.isfinite(centre).all(axis=1)
    last[bad] = -1  # a non-finite box visits nothing
    return np.ascontiguousarray(np.stack([first, last], axis=2))


def box_voxels(boxes: np.ndarray, grid, centres: tuple | None = None, *,
               boundary: str = "points_in_box") -> list[np.ndarray]:
    """Sorted linear voxel indices (int64, C order of ``grid.shape``) of each ego-frame box
    ``[x, y, z, l, w, h, yaw]`` (yaw about +z of the length axis): the voxels whose centre is
    inside the box, boundary included. Two conventions, which differ only for a centre on a face
    (to about 1e-6 m):

    - ``"points_in_box"`` (build-gt's released test; ``ceiling --repr box`` and the model's
      ``predict --voxels-from boxes``): float32 voxel centres (:func:`voxel_centres`, or
      ``centres``), inside when ``0 <= e.(p - p1) <= e.e`` for the three edges e of the box
      from a corner p1, in float64, as the devkit's points_in_box;
    - ``"centred"`` (the degraded-gt baseline and the synthetic dataset's checks): float64
      centres ``lo + (i + 0.5) * voxel_size``, inside when ``|u| <= l/2``, ``|v| <= w/2`` and
      ``|dz| <= h/2`` in the box frame (:func:`box_voxel_mask`).
    """
    if boundary not in BOUNDARIES:
        raise UserError(f"unknown box boundary convention {boundary!r}; choose one of {list(BOUNDARIES)}")
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if boundary == "centred":
        return [_window_indices(*box_voxel_mask(b, grid), grid.shape) for b in boxes]
    centres = centres or voxel_centres(grid)
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    rot = np.zeros((len(boxes), 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
    half = boxes[:, 3:6] / 2.0
    geo = points_in_box_edges(boxes[:, :3], rot, half)
    ranges = box_index_ranges(boxes[:, :3], rot, half, grid)
    return [_points_in_box(geo[b], ranges[b], centres, grid.shape) for b in range(len(boxes))]


def _window_indices(window, inside: np.ndarray, shape) -> np.ndarray:
    ii = np.argwhere(inside) + np.array([w.start for w in window])
    return np.sort((ii[:, 0] * shape[1] + ii[:, 1]) * shape[2] + ii[:, 2])


def _points_in_box(geo: np.ndarray, ranges: np.ndarray, centres, shape) -> np.ndarray:
    ax = [np.arange(ranges[a, 0], ranges[a, 1] + 1) for a in range(3)]
    if any(len(a) == 0 for a in ax):
        return np.zeros(0, dtype=np.int64)
    ix, iy, iz = np.meshgrid(*ax, indexing="ij")
    p = [centres[0][ix].astype(np.float64), centres[1][iy].astype(np.float64),
         centres[2][iz].astype(np.float64)]
    v = [p[a] - geo[a] for a in range(3)]
    inside = np.ones(ix.shape, dtype=bool)
    for e in range(3):  # edges i, j, k: columns 3..11, squared lengths 12..14
        d = geo[3 + 3 * e] * v[0] + geo[4 + 3 * e] * v[1] + geo[5 + 3 * e] * v[2]
        inside &= (d >= 0.0) & (d <= geo[12 + e])
    return np.ravel_multi_index((ix[inside], iy[inside], iz[inside]), shape).astype(np.int64)
