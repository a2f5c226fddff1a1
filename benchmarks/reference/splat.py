"""Slow, obviously-correct references for the splat tests (float64 numpy, dense arrays).

- :func:`exact_dense`: every Gaussian at every voxel centre of a grid, no truncation.
- :func:`guide_cuda_restated`: a plain restatement of the released GUIDE decoder + CUDA
  kernel rules for one instance (crop grid of points, float32 point and mean indices, cube
  support from ``getRect``, threshold, placement at the box-centre voxel, ``bbox_to_voxels``
  AND, large-vehicle OR), written from the rules, not from guide_bench.splat.
Rotation matrices come from scipy (quaternion order x, y, z, w there), independently of the
kernels' own quaternion code.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


def rotation_matrix(q_wxyz):
    w, x, y, z = q_wxyz
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def voxel_centres(grid):
    axes = [grid.range_min[a] + (np.arange(grid.shape[a]) + 0.5) * grid.voxel_size for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def exact_dense(means, scales, rotations, grid, points=None):
    """p = 1 - prod(1 - p_k) of one instance at every voxel centre (flat C order)."""
    pts = voxel_centres(grid) if points is None else points
    keep = np.ones(len(pts))
    for m, s, q in zip(means, scales, rotations):
        if np.isnan(m).all():
            continue
        r = rotation_matrix(q)
        prec = np.linalg.inv(r @ np.diag(np.square(s)) @ r.T)
        d = pts - m
        keep *= 1.0 - np.exp(-0.5 * np.einsum("ni,ij,nj->n", d, prec, d))
    return 1.0 - keep


def _bbox_to_voxels(box, grid):
    """The released bbox_to_voxels on float32 box values (dense bool grid)."""
    f32 = np.float32
    x, y, z, length, width, height, yaw = (f32(v) for v in box)
    c, s = np.cos(yaw), np.sin(yaw)
    corners = [(-length / 2, -width / 2), (length / 2, -width / 2), (length / 2, width / 2),
               (-length / 2, width / 2)]
    gx = [a * c + b * s + x for a, b in corners]  # (corner row) @ [[c, -s], [s, c]]
    gy = [-a * s + b * c + y for a, b in corners]
    lo, vs = grid.range_min, grid.voxel_size
    rng = []
    for a, (mn, mx) in enumerate([(min(gx), max(gx)), (min(gy), max(gy)), (z - height / 2, z + height / 2)]):
        i0 = int(math.floor((float(mn) - lo[a]) / vs))
        i1 = int(math.ceil((float(mx) - lo[a]) / vs))
        rng.append(range(max(0, i0), min(grid.shape[a], i1)))
    out = np.zeros(grid.shape, dtype=bool)
    for i in rng[0]:
        for j in rng[1]:
            for k in rng[2]:
                out[i, j, k] = True
    return out


def guide_cuda_restated(means, scales, rotations, label, box, grid, protocol, threshold=None,
                        float32=False):
    """Sorted linear voxel indices of one instance under the released rules. ``float32``
    evaluates p as the CUDA kernel does (covariance, inverse, offsets, exp, product in
    float32) instead of float64 (used to measure that rounding in benchmarks/)."""
    f32 = np.float32
    sp = protocol.splat
    vs = grid.voxel_size
    inv = f32(1) / f32(vs)
    n = [int(round(c * sp.guide_cuda_support_voxel / vs)) for c in sp.guide_cuda_crop_voxels]
    half_m = [c * vs / 2.0 for c in n]
    cls = protocol.detection_classes[label]
    thr = sp.guide_cuda_class_thresholds[cls] if threshold is None else threshold
    centre = np.asarray(box[:3], dtype=np.float64)
    # Crop points (float32) and the voxel the kernel files each one under.
    axes = [np.arange(n[a], dtype=f32) * f32(vs) - f32(half_m[a]) for a in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    pint = ((pts - np.array([-h for h in half_m], dtype=f32)) * inv).astype(np.int32)
    ft = np.float32 if float32 else np.float64
    keep = np.ones(len(pts), dtype=ft)
    for m, s, q in zip(means, scales, rotations):
        if np.isnan(m).all():
            continue
        clamp = np.array([h - sp.guide_cuda_mean_clamp_margin for h in half_m], dtype=f32)
        local = np.clip((m - centre).astype(f32), -clamp, clamp)
        mint = ((local - np.array([-h for h in half_m], dtype=f32)) * inv).astype(np.int32)
        radius = max(1, int(math.ceil(f32(s.max()) * inv)))
        lo_r = np.maximum(mint - radius, 0)
        hi_r = np.minimum(mint + radius + 1, n)
        inside = np.all((pint >= lo_r) & (pint < hi_r), axis=1)  # getRect cube, per point's voxel
        r = rotation_matrix(q).astype(ft)
        ms = np.diag(s).astype(ft) @ r
        prec = np.linalg.inv(ms.T @ ms)  # Sigma = (S R)^T (S R) = R^T S^2 R
        d = local.astype(ft) - pts[inside].astype(ft)
        keep[inside] *= ft(1.0) - np.exp(ft(-0.5) * np.einsum("ni,ij,nj->n", d, prec, d))
    vx = ((ft(1.0) - keep) >= ft(f32(thr))).reshape(n)
    # Place the crop at the box centre's cell of the decoder's padded range (clamped), in a
    # grid padded by the crop, then cut the protocol grid out of it.
    pc_min = np.asarray(sp.guide_cuda_decoder_range[:3])
    pad_shape = [int(round((sp.guide_cuda_decoder_range[3 + a] - pc_min[a]) / vs)) for a in range(3)]
    occ_pad = [int((grid.range_min[a] - pc_min[a]) / vs) for a in range(3)]
    idx = ((centre.astype(f32) - pc_min.astype(f32)) * inv).astype(np.int64)
    idx = np.clip(idx, 0, np.asarray(pad_shape) - 1)
    half = [c // 2 for c in n]
    padded = np.zeros([pad_shape[a] + n[a] for a in range(3)], dtype=bool)
    padded[idx[0]:idx[0] + n[0], idx[1]:idx[1] + n[1], idx[2]:idx[2] + n[2]] = vx
    s0 = [occ_pad[a] + half[a] for a in range(3)]
    occ = padded[s0[0]:s0[0] + grid.shape[0], s0[1]:s0[1] + grid.shape[1], s0[2]:s0[2] + grid.shape[2]]
    occ = occ & _bbox_to_voxels(box, grid)
    if cls in sp.guide_cuda_fill_classes:
        scaled = np.array(box, dtype=np.float64).astype(f32)
        scaled[3:6] = scaled[3:6] * f32(sp.guide_cuda_fill_scale)
        occ = occ | _bbox_to_voxels(scaled, grid)
    return np.flatnonzero(occ)
