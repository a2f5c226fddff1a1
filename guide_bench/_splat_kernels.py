"""Numba kernels behind :mod:`guide_bench.splat` (private: no validation here).

All arrays are C-contiguous float64/int64. A Gaussian is one row of ``gauss``:
``[mx, my, mz, Pxx, Pyy, Pzz, Pxy, Pyz, Pxz, Sxx, Syy, Szz, Sxy, Syz, Sxz]`` with P the
precision matrix (inverse covariance) and S the covariance. Instance i owns rows
``g_off[i]:g_off[i+1]``. Grids are C-order ``[x, y, z]``: linear index ``(x*ny + y)*nz + z``.

Every instance accumulates ``prod (1 - p_k)`` in its own slice of a scratch buffer that
covers only the instance's region (an axis-aligned voxel box), never the whole grid.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# Columns of a Gaussian parameter row.
MX, MY, MZ, PXX, PYY, PZZ, PXY, PYZ, PXZ, SXX, SYY, SZZ, SXY, SYZ, SXZ = range(15)
N_PARAMS = 15
# Matrix entries (a, b) of the six stored elements xx, yy, zz, xy, yz, xz.
_PAIR_A = (0, 1, 2, 0, 1, 0)
_PAIR_B = (0, 1, 2, 1, 2, 2)


@njit(inline="always", fastmath=True)
def _exp_neg(x):
    """exp(x) for -40 < x <= 0 as (Taylor_7(exp(x/64)))^64, branch-free so loops vectorize.

    Relative error < 1e-12 for x >= -12 (< 1e-6 at x = -40); numba has no vector exp here.
    """
    y = x * (1.0 / 64.0)
    p = 1.0 + y * (1.0 + y * (0.5 + y * (1.0 / 6.0 + y * (1.0 / 24.0 + y * (
        1.0 / 120.0 + y * (1.0 / 720.0 + y * (1.0 / 5040.0)))))))
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    return p * p


@njit(cache=True)
def _gaussian_params(means, scales, quats, conjugate):
    """Per Gaussian: mean, precision and covariance (float64). ``conjugate`` selects the
    released kernel's Sigma = R^T S^2 R instead of the paper's Sigma = R S^2 R^T."""
    m = means.shape[0]
    out = np.empty((m, N_PARAMS))
    for g in range(m):
        w, x, y, z = quats[g, 0], quats[g, 1], quats[g, 2], quats[g, 3]
        n = math.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w / n, x / n, y / n, z / n
        if conjugate:
            w = -w  # q* (w, -x, -y, -z) ~ (-w, x, y, z): R(q*) = R(q)^T
        r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        out[g, MX] = means[g, 0]
        out[g, MY] = means[g, 1]
        out[g, MZ] = means[g, 2]
        s0, s1, s2 = scales[g, 0] ** 2, scales[g, 1] ** 2, scales[g, 2] ** 2
        # Sigma = R diag(s^2) R^T and P = R diag(s^-2) R^T: entry (a, b) = sum_k R_ak R_bk d_k.
        for col in range(6):
            a, b = _PAIR_A[col], _PAIR_B[col]
            ra0 = r00 if a == 0 else (r10 if a == 1 else r20)
            ra1 = r01 if a == 0 else (r11 if a == 1 else r21)
            ra2 = r02 if a == 0 else (r12 if a == 1 else r22)
            rb0 = r00 if b == 0 else (r10 if b == 1 else r20)
            rb1 = r01 if b == 0 else (r11 if b == 1 else r21)
            rb2 = r02 if b == 0 else (r12 if b == 1 else r22)
            out[g, PXX + col] = ra0 * rb0 / s0 + ra1 * rb1 / s1 + ra2 * rb2 / s2
            out[g, SXX + col] = ra0 * rb0 * s0 + ra1 * rb1 * s1 + ra2 * rb2 * s2
    return out


@njit(inline="always")
def _index_range(centre, half, lo, vs, n):
    """Voxel indices i in [0, n) whose centre lo + (i + 0.5) vs lies in [centre-half, centre+half]."""
    i0 = math.ceil((centre - half - lo) / vs - 0.5)
    i1 = math.floor((centre + half - lo) / vs - 0.5) + 1
    return max(i0, 0), min(i1, n)


@njit(cache=True)
def _exact_regions(gauss, g_off, qcut, lo, vs, shape):
    """Per instance, the voxel box [x0, x1) x [y0, y1) x [z0, z1) covering the support
    ellipsoids d^T P d <= qcut of all its Gaussians, clipped to the grid (empty: x0 = x1)."""
    n_inst = len(g_off) - 1
    reg = np.zeros((n_inst, 6), dtype=np.int64)
    for i in range(n_inst):
        b = np.array([shape[0], 0, shape[1], 0, shape[2], 0])
        for g in range(g_off[i], g_off[i + 1]):
            for a in range(3):
                half = math.sqrt(qcut[i] * gauss[g, SXX + a])
                i0, i1 = _index_range(gauss[g, MX + a], half, lo[a], vs, shape[a])
                if i0 < i1:
                    b[2 * a] = min(b[2 * a], i0)
                    b[2 * a + 1] = max(b[2 * a + 1], i1)
        if b[0] < b[1] and b[2] < b[3] and b[4] < b[5]:
            reg[i, :] = b
    return reg


@njit(inline="always")
def _quad_roots(a, b, c):
    """Interval of t with a t^2 + 2 b t + c <= 0 (a > 0); lo > hi when empty."""
    disc = b * b - a * c
    if disc < 0.0:
        return 1.0, 0.0
    r = math.sqrt(disc)
    return (-b - r) / a, (-b + r) / a


# A Gaussian whose support is at least this many voxels tall is splatted column by column
# (exact z range per (x, y) column); shorter ones cover the plane's whole (y, z) slab.
_COLUMN_MIN_VOXELS = 12


@njit(fastmath=True, inline="always")
def _mul_slab(b, yc, zc, t0, t1, cxx, bxy, bxz, pyy, pzz, pyz, my, mz, qc):
    """b[t] *= 1 - p(t), t in [t0, t1) of a plane's (y, z) slab with voxel-centre coordinates
    yc, zc; p = exp(-q/2) where q < qc, else 0. Branch-free over local slices (min, mask
    multiply; unsigned indices skip numba's negative-index check) so that LLVM vectorizes it."""
    u0 = np.uint64(t0)
    for t in range(t1 - t0):
        k = u0 + np.uint64(t)
        dy = yc[k] - my
        dz = zc[k] - mz
        q = cxx + bxy * dy + bxz * dz + pyy * dy * dy + pzz * dz * dz + 2.0 * pyz * dy * dz
        qq = min(q, qc)
        b[k] = b[k] * (1.0 - _exp_neg(-0.5 * qq) * (q < qc))


@njit(fastmath=True, inline="always")
def _mul_column(b, t0, t1, qa, qb, qcc, qc):
    """b[t] *= 1 - exp(-q/2) along a column where q(t) = (qa (t - t0) + qb) (t - t0) + qcc."""
    u0 = np.uint64(t0)
    for t in range(t1 - t0):
        q = (qa * t + qb) * t + qcc
        qq = min(q, qc)
        k = u0 + np.uint64(t)
        b[k] = b[k] * (1.0 - _exp_neg(-0.5 * qq) * (q < qc))


# Per-instance table of a Gaussian's support (built by _support_table).
T_X0, T_X1, T_SLOPE, T_VAR, T_ISXX, T_IPZZ, T_COLS = range(7)


@njit(inline="always")
def _support_table(gauss, g0, g1, qc, lo, inv_vs, nx):
    """Per Gaussian of one instance: x index range of the support, and the terms that give
    the y range of its section at a given x without divisions: y | x has mean
    slope * dx and variance var, so dy = slope dx +- sqrt(var (qc - dx^2 / Sxx)). T_COLS
    marks supports tall enough to go column by column."""
    tab = np.empty((g1 - g0, 7))
    sq = math.sqrt(qc)
    for g in range(g0, g1):
        gp = gauss[g]
        k = g - g0
        half = sq * math.sqrt(gp[SXX])
        tab[k, T_X0] = max(math.ceil((gp[MX] - half - lo[0]) * inv_vs - 0.5), 0)
        tab[k, T_X1] = min(math.floor((gp[MX] + half - lo[0]) * inv_vs - 0.5) + 1, nx)
        tab[k, T_SLOPE] = gp[SXY] / gp[SXX]
        tab[k, T_VAR] = gp[SYY] - gp[SXY] * gp[SXY] / gp[SXX]
        tab[k, T_ISXX] = 1.0 / gp[SXX]
        tab[k, T_IPZZ] = 1.0 / gp[PZZ]
        tab[k, T_COLS] = 2.0 * sq * math.sqrt(gp[SZZ]) * inv_vs >= _COLUMN_MIN_VOXELS
    return tab


@njit(fastmath=True, inline="always")
def _accumulate_plane(plane, yc, zc, gauss, g, tab, k, qc, ix, reg, lo, vs, inv_vs):
    """plane (the region's (y, z) slab at x index ix, C order) *= 1 - p of Gaussian
    gauss[g] (support terms tab[k]), at true voxel centres inside its support d^T P d < qc.
    Returns the y rows touched."""
    y0, y1, z0, z1 = reg[2], reg[3], reg[4], reg[5]
    nz = z1 - z0
    mx, my, mz = gauss[g, MX], gauss[g, MY], gauss[g, MZ]
    dx = lo[0] + (ix + 0.5) * vs - mx
    w2 = qc - dx * dx * tab[k, T_ISXX]
    if w2 < 0.0:
        return y0, y0
    w = math.sqrt(tab[k, T_VAR] * w2)
    cy = my + tab[k, T_SLOPE] * dx - lo[1]
    iy0 = max(math.ceil((cy - w) * inv_vs - 0.5), y0)
    iy1 = min(math.floor((cy + w) * inv_vs - 0.5) + 1, y1)
    if iy0 >= iy1:
        return y0, y0
    pyy, pzz, pyz = gauss[g, PYY], gauss[g, PZZ], gauss[g, PYZ]
    cxx = gauss[g, PXX] * dx * dx
    bxy = 2.0 * gauss[g, PXY] * dx
    bxz = 2.0 * gauss[g, PXZ] * dx
    if not tab[k, T_COLS]:
        _mul_slab(plane, yc, zc, (iy0 - y0) * nz, (iy1 - y0) * nz, cxx, bxy, bxz, pyy, pzz, pyz,
                  my, mz, qc)
        return iy0, iy1
    ipzz = tab[k, T_IPZZ]
    for iy in range(iy0, iy1):
        dy = lo[1] + (iy + 0.5) * vs - my
        bz = 0.5 * bxz + pyz * dy
        c0 = cxx + bxy * dy + pyy * dy * dy
        # z range: pzz dz^2 + 2 bz dz + c0 <= qc.
        m = bz * ipzz
        disc = m * m + (qc - c0) * ipzz
        if disc < 0.0:
            continue
        r = math.sqrt(disc)
        cz = mz - m - lo[2]
        iz0 = max(math.ceil((cz - r) * inv_vs - 0.5), z0)
        iz1 = min(math.floor((cz + r) * inv_vs - 0.5) + 1, z1)
        if iz0 >= iz1:
            continue
        dz0 = lo[2] + (iz0 + 0.5) * vs - mz
        t = (iy - y0) * nz - z0
        _mul_column(plane, t + iz0, t + iz1, pzz * vs * vs, 2.0 * (pzz * dz0 + bz) * vs,
                    pzz * dz0 * dz0 + 2.0 * bz * dz0 + c0, qc)
    return iy0, iy1


@njit(fastmath=True)
def _splat_exact_one(gauss, g0, g1, qc, reg, lo, vs, shape, thr, want_probs, out_idx, out_p, o):
    """One instance, swept x plane by x plane with a (y, z) scratch the size of one region
    plane (so it stays in cache); members (p >= thr) are written at out_idx[o:] in C order.
    Returns how many."""
    x0, x1, y0, y1, z0, z1 = reg[0], reg[1], reg[2], reg[3], reg[4], reg[5]
    ny = y1 - y0
    nz = z1 - z0
    inv_vs = 1.0 / vs
    plane = np.empty(ny * nz)
    yc = np.empty(ny * nz)
    zc = np.empty(ny * nz)
    for a in range(ny):
        for b in range(nz):
            yc[a * nz + b] = lo[1] + (y0 + a + 0.5) * vs
            zc[a * nz + b] = lo[2] + (z0 + b + 0.5) * vs
    tab = _support_table(gauss, g0, g1, qc, lo, inv_vs, shape[0])
    keep = 1.0 - thr
    c = 0
    for ix in range(x0, x1):
        plane[:] = 1.0
        r0, r1 = y1, y0
        for g in range(g0, g1):
            if tab[g - g0, T_X0] <= ix < tab[g - g0, T_X1]:
                a, b = _accumulate_plane(plane, yc, zc, gauss, g, tab, g - g0, qc, ix, reg, lo, vs, inv_vs)
                if a < b:
                    r0, r1 = min(r0, a), max(r1, b)
        for iy in range(r0, r1):
            row = (ix * shape[1] + iy) * shape[2]
            k = (iy - y0) * nz
            for iz in range(z0, z1):
                if plane[k] <= keep:
                    out_idx[o + c] = row + iz
                    if want_probs:
                        out_p[o + c] = 1.0 - plane[k]
                    c += 1
                k += 1
    return c


@njit(cache=True, parallel=True)
def _splat_exact_batch(gauss, g_off, qcut, reg, r_off, thr, lo, vs, shape, want_probs,
                       out_idx, out_p, counts):
    """Instances of one batch in parallel; instance i writes at out_idx[r_off[i]:r_off[i+1]]."""
    for i in prange(len(g_off) - 1):
        counts[i] = 0
        if r_off[i + 1] > r_off[i]:
            counts[i] = _splat_exact_one(gauss, g_off[i], g_off[i + 1], qcut[i], reg[i], lo, vs, shape,
                                         thr[i], want_probs, out_idx, out_p, r_off[i])


@njit(cache=True)
def _splat_exact_serial(gauss, g_off, qcut, reg, r_off, thr, lo, vs, shape, want_probs,
                        out_idx, out_p, counts):
    """Same as _splat_exact_batch on one thread."""
    for i in range(len(g_off) - 1):
        counts[i] = 0
        if r_off[i + 1] > r_off[i]:
            counts[i] = _splat_exact_one(gauss, g_off[i], g_off[i + 1], qcut[i], reg[i], lo, vs, shape,
                                         thr[i], want_probs, out_idx, out_p, r_off[i])


@njit(inline="always")
def _emit(buf, reg, shape, thr, want_probs, out_idx, out_p, o):
    """Write the global linear indices of region voxels with p = 1 - buf >= thr (sorted,
    since the region is scanned in C order) at out_idx[o:]; return how many."""
    x0, x1, y0, y1, z0, z1 = reg[0], reg[1], reg[2], reg[3], reg[4], reg[5]
    keep = 1.0 - thr
    c = 0
    k = 0
    for ix in range(x0, x1):
        for iy in range(y0, y1):
            row = (ix * shape[1] + iy) * shape[2]
            for iz in range(z0, z1):
                if buf[k] <= keep:
                    out_idx[o + c] = row + iz
                    if want_probs:
                        out_p[o + c] = 1.0 - buf[k]
                    c += 1
                k += 1
    return c


@njit(cache=True, parallel=True)
def _splat_cuda_batch(gauss, g_off, gvox, radius, dloc, win, reg, ev, fill, r_off, thr, lut, pts,
                      vs, shape, want_probs, out_idx, out_p, counts):
    """The released kernel's rule, per instance (see docs/splat.md):

    - ``reg`` is the box footprint (the scratch region); p is evaluated only in ``ev``
      (footprint AND the instance's crop window, whose first voxel is ``win``), at the crop
      point ``pts[a][u - win_a]`` (about ``(u - vc) * vs``) relative to the box centre,
      Gaussian k at local mean ``dloc[k]``;
    - Gaussian k counts at voxel u when the crop cell ``lut[a][u - win_a0]`` (the cell the
      kernel's float32 index of that point falls in) is within ``radius[k]`` of ``gvox[k]``
      on every axis (the cube support);
    - members: p >= thr, OR-ed with the fill box ``fill`` (empty when x0 = x1).
    """
    for i in prange(len(g_off) - 1):
        n = r_off[i + 1] - r_off[i]
        if n == 0:
            counts[i] = 0
            continue
        rg = reg[i]
        x0, y0, y1, z0, z1 = rg[0], rg[2], rg[3], rg[4], rg[5]
        ny = y1 - y0
        nz = z1 - z0
        e = ev[i]
        buf = np.ones(n)
        for g in range(g_off[i], g_off[i + 1]):
            gp = gauss[g]
            pxx, pyy, pzz, pxy, pyz, pxz = gp[PXX], gp[PYY], gp[PZZ], gp[PXY], gp[PYZ], gp[PXZ]
            r = radius[g]
            for ix in range(e[0], e[1]):
                if abs(lut[0, ix - win[i, 0]] - gvox[g, 0]) > r:
                    continue
                dx = dloc[g, 0] - pts[0, ix - win[i, 0]]
                for iy in range(e[2], e[3]):
                    if abs(lut[1, iy - win[i, 1]] - gvox[g, 1]) > r:
                        continue
                    dy = dloc[g, 1] - pts[1, iy - win[i, 1]]
                    base = ((ix - x0) * ny + (iy - y0)) * nz - z0
                    for iz in range(e[4], e[5]):
                        if abs(lut[2, iz - win[i, 2]] - gvox[g, 2]) > r:
                            continue
                        dz = dloc[g, 2] - pts[2, iz - win[i, 2]]
                        q = (pxx * dx * dx + pyy * dy * dy + pzz * dz * dz
                             + 2.0 * (pxy * dx * dy + pyz * dy * dz + pxz * dx * dz))
                        buf[base + iz] *= 1.0 - math.exp(-0.5 * q)
        fl = fill[i]
        for ix in range(fl[0], fl[1]):
            for iy in range(fl[2], fl[3]):
                base = ((ix - x0) * ny + (iy - y0)) * nz - z0
                for iz in range(fl[4], fl[5]):
                    buf[base + iz] = 0.0  # p = 1: inside the fill box
        counts[i] = _emit(buf, rg, shape, thr[i], want_probs, out_idx, out_p, r_off[i])
