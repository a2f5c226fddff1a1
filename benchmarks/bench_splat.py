"""Speed of the numba splat (guide_bench.splat) against a vectorised numpy implementation
of the same truncated computation, on nuScenes-like frames (docs/splat.md).

    python -m benchmarks splat [--quick]
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from benchmarks.harness import compare
from guide_bench.core.geometry import quat_mul
from guide_bench.core.protocol import load_protocol
from guide_bench.splat import _kernels as _k
from guide_bench.splat import splatting as sp

P = load_protocol()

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


# ---------------------------------------------------------------- numpy reference


def numpy_exact(means, scales, rotations, grid, threshold=0.1, tolerance=None):
    """The same truncated computation as splat_instances(convention="exact"), vectorised
    numpy per instance over all (Gaussian, voxel) pairs of the Gaussians' support boxes:
    q = d^T P d, pairs with q < 2 ln(K / tol) kept, log(1 - p) summed per voxel (bincount)."""
    tol = load_protocol().splat.exact_tolerance if tolerance is None else tolerance
    lo = np.asarray(grid.range_min)
    vs, shape = grid.voxel_size, np.asarray(grid.shape)
    w, x, y, z = np.moveaxis(rotations / np.linalg.norm(rotations, axis=-1, keepdims=True), -1, 0)
    rot = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                    2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                    2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)
    rot = rot.reshape(*rotations.shape[:-1], 3, 3)
    prec = np.einsum("...ak,...k,...bk->...ab", rot, 1.0 / scales**2, rot)
    cov = np.einsum("...ak,...k,...bk->...ab", rot, scales**2, rot)
    out = []
    for i in range(len(means)):
        k = len(means[i])
        qc = 2.0 * math.log(k / tol)
        half = np.sqrt(qc * np.diagonal(cov[i], axis1=-2, axis2=-1))
        i0 = np.clip(np.ceil((means[i] - half - lo) / vs - 0.5).astype(int), 0, shape)
        i1 = np.clip(np.floor((means[i] + half - lo) / vs - 0.5).astype(int) + 1, 0, shape)
        i1 = np.maximum(i1, i0)
        r0, r1 = i0.min(0), i1.max(0)
        ext = r1 - r0
        if (ext <= 0).any():
            out.append(np.zeros(0, dtype=np.int64))
            continue
        n = np.prod(i1 - i0, axis=1)
        g = np.repeat(np.arange(k), n)
        local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        e = (i1 - i0)[g]
        vox = np.stack([local // (e[:, 1] * e[:, 2]), (local // e[:, 2]) % e[:, 1], local % e[:, 2]], 1)
        vox += i0[g]
        d = lo + (vox + 0.5) * vs - means[i][g]
        q = np.einsum("na,nab,nb->n", d, prec[i][g], d)
        keep = q < qc
        flat = np.ravel_multi_index((vox[keep] - r0).T, ext)
        logkeep = np.bincount(flat, np.log1p(-np.exp(-0.5 * q[keep])), minlength=int(np.prod(ext)))
        hit = np.flatnonzero(logkeep <= math.log1p(-threshold))
        out.append(np.ravel_multi_index((np.stack(np.unravel_index(hit, ext), 1) + r0).T, shape))
    return out


def same_sets(fast, ref, max_frac=1e-6):
    diff = sum(len(np.setxor1d(a, b)) for a, b in zip(fast, ref))
    total = max(1, sum(len(a) for a in ref))
    if diff > max_frac * total:
        raise AssertionError(f"voxel sets differ: {diff} of {total}")


def count_pairs(means, scales, rotations, grid, tolerance=None):
    """Voxel-Gaussian pairs inside the supports (the work the exact kernel must do)."""
    tol = load_protocol().splat.exact_tolerance if tolerance is None else tolerance
    ok = np.ones(means.shape[:2], dtype=bool)
    gauss, g_off, counts = sp._compact(means, scales, rotations, ok, conjugate=False)
    qcut = 2.0 * np.log(np.maximum(counts, 1) / tol)
    lo, vs, shape = sp._grid_args(grid)
    return int(_count_pairs(gauss, g_off, qcut, lo, vs, shape))


@njit(cache=True)
def _count_pairs(gauss, g_off, qcut, lo, vs, shape):
    total = 0
    for i in range(len(g_off) - 1):
        for g in range(g_off[i], g_off[i + 1]):
            gp = gauss[g]
            d = np.empty(3)
            half = np.sqrt(qcut[i] * gp[_k.SXX:_k.SXX + 3])
            i0 = np.empty(3, dtype=np.int64)
            i1 = np.empty(3, dtype=np.int64)
            for a in range(3):
                i0[a], i1[a] = _k._index_range(gp[a], half[a], lo[a], vs, shape[a])
            for ix in range(i0[0], i1[0]):
                for iy in range(i0[1], i1[1]):
                    for iz in range(i0[2], i1[2]):
                        d[0] = lo[0] + (ix + 0.5) * vs - gp[0]
                        d[1] = lo[1] + (iy + 0.5) * vs - gp[1]
                        d[2] = lo[2] + (iz + 0.5) * vs - gp[2]
                        q = (gp[_k.PXX] * d[0] ** 2 + gp[_k.PYY] * d[1] ** 2 + gp[_k.PZZ] * d[2] ** 2
                             + 2 * (gp[_k.PXY] * d[0] * d[1] + gp[_k.PYZ] * d[1] * d[2]
                                    + gp[_k.PXZ] * d[0] * d[2]))
                        total += q < qcut[i]
    return total


# ---------------------------------------------------------------- guide-cuda rounding


def guide_cuda_float32_effect(n=200, k=32, seed=1):
    """How many voxels change (i) when p is evaluated in float32 as the CUDA kernel does
    (covariance, inverse, offsets, exp and product in float32) instead of float64, and
    (ii) when the float32 crop-point index table is replaced by the intended index j."""
    from benchmarks.reference.splat import guide_cuda_restated  # noqa: PLC0415 (bench-only import)

    proto = load_protocol()
    grid = proto.grid
    means, scales, rotations, labels, boxes = nuscenes_like_frame(n, k, seed)
    ours = sp.splat_instances(means, scales, rotations, grid, convention="guide-cuda",
                              labels=labels, boxes=boxes, protocol=P)
    f32 = [guide_cuda_restated(means[i], scales[i], rotations[i], labels[i], boxes[i], grid, proto,
                               float32=True) for i in range(n)]
    flips32 = sum(len(np.setxor1d(a, b)) for a, b in zip(ours, f32))
    real_geometry = sp.guide_cuda_geometry

    def identity_lut(g, p):
        nc, half, half_m, pts, lut = real_geometry(g, p)
        return nc, half, half_m, pts, np.tile(np.arange(lut.shape[1]), (3, 1))

    sp.guide_cuda_geometry = identity_lut
    try:
        no_lut = sp.splat_instances(means, scales, rotations, grid, convention="guide-cuda",
                                    labels=labels, boxes=boxes, protocol=P)
    finally:
        sp.guide_cuda_geometry = real_geometry
    flips_lut = sum(len(np.setxor1d(a, b)) for a, b in zip(ours, no_lut))
    total = sum(len(a) for a in ours)
    return total, flips32, flips_lut, sum(len(np.setxor1d(a, b)) > 0 for a, b in zip(ours, no_lut))


# ---------------------------------------------------------------- run


def _with_rate(c, pairs):
    c.title += f"  [{pairs / 1e6:.1f} M voxel-Gaussian pairs, {pairs / c.fast.median_s / 1e9:.2f} G pairs/s]"
    return c


def run(quick: bool = False):
    grid04 = load_protocol().grid
    grid01 = grid04.scaled(0.1)
    n_big = 90 if quick else 900
    out = []
    m, s, r, labels, boxes = nuscenes_like_frame(n_big, 48)
    sp.splat_instances(m[:2], s[:2], r[:2], grid04, protocol=P)  # JIT warm-up outside the timings
    sp.splat_instances(m[:2], s[:2], r[:2], grid04, parallel=False, protocol=P)
    pairs = count_pairs(m, s, r, grid04)
    fast = lambda: sp.splat_instances(m, s, r, grid04, protocol=P)  # noqa: E731
    out.append(_with_rate(compare(f"exact 0.4 m, {n_big} x 48: numba (2 threads) vs vectorised numpy",
                                  fast, lambda: numpy_exact(m, s, r, grid04), same_sets,
                                  repeat=21, reference_repeat=1), pairs))
    out.append(_with_rate(compare(f"exact 0.4 m, {n_big} x 48: numba 2 threads vs 1 thread", fast,
                                  lambda: sp.splat_instances(m, s, r, grid04, parallel=False, protocol=P),
                                  same_sets,
                                  repeat=21), pairs))
    ok = np.ones(m.shape[:2], dtype=bool)
    out.append(compare(f"precision matrices for {n_big} x 48 (precompute) vs the whole exact splat",
                       lambda: sp._compact(m, s, r, ok, conjugate=False), fast, repeat=7))
    m6, s6, r6, _, _ = nuscenes_like_frame(60, 32, seed=2)
    pairs6 = count_pairs(m6, s6, r6, grid04)
    out.append(_with_rate(compare("exact 0.4 m, realistic frame 60 x 32: numba vs vectorised numpy",
                                  lambda: sp.splat_instances(m6, s6, r6, grid04, protocol=P),
                                  lambda: numpy_exact(m6, s6, r6, grid04), same_sets, repeat=41,
                                  reference_repeat=2), pairs6))
    out.append(_with_rate(compare("exact 0.4 m, realistic frame 60 x 32: numba 2 threads vs 1 thread",
                                  lambda: sp.splat_instances(m6, s6, r6, grid04, protocol=P),
                                  lambda: sp.splat_instances(m6, s6, r6, grid04, parallel=False, protocol=P),
                                  same_sets,
                                  repeat=41), pairs6))
    out.append(compare(f"guide-cuda 0.4 m, {n_big} x 48 (no reference: the rules are checked in tests)",
                       lambda: sp.splat_instances(m, s, r, grid04, convention="guide-cuda", labels=labels,
                                                  boxes=boxes, protocol=P), repeat=5))
    m1, s1, r1 = (m[: n_big // 10], s[: n_big // 10], r[: n_big // 10]) if quick else (m, s, r)
    sp.splat_instances(m1[:2], s1[:2], r1[:2], grid01, protocol=P)
    pairs1 = count_pairs(m1, s1, r1, grid01)
    out.append(_with_rate(compare(f"exact 0.1 m (800 x 800 x 64, sparse), {len(m1)} x 48: 2 threads vs 1",
                                  lambda: sp.splat_instances(m1, s1, r1, grid01, protocol=P),
                                  lambda: sp.splat_instances(m1, s1, r1, grid01, parallel=False, protocol=P),
                                  repeat=3), pairs1))
    total, f32, lut, inst = guide_cuda_float32_effect(n=40 if quick else 200)
    print(f"== guide-cuda rounding, {40 if quick else 200} instances x 32 at 0.4 m: {total} voxels; "
          f"float32 evaluation of p changes {f32}; ignoring the float32 point-index table changes "
          f"{lut} (in {inst} instances)", flush=True)
    return out
