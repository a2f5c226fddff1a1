"""Numba kernels behind :mod:`guide_bench.splat` (no validation here: call them through the
validated API of :mod:`guide_bench.splat.splatting`; the few without an underscore are the
ones tests compare against their references by name).

All arrays are C-contiguous float64/int64. A Gaussian is one row of ``gauss``:
``[mx, my, mz, Pxx, Pyy, Pzz, Pxy, Pyz, Pxz, Sxx, Syy, Szz, Sxy, Syz, Sxz]`` with P the
precision matrix (inverse covariance) and S the covariance. Instance i owns rows
``g_off[i]:g_off[i+1]``. Grids are C-order ``[x, y, z]``: linear index ``(x*ny + y)*nz + z``.

An instance's work is confined to its region (the axis-aligned voxel box of its Gaussians'
supports). ``exact`` sweeps the region x plane by x plane, accumulating ``prod (1 - p_k)`` in
a scratch of one (y, z) plane; ``guide-cuda`` uses a scratch of the box footprint. Members
are written, in C order (so sorted), into the caller's output slice of the instance (whose
capacity is the region size). Nothing is ever the size of the grid.
"""

from __future__ import annotations

import math

import llvmlite.ir
import numpy as np
from numba import njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic

# Columns of a Gaussian parameter row.
MX, MY, MZ, PXX, PYY, PZZ, PXY, PYZ, PXZ, SXX, SYY, SZZ, SXY, SYZ, SXZ = range(15)
N_PARAMS = 15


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
def _scan_gaussians(means, scales, quats, ok, derive_ok):
    """One pass over (N, K) Gaussians: with derive_ok, ok = not all 10 numbers NaN (padding);
    returns, as flat indices i * K + k (-1: none), the first Gaussian of ok that is partly
    NaN (derive_ok only), has a non-finite number, a scale <= 0, a quaternion of norm < 1e-12."""
    first = np.full(4, -1, dtype=np.int64)
    n, kk = means.shape[0], means.shape[1]
    for i in range(n):
        for k in range(kk):
            n_nan = 0
            finite = True
            for a in range(3):
                for v in (means[i, k, a], scales[i, k, a]):
                    n_nan += math.isnan(v)
                    finite = finite and math.isfinite(v)
            qn = 0.0
            for a in range(4):
                v = quats[i, k, a]
                n_nan += math.isnan(v)
                finite = finite and math.isfinite(v)
                qn += v * v
            if derive_ok:
                ok[i, k] = n_nan < 10
                if 0 < n_nan < 10 and first[0] < 0:
                    first[0] = i * kk + k
            if not ok[i, k]:
                continue
            if not finite:
                if first[1] < 0:
                    first[1] = i * kk + k
                continue
            if first[2] < 0 and not (scales[i, k, 0] > 0 and scales[i, k, 1] > 0 and scales[i, k, 2] > 0):
                first[2] = i * kk + k
            if first[3] < 0 and math.sqrt(qn) < 1e-12:
                first[3] = i * kk + k
    return first


@njit(cache=True, parallel=True)
def _gaussian_params_masked(means, scales, quats, ok, g_off, conjugate):
    """Per Gaussian with ok[i, k] of (N, K) arrays, in C order (instance i owns rows
    g_off[i]:g_off[i+1]): mean, precision and covariance (float64), straight from the inputs,
    instances in parallel. ``conjugate`` selects the released kernel's Sigma = R^T S^2 R
    instead of the paper's Sigma = R S^2 R^T."""
    n, kk = ok.shape
    out = np.empty((g_off[n], N_PARAMS))
    for i in prange(n):
        g = g_off[i]
        for k in range(kk):
            if ok[i, k]:
                _params_row(out, g, means[i, k, 0], means[i, k, 1], means[i, k, 2], scales[i, k, 0],
                            scales[i, k, 1], scales[i, k, 2], quats[i, k, 0], quats[i, k, 1],
                            quats[i, k, 2], quats[i, k, 3], conjugate)
                g += 1
    return out


@njit(inline="always")
def _params_row(out, g, m0, m1, m2, sc0, sc1, sc2, w, x, y, z, conjugate):
    """Row g of the parameter table from one Gaussian's mean, scales and quaternion w, x, y, z."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    if conjugate:
        w = -w  # q* (w, -x, -y, -z) ~ (-w, x, y, z): R(q*) = R(q)^T
    r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    out[g, MX] = m0
    out[g, MY] = m1
    out[g, MZ] = m2
    r0, r1, r2 = (r00, r01, r02), (r10, r11, r12), (r20, r21, r22)
    s = (sc0 * sc0, sc1 * sc1, sc2 * sc2)
    inv = (1.0 / s[0], 1.0 / s[1], 1.0 / s[2])
    # Sigma = R diag(s^2) R^T and P = R diag(s^-2) R^T.
    out[g, SXX], out[g, SYY], out[g, SZZ], out[g, SXY], out[g, SYZ], out[g, SXZ] = _r_diag_rt(r0, r1, r2, s)
    out[g, PXX], out[g, PYY], out[g, PZZ], out[g, PXY], out[g, PYZ], out[g, PXZ] = _r_diag_rt(r0, r1, r2, inv)


@njit(inline="always")
def _r_diag_rt(r0, r1, r2, d):
    """Entries xx, yy, zz, xy, yz, xz of R diag(d) R^T, R with rows r0, r1, r2: entry (a, b)
    is sum_k R_ak R_bk d_k."""
    return (_wdot(r0, r0, d), _wdot(r1, r1, d), _wdot(r2, r2, d), _wdot(r0, r1, d), _wdot(r1, r2, d),
            _wdot(r0, r2, d))


@njit(inline="always")
def _wdot(a, b, d):
    return a[0] * b[0] * d[0] + a[1] * b[1] * d[1] + a[2] * b[2] * d[2]


@njit(inline="always")
def index_range(centre, half, lo, vs, n):
    """Voxel indices i in [0, n) whose centre lo + (i + 0.5) vs lies in [centre-half, centre+half]."""
    i0 = math.ceil((centre - half - lo) / vs - 0.5)
    i1 = math.floor((centre + half - lo) / vs - 0.5) + 1
    return max(i0, 0), min(i1, n)


@njit(cache=True, parallel=True)
def _exact_regions(gauss, g_off, qcut, lo, vs, shape):
    """Per instance, the voxel box [x0, x1) x [y0, y1) x [z0, z1) covering the support
    ellipsoids d^T P d <= qcut of all its Gaussians, clipped to the grid (empty: x0 = x1);
    instances in parallel."""
    reg = np.zeros((len(g_off) - 1, 6), dtype=np.int64)
    for i in prange(len(g_off) - 1):
        _region_of(gauss, g_off[i], g_off[i + 1], qcut[i], lo, vs, shape, reg, i)
    return reg


@njit(inline="always")
def _region_of(gauss, g0, g1, qc, lo, vs, shape, reg, i):
    """reg[i] = the region of the Gaussians g0:g1 (left zero when empty)."""
    b0, b1, b2, b3, b4, b5 = shape[0], 0, shape[1], 0, shape[2], 0
    for g in range(g0, g1):
        i0, i1 = index_range(gauss[g, MX], math.sqrt(qc * gauss[g, SXX]), lo[0], vs, shape[0])
        j0, j1 = index_range(gauss[g, MY], math.sqrt(qc * gauss[g, SYY]), lo[1], vs, shape[1])
        k0, k1 = index_range(gauss[g, MZ], math.sqrt(qc * gauss[g, SZZ]), lo[2], vs, shape[2])
        if i0 < i1:
            b0, b1 = min(b0, i0), max(b1, i1)
        if j0 < j1:
            b2, b3 = min(b2, j0), max(b3, j1)
        if k0 < k1:
            b4, b5 = min(b4, k0), max(b5, k1)
    if b0 < b1 and b2 < b3 and b4 < b5:
        reg[i, 0], reg[i, 1], reg[i, 2], reg[i, 3], reg[i, 4], reg[i, 5] = b0, b1, b2, b3, b4, b5


# q (Mahalanobis^2) above which the recurrence is not used for a slab: exp(-q/2) and the
# ratios of neighbouring voxels stay within 1e-217..1e217, far from float64 under/overflow.
Q_RECURRENCE_MAX = 1000.0


# Lanes are taken in blocks of W (one AVX2 vector of float64); plane rows are padded so a
# block started at a row's last lane stays inside the scratch.
W = 4


@njit(fastmath=True, inline="always")
def mul_box(plane, off, stride, n, ny, q0, qj, qk, ajj, akk, ajk, ecut, sz, sy, cyz):
    """plane[off + j stride + k] *= 1 - E(j, k) for rows j < ny and lanes k < n of a box where
    E = exp(-q/2) >= ecut, q(j, k) = q0 + qj j + qk k + ajj j^2 + akk k^2 + 2 ajk j k; sz, sy,
    cyz are e^{-akk}, e^{-ajj}, e^{-ajk}. Three exps: the first row follows by recurrence
    along the lanes (E *= Rz, Rz *= sz, Ry *= cyz, Ry = E(j+1, k) / E(j, k)), each block of W
    lanes then row to row in vector registers (_block_rows). Padding lanes (k >= n) get
    E = Ry = 0, so they multiply by 1."""
    e = math.exp(-0.5 * q0)
    rz = math.exp(-0.5 * (qk + akk))
    ry = math.exp(-0.5 * (qj + ajj))
    for b in range(0, n, W):
        e0, y0 = e, ry
        e1, y1 = e0 * rz, y0 * cyz
        rz = rz * sz
        e2, y2 = e1 * rz, y1 * cyz
        rz = rz * sz
        e3, y3 = e2 * rz, y2 * cyz
        rz = rz * sz
        if b + W > n:  # the last block: lanes past the box
            e1, y1 = (e1, y1) if b + 1 < n else (0.0, 0.0)
            e2, y2 = (e2, y2) if b + 2 < n else (0.0, 0.0)
            e3, y3 = (e3, y3) if b + 3 < n else (0.0, 0.0)
        _block_rows(plane, off + b, stride, ny, ecut, sy, (e0, e1, e2, e3), (y0, y1, y2, y3))
        e, ry = e3 * rz, y3 * cyz
        rz = rz * sz


@intrinsic
def _block_rows(typingctx, plane, t, stride, ny, ecut, sy, e, r):
    """W lanes of a box, rows 0..ny-1 at plane[t + j stride :][:W]: plane *= 1 - E where
    E >= ecut; then, except after the last row (past the box E could be denormal, which is
    slow), E *= R and R *= sy. E and R stay in one vector register each. (Written in LLVM IR
    because numba's loop vectorizer keeps them in memory, and its SLP vectorizer, which
    would do this, is off by default for miscompiling other code: numba PR 8852.)"""
    if not (isinstance(plane, types.Array) and plane.dtype == types.float64 and plane.ndim == 1
            and all(isinstance(x, types.Integer) for x in (t, stride, ny))
            and e == types.UniTuple(types.float64, W) and r == types.UniTuple(types.float64, W)):
        return None
    sig = types.void(plane, t, stride, ny, ecut, sy, e, r)

    def codegen(context, builder, signature, args):
        ir = llvmlite.ir
        vec = ir.VectorType(ir.DoubleType(), W)
        i64 = ir.IntType(64)

        def arg(i, ty):
            return context.cast(builder, args[i], signature.args[i], ty)

        def vector(values):
            v = ir.Constant(vec, ir.Undefined)
            for k, x in enumerate(values):
                v = builder.insert_element(v, x, i64(k))
            return v

        data = context.make_array(signature.args[0])(context, builder, args[0]).data
        t0, st, rows = arg(1, types.int64), arg(2, types.int64), arg(3, types.int64)
        ecut_v = vector([arg(4, types.float64)] * W)
        sy_v = vector([arg(5, types.float64)] * W)
        neg_zero = ir.Constant(vec, [-0.0] * W)
        fma = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vec, [vec] * 3),
                                             f"llvm.fma.v{W}f64")
        e0 = vector([builder.extract_value(args[6], k) for k in range(W)])
        r0 = vector([builder.extract_value(args[7], k) for k in range(W)])
        entry = builder.block
        body = builder.append_basic_block("rows.body")
        step = builder.append_basic_block("rows.step")
        done = builder.append_basic_block("rows.done")
        builder.cbranch(builder.icmp_signed(">", rows, i64(0)), body, done)
        builder.position_at_end(body)
        j, ev, rv = builder.phi(i64), builder.phi(vec), builder.phi(vec)
        for phi, init in ((j, i64(0)), (ev, e0), (rv, r0)):
            phi.add_incoming(init, entry)
        ptr = builder.bitcast(builder.gep(data, [builder.add(t0, builder.mul(j, st))]), vec.as_pointer())
        p = builder.load(ptr, align=8)
        inside = builder.fcmp_ordered(">=", ev, ecut_v)
        p_new = builder.call(fma, [builder.fsub(neg_zero, ev), p, p])  # p - E p, one rounding
        builder.store(builder.select(inside, p_new, p), ptr, align=8)
        j1 = builder.add(j, i64(1))
        builder.cbranch(builder.icmp_signed("<", j1, rows), step, done)
        builder.position_at_end(step)
        j.add_incoming(j1, step)
        ev.add_incoming(builder.fmul(ev, rv), step)
        rv.add_incoming(builder.fmul(rv, sy_v), step)
        builder.branch(body)
        builder.position_at_end(done)
        return context.get_dummy_value()

    return sig, codegen


@njit(fastmath=True)
def _mul_row_direct(plane, o, n, q0, qk, akk, qc):
    """plane[o + k] *= 1 - exp(-q_k / 2) where q_k = q0 + qk k + akk k^2 <= qc (direct exp)."""
    u0 = np.uint64(o)
    for k in range(n):
        q = q0 + (qk + akk * k) * k
        qq = min(q, qc)
        t = u0 + np.uint64(k)
        plane[t] = plane[t] * (1.0 - _exp_neg(-0.5 * qq) * (q <= qc))


# Per-instance table of a Gaussian's support (built by _support_table).
T_X0, T_X1, T_SLOPE, T_VAR, T_ZSLOPE, T_ZVAR, T_ISXX, T_SY, T_SZ, T_CYZ = range(10)


@njit
def _support_table(gauss, g0, g1, qc, lo, vs, inv_vs, nx, tab):
    """Per Gaussian of one instance (into tab): x index range of the support, and the terms
    that give the (y, z) box of its section at a given x without divisions: (y, z) | x has
    mean (slope, zslope) * dx and variances var, zvar, so dy = slope dx +- sqrt(var (qc -
    dx^2 / Sxx)); and the constant ratios of the slab recurrence, e^{-Pyy vs^2},
    e^{-Pzz vs^2}, e^{-Pyz vs^2}."""
    sq = math.sqrt(qc)
    h2 = vs * vs
    for g in range(g0, g1):
        gp = gauss[g]
        k = g - g0
        half = sq * math.sqrt(gp[SXX])
        tab[k, T_X0] = max(math.ceil((gp[MX] - half - lo[0]) * inv_vs - 0.5), 0)
        tab[k, T_X1] = min(math.floor((gp[MX] + half - lo[0]) * inv_vs - 0.5) + 1, nx)
        tab[k, T_SLOPE] = gp[SXY] / gp[SXX]
        tab[k, T_VAR] = gp[SYY] - gp[SXY] * gp[SXY] / gp[SXX]
        tab[k, T_ZSLOPE] = gp[SXZ] / gp[SXX]
        tab[k, T_ZVAR] = gp[SZZ] - gp[SXZ] * gp[SXZ] / gp[SXX]
        tab[k, T_ISXX] = 1.0 / gp[SXX]
        tab[k, T_SY] = math.exp(-gp[PYY] * h2)
        tab[k, T_SZ] = math.exp(-gp[PZZ] * h2)
        tab[k, T_CYZ] = math.exp(-gp[PYZ] * h2)


@njit(inline="always")
def _section_range(c, w, lo_a, inv_vs, i_min, i_max):
    """Voxel indices in [i_min, i_max) whose centres lie in [c - w, c + w] (c relative to lo)."""
    return (max(math.ceil((c - w - lo_a) * inv_vs - 0.5), i_min),
            min(math.floor((c + w - lo_a) * inv_vs - 0.5) + 1, i_max))


@njit
def _plane_boxes(gauss, g0, g1, qc, tab, lo, vs, inv_vs, reg):
    """The (y, z) box of each Gaussian's support section at each x plane of the region that it
    crosses, as rows [k, iy0, iy1, iz0, iz1] of ``box`` (empty: iy0 >= iy1 or iz0 >= iz1),
    plane ix owning rows start[ix - x0]:start[ix - x0 + 1] in Gaussian order (so products are
    taken in the order of the Gaussians). Computed up front in one loop of independent
    iterations: their square roots overlap, and the plane sweep needs no test per (plane,
    Gaussian) pair (0.4 m: 32 -> 28 ms a frame on one thread)."""
    x0, x1, y0, y1, z0, z1 = reg[0], reg[1], reg[2], reg[3], reg[4], reg[5]
    nxp = x1 - x0
    start = np.zeros(nxp + 1, dtype=np.int64)
    for k in range(g1 - g0):
        for ix in range(max(int(tab[k, T_X0]), x0), min(int(tab[k, T_X1]), x1)):
            start[ix - x0 + 1] += 1
    for p in range(nxp):
        start[p + 1] += start[p]
    fill = start[:nxp].copy()
    box = np.empty((start[nxp], 5), dtype=np.int64)
    for k in range(g1 - g0):
        g = g0 + k
        for ix in range(max(int(tab[k, T_X0]), x0), min(int(tab[k, T_X1]), x1)):
            dx = lo[0] + (ix + 0.5) * vs - gauss[g, MX]
            w2 = qc - dx * dx * tab[k, T_ISXX]
            wy, wz = math.sqrt(max(tab[k, T_VAR] * w2, 0.0)), math.sqrt(max(tab[k, T_ZVAR] * w2, 0.0))
            iy0, iy1 = _section_range(gauss[g, MY] + tab[k, T_SLOPE] * dx, wy, lo[1], inv_vs, y0, y1)
            iz0, iz1 = _section_range(gauss[g, MZ] + tab[k, T_ZSLOPE] * dx, wz, lo[2], inv_vs, z0, z1)
            if w2 < 0.0:  # the plane misses the support
                iy1 = iy0
            s = fill[ix - x0]
            fill[ix - x0] = s + 1
            box[s, 0], box[s, 1], box[s, 2], box[s, 3], box[s, 4] = k, iy0, iy1, iz0, iz1
    return start, box


@njit(fastmath=True)
def _splat_exact_one(gauss, g0, g1, qc, reg, lo, vs, shape, thr, want_probs, out_idx, out_p, o):
    """One instance, swept x plane by x plane with a (y, z) scratch the size of one region
    plane (so it stays in cache): plane *= 1 - p_g for each Gaussian g at the voxel centres
    inside its support d^T P d <= qc, over the (y, z) box of the support's section at this x
    (_plane_boxes). q is a quadratic in the box's (row j, lane k) indices, so p = exp(-q/2) follows from row
    to row by two multiplications per voxel (E *= Ry, Ry *= e^{-Pyy vs^2}), the box's first
    row by recurrence along z (mul_box); direct exp when q in the box is too large for the
    recurrence. Members (p >= thr) are written at out_idx[o:] in C order; returns how many.

    (The per-plane work is written out here, not in a helper: numba increfs and decrefs
    every array argument of a call, atomically, which cost more than the arithmetic.)"""
    x0, x1, y0, y1, z0, z1 = reg[0], reg[1], reg[2], reg[3], reg[4], reg[5]
    ny_r = y1 - y0
    nz = z1 - z0 + W - 1  # plane row stride: room for a lane block started at the row's end
    inv_vs = 1.0 / vs
    h2 = vs * vs
    plane = np.ones(ny_r * nz)
    ecut = math.exp(-0.5 * qc)
    tab = np.empty((g1 - g0, 10))
    _support_table(gauss, g0, g1, qc, lo, vs, inv_vs, shape[0], tab)
    start, box = _plane_boxes(gauss, g0, g1, qc, tab, lo, vs, inv_vs, reg)
    c = 0
    for ix in range(x0, x1):
        r0, r1 = y1, y0
        c0, c1 = z1, z0
        for s in range(start[ix - x0], start[ix - x0 + 1]):
            k, iy0, iy1, iz0, iz1 = box[s, 0], box[s, 1], box[s, 2], box[s, 3], box[s, 4]
            if iy0 >= iy1 or iz0 >= iz1:
                continue
            g = g0 + k
            mx, my, mz = gauss[g, MX], gauss[g, MY], gauss[g, MZ]
            dx = lo[0] + (ix + 0.5) * vs - mx
            r0, r1 = min(r0, iy0), max(r1, iy1)
            c0, c1 = min(c0, iz0), max(c1, iz1)
            pxx, pyy, pzz = gauss[g, PXX], gauss[g, PYY], gauss[g, PZZ]
            pxy, pyz, pxz = gauss[g, PXY], gauss[g, PYZ], gauss[g, PXZ]
            dy = lo[1] + (iy0 + 0.5) * vs - my
            dz = lo[2] + (iz0 + 0.5) * vs - mz
            ajj, akk, ajk = pyy * h2, pzz * h2, pyz * h2
            by = pxy * dx + pyy * dy + pyz * dz  # half the gradient of q along y at the box corner
            bz = pxz * dx + pyz * dy + pzz * dz
            q0 = (pxx * dx * dx + pyy * dy * dy + pzz * dz * dz
                  + 2.0 * (pxy * dx * dy + pyz * dy * dz + pxz * dx * dz))
            # q(j, k) = q0 + qj j + qk k + ajj j^2 + akk k^2 + 2 ajk j k over the box.
            qj, qk = 2.0 * vs * by, 2.0 * vs * bz
            ny, n = iy1 - iy0, iz1 - iz0
            off = (iy0 - y0) * nz + (iz0 - z0)
            jm, km = ny - 1, n - 1
            qy = q0 + (qj + ajj * jm) * jm  # q is convex: its maximum over the box is at a corner
            qmax = max(max(q0, q0 + (qk + akk * km) * km),
                       max(qy, qy + (qk + akk * km + 2.0 * ajk * jm) * km))
            if qmax > Q_RECURRENCE_MAX:
                for j in range(ny):
                    _mul_row_direct(plane, off + j * nz, n, q0 + (qj + ajj * j) * j, qk + 2.0 * ajk * j,
                                    akk, qc)
                continue
            mul_box(plane, off, nz, n, ny, q0, qj, qk, ajj, akk, ajk, ecut, tab[k, T_SZ], tab[k, T_SY],
                     tab[k, T_CYZ])
        # Members of the plane's touched rectangle (boxes change nothing else), which is then
        # reset to 1 for the next plane.
        for iy in range(r0, r1):
            row = (ix * shape[1] + iy) * shape[2]
            t = (iy - y0) * nz + (c0 - z0)
            for iz in range(c0, c1):
                if 1.0 - plane[t] >= thr:
                    out_idx[o + c] = row + iz
                    if want_probs:
                        out_p[o + c] = 1.0 - plane[t]
                    c += 1
                plane[t] = 1.0
                t += 1
    return c


@njit(cache=True, parallel=True)
def _splat_exact_batch(gauss, g_off, qcut, reg, r_off, thr, order, lo, vs, shape, want_probs,
                       out_idx, out_p, counts):
    """Instances of one batch in parallel, in ``order`` (prange gives each thread a contiguous
    share of it); instance i writes at out_idx[r_off[i]:r_off[i+1]]."""
    for t in prange(len(g_off) - 1):
        i = order[t]
        counts[i] = 0
        if r_off[i + 1] > r_off[i]:
            counts[i] = _splat_exact_one(gauss, g_off[i], g_off[i + 1], qcut[i], reg[i], lo, vs, shape,
                                         thr[i], want_probs, out_idx, out_p, r_off[i])


@njit(cache=True, parallel=True)
def _pack(buf, r_off, counts, c_off, out):
    """out[c_off[i]:c_off[i] + counts[i]] = buf[r_off[i]:r_off[i] + counts[i]] for every i, in
    parallel (the members of each instance, moved together from its capacity slice)."""
    for i in prange(len(counts)):
        a, b = r_off[i], c_off[i]
        for t in range(counts[i]):
            out[b + t] = buf[a + t]


@njit(inline="always")
def _emit(buf, reg, shape, thr, want_probs, out_idx, out_p, o):
    """Write the global linear indices of region voxels with p = 1 - buf >= thr (sorted,
    since the region is scanned in C order) at out_idx[o:]; return how many."""
    x0, x1, y0, y1, z0, z1 = reg[0], reg[1], reg[2], reg[3], reg[4], reg[5]
    c = 0
    k = 0
    for ix in range(x0, x1):
        for iy in range(y0, y1):
            row = (ix * shape[1] + iy) * shape[2]
            for iz in range(z0, z1):
                if 1.0 - buf[k] >= thr:
                    out_idx[o + c] = row + iz
                    if want_probs:
                        out_p[o + c] = 1.0 - buf[k]
                    c += 1
                k += 1
    return c


@njit
def _splat_cuda_one(gauss, g0, g1, gvox, radius, dloc, win, rg, e, fl, lut, pts, shape, thr, want_probs,
                    out_idx, out_p, o):
    """The released kernel's rule for one instance (see docs/splat.md):

    - ``rg`` is the box footprint (the scratch region); p is evaluated only in ``e``
      (footprint AND the instance's crop window, whose first voxel is ``win``), at the crop
      point ``pts[a][u - win_a]`` (about ``(u - vc) * vs``) relative to the box centre,
      Gaussian k at local mean ``dloc[k]``;
    - Gaussian k counts at voxel u when the crop cell ``lut[a][u - win_a]`` (the cell the
      kernel's float32 index of that point falls in) is within ``radius[k]`` of ``gvox[k]``
      on every axis (the cube support);
    - members: p >= thr, OR-ed with the fill box ``fl`` (empty when x0 = x1).
    Writes the members at out_idx[o:] in C order; returns how many.
    """
    x0, y0, y1, z0, z1 = rg[0], rg[2], rg[3], rg[4], rg[5]
    ny = y1 - y0
    nz = z1 - z0
    buf = np.ones((rg[1] - x0) * ny * nz)
    for g in range(g0, g1):
        pxx, pyy, pzz = gauss[g, PXX], gauss[g, PYY], gauss[g, PZZ]
        pxy, pyz, pxz = gauss[g, PXY], gauss[g, PYZ], gauss[g, PXZ]
        r = radius[g]
        for ix in range(e[0], e[1]):
            if abs(lut[0, ix - win[0]] - gvox[g, 0]) > r:
                continue
            dx = dloc[g, 0] - pts[0, ix - win[0]]
            for iy in range(e[2], e[3]):
                if abs(lut[1, iy - win[1]] - gvox[g, 1]) > r:
                    continue
                dy = dloc[g, 1] - pts[1, iy - win[1]]
                base = ((ix - x0) * ny + (iy - y0)) * nz - z0
                for iz in range(e[4], e[5]):
                    if abs(lut[2, iz - win[2]] - gvox[g, 2]) > r:
                        continue
                    dz = dloc[g, 2] - pts[2, iz - win[2]]
                    q = (pxx * dx * dx + pyy * dy * dy + pzz * dz * dz
                         + 2.0 * (pxy * dx * dy + pyz * dy * dz + pxz * dx * dz))
                    buf[base + iz] *= 1.0 - math.exp(-0.5 * q)
    for ix in range(fl[0], fl[1]):
        for iy in range(fl[2], fl[3]):
            base = ((ix - x0) * ny + (iy - y0)) * nz - z0
            for iz in range(fl[4], fl[5]):
                buf[base + iz] = 0.0  # p = 1: inside the fill box
    return _emit(buf, rg, shape, thr, want_probs, out_idx, out_p, o)


@njit(cache=True, parallel=True)
def _splat_cuda_batch(gauss, g_off, gvox, radius, dloc, win, reg, ev, fill, r_off, thr, lut, pts,
                      vs, shape, want_probs, out_idx, out_p, counts):
    """guide-cuda for the instances of one batch in parallel (_splat_cuda_one each)."""
    for i in prange(len(g_off) - 1):
        counts[i] = 0
        if r_off[i + 1] > r_off[i]:
            counts[i] = _splat_cuda_one(gauss, g_off[i], g_off[i + 1], gvox, radius, dloc, win[i], reg[i],
                                        ev[i], fill[i], lut, pts, shape, thr[i], want_probs, out_idx,
                                        out_p, r_off[i])
