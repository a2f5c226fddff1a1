"""The voxel walk of metrics.ray_cast, four rays at a time in vector registers.

A scalar walk spends most of its time on mispredicted branches: which axis steps next is a
coin flip for most rays. Here ``W`` rays step together: each step is the same compares,
selects and adds for all of them, with no branch per ray (``_steps``, LLVM IR, because
numba's loop vectoriser keeps such state in memory). ``LANES`` rays are in flight; every
``STEPS`` steps the finished ones are written out and replaced by the next rays of the range.
The arithmetic is the scalar walk's, operation for operation (IEEE adds and compares, no
fast-math), so the results are the same to the bit on any CPU; LLVM lowers the vectors to
what the CPU has.

Lane state, one column per ray in flight (rows below): the walk parameters of the next face
per axis (t), their increments (dt), the voxel's flat index, the faces left per axis before
the walk leaves the grid and the steps left before the step limit (packed in ``COUNTS``),
the flat-index step per axis, per grid (bits 0 and 1 of ``occ``) the exit parameter and flat
index of its first occupied voxel and (``DL``, ``VL``) those of the voxel the walk ended in,
the result of a grid it did not hit; ``FOUND`` the grids hit so far, ``ALIVE`` whether the
ray still walks.
"""

from __future__ import annotations

import math

import llvmlite.ir as ir
import numpy as np
from numba import njit, types
from numba.extending import intrinsic

MAX_STEP = 1000  # the kernel breaks once its step count exceeds this: 1001 steps
W = 4  # rays per vector: 256-bit registers (8 rays in 512-bit ones were ~14% slower here)
LANES = 32  # rays in flight: 8 vectors
STEPS = 8  # steps between refills
_BIG = np.finfo(np.float64).max  # DBL_MAX: an axis the ray never steps along
_NEVER = 1 << 62  # faces left along an axis the ray never steps along

BLOCK = 256  # rays whose start states are computed at a time
TX, TY, TZ, DTX, DTY, DTZ, D0, D1, DL = range(9)  # float64 rows
N_F, N_START_F = 9, 6  # rows; those of a start state
VOX, COUNTS, FX, FY, FZ, V0, V1, VL, FOUND, ALIVE = range(10)  # int64 rows
N_I, N_START_I = 10, 5
# COUNTS packs four counters, each with a guard bit that the step which ends the walk clears:
# the faces left per axis before the grid's end (x, y, z: bits 0-15, 16-31, 32-47, guard the
# top bit; a field holds guard | count - 1) and the steps left (bits 48-62, guard bit 62).
_GUARDS = (1 << 15) | (1 << 31) | (1 << 47) | (1 << 62)
_ONE_X, _ONE_Y, _ONE_Z = 1 + (1 << 48), (1 << 16) + (1 << 48), (1 << 32) + (1 << 48)
MAX_FACES = (1 << 15) - 1  # the grid's largest dimension the counters hold


@intrinsic
def _steps(typingctx, fstate, istate, occ, col, want, n_vox):
    """STEPS steps of the W rays in columns col..col+W-1 of the lane state (see the module)."""
    if not (isinstance(fstate, types.Array) and fstate.dtype == types.float64 and fstate.ndim == 2
            and isinstance(istate, types.Array) and istate.dtype == types.int64 and istate.ndim == 2
            and isinstance(occ, types.Array) and occ.dtype == types.uint8 and occ.ndim == 1):
        return None
    sig = types.void(fstate, istate, occ, col, want, n_vox)

    def codegen(context, builder, signature, args):
        i64 = ir.IntType(64)
        vd, vi = ir.VectorType(ir.DoubleType(), W), ir.VectorType(i64, W)

        def scalar(i):
            return context.cast(builder, args[i], signature.args[i], types.int64)

        def splat(x):
            v = ir.Constant(vi, ir.Undefined)
            for k in range(W):
                v = builder.insert_element(v, x, i64(k))
            return v

        def const(c):
            return ir.Constant(vi, [c] * W)

        fs = context.make_array(signature.args[0])(context, builder, args[0])
        st = context.make_array(signature.args[1])(context, builder, args[1])
        grid = context.make_array(signature.args[2])(context, builder, args[2]).data
        lanes = builder.extract_value(fs.shape, 1)  # both states have the same columns
        col = scalar(3)
        want = splat(scalar(4))
        last = splat(builder.sub(scalar(5), i64(1)))

        def row(arr, r, vt):
            at = builder.gep(arr.data, [builder.add(builder.mul(i64(r), lanes), col)])
            return builder.bitcast(at, vt.as_pointer())

        f = [builder.load(row(fs, r, vd), align=8) for r in range(N_F)]
        s = [builder.load(row(st, r, vi), align=8) for r in range(N_I)]
        alive = builder.icmp_signed("!=", s[ALIVE], const(0))
        for _ in range(STEPS):
            tx, ty, tz = f[TX], f[TY], f[TZ]
            # the scalar walk: x if tx < ty and tx < tz, else y if ty < tz, else z
            step_x = builder.and_(builder.fcmp_ordered("<", tx, ty), builder.fcmp_ordered("<", tx, tz))
            step_y = builder.and_(builder.not_(step_x), builder.fcmp_ordered("<", ty, tz))
            step_z = builder.not_(builder.or_(step_x, step_y))
            d = builder.select(step_x, tx, builder.select(step_y, ty, tz))  # the current voxel's exit
            f[TX] = builder.select(step_x, builder.fadd(tx, f[DTX]), tx)
            f[TY] = builder.select(step_y, builder.fadd(ty, f[DTY]), ty)
            f[TZ] = builder.select(step_z, builder.fadd(tz, f[DTZ]), tz)
            # the current voxel's bits (a finished ray's index may have left the grid: clamped)
            vox = s[VOX]
            at = builder.select(builder.icmp_unsigned("<=", vox, last), vox, last)
            # the W bytes gathered into one word, then widened: byte inserts and one zero-extend
            # (inserting each byte into the vector's lane is twice the shuffles)
            word_t = ir.IntType(8 * W)
            word = word_t(0)
            for k in range(W):
                b = builder.load(builder.gep(grid, [builder.extract_element(at, i64(k))]))
                word = builder.or_(word, builder.shl(builder.zext(b, word_t), word_t(8 * k)))
            bits = builder.zext(builder.bitcast(word, ir.VectorType(ir.IntType(8), W)), vi)
            before = s[FOUND]
            new = builder.and_(builder.and_(bits, want), builder.not_(before))
            new = builder.select(alive, new, const(0))
            s[FOUND] = builder.or_(before, new)
            # one step less for the axis stepped and the step limit; a cleared guard bit: over
            s[COUNTS] = builder.sub(s[COUNTS], builder.select(step_x, const(_ONE_X), builder.select(
                step_y, const(_ONE_Y), const(_ONE_Z))))
            over = builder.icmp_signed("!=", builder.and_(s[COUNTS], const(_GUARDS)), const(_GUARDS))
            done = builder.or_(builder.icmp_signed("==", s[FOUND], want), over)
            done = builder.and_(alive, done)
            for k, (dk, vk) in enumerate(((D0, V0), (D1, V1))):  # a grid's first occupied voxel
                hit = builder.icmp_signed("!=", builder.and_(new, const(1 << k)), const(0))
                f[dk] = builder.select(hit, d, f[dk])
                s[vk] = builder.select(hit, vox, s[vk])
            f[DL] = builder.select(done, d, f[DL])  # where the walk ends: the others' result
            s[VL] = builder.select(done, vox, s[VL])
            alive = builder.and_(alive, builder.not_(done))
            s[VOX] = builder.add(vox, builder.select(step_x, s[FX], builder.select(step_y, s[FY], s[FZ])))
        s[ALIVE] = builder.zext(alive, vi)
        for r in range(N_F):
            builder.store(f[r], row(fs, r, vd), align=8)
        for r in range(N_I):
            builder.store(s[r], row(st, r, vi), align=8)
        return context.get_dummy_value()

    return sig, codegen


@njit(cache=True, inline="always", error_model="numpy")
def _first_face(below, above, d):
    """Along an axis with direction component d, from a voxel whose faces lie ``below`` and
    ``above`` the coordinate (face minus coordinate): the first face's parameter and the
    parameter per voxel (DBL_MAX for an axis the ray never steps along)."""
    if d == 0.0:
        return _BIG, _BIG
    return (above if d >= 0.0 else below) / d, (1.0 if d >= 0.0 else -1.0) / d


@njit(cache=True, inline="always")
def _faces_left(v, d, n):
    """Faces the walk crosses from voxel v of n before it leaves the grid along this axis."""
    return _NEVER if d == 0.0 else n - v if d >= 0.0 else v + 1


@njit(cache=True, inline="always")
def _counts(faces_x, faces_y, faces_z, steps_left):
    """The COUNTS word (all counts >= 1; _NEVER: an axis never stepped along)."""
    word = ((steps_left - 1) | (1 << 14)) << 48
    for shift, faces in ((0, faces_x), (16, faces_y), (32, faces_z)):
        word |= (0xFFFF if faces == _NEVER else (faces - 1) | (1 << 15)) << shift
    return word


@njit(cache=True, inline="always")
def _put(P, Q, j, tx, ty, tz, dtx, dty, dtz, dx, dy, dz, vx, vy, vz, steps, nx, ny, nz):
    """Row j of the start states: the ray in voxel (vx, vy, vz) after ``steps`` steps."""
    P[j, TX], P[j, TY], P[j, TZ], P[j, DTX], P[j, DTY], P[j, DTZ] = tx, ty, tz, dtx, dty, dtz
    Q[j, VOX] = (vx * ny + vy) * nz + vz
    Q[j, COUNTS] = _counts(_faces_left(vx, dx, nx), _faces_left(vy, dy, ny), _faces_left(vz, dz, nz),
                           MAX_STEP + 1 - steps)
    Q[j, FX] = ny * nz if dx >= 0.0 else -ny * nz
    Q[j, FY] = nz if dy >= 0.0 else -nz
    Q[j, FZ] = 1 if dz >= 0.0 else -1


@njit(cache=True, inline="always", error_model="numpy")
def _start_outside(P, Q, j, xo, yo, zo, xe, ye, ze, nx, ny, nz):
    """Row j of the start states for a ray from an origin outside the grid: walked (as the
    vector walk steps) to its first voxel inside; False if it does not get there within the
    step limit."""
    rx, ry, rz = xe - xo, ye - yo, ze - zo
    norm = math.sqrt(rx * rx + ry * ry + rz * rz)
    dx, dy, dz = rx / norm, ry / norm, rz / norm
    vx, vy, vz = int(xo), int(yo), int(zo)
    tx, dtx = _first_face(vx - xo, vx + 1 - xo, dx)
    ty, dty = _first_face(vy - yo, vy + 1 - yo, dy)
    tz, dtz = _first_face(vz - zo, vz + 1 - zo, dz)
    sx, sy, sz = (1 if dx >= 0.0 else -1), (1 if dy >= 0.0 else -1), (1 if dz >= 0.0 else -1)
    steps = 0
    while not (0 <= vx < nx and 0 <= vy < ny and 0 <= vz < nz):
        if tx < ty:
            if tx < tz:
                vx += sx
                tx += dtx
            else:
                vz += sz
                tz += dtz
        elif ty < tz:
            vy += sy
            ty += dty
        else:
            vz += sz
            tz += dtz
        steps += 1
        if steps > MAX_STEP:
            return False
    _put(P, Q, j, tx, ty, tz, dtx, dty, dtz, dx, dy, dz, vx, vy, vz, steps, nx, ny, nz)
    return True


@njit(cache=True, nogil=True, error_model="numpy")
def _prepare(origins, ends, n0, n1, nx, ny, nz, vs, dist, voxel, P, Q, ids):
    """Start states of rays n0..n1-1 (one origin) into P, Q and their ray numbers into ids; a
    ray that never enters the grid gets its result (-vs, 0) at once. Returns how many start."""
    R = ends.shape[1]
    t = n0 // R
    xo, yo, zo = np.float64(origins[t, 0]), np.float64(origins[t, 1]), np.float64(origins[t, 2])
    vx, vy, vz = int(xo), int(yo), int(zo)
    if not (0 <= vx < nx and 0 <= vy < ny and 0 <= vz < nz):  # outside: each ray walks in
        m = 0
        for n in range(n0, n1):
            r = n - t * R
            if _start_outside(P, Q, m, xo, yo, zo, np.float64(ends[t, r, 0]), np.float64(ends[t, r, 1]),
                              np.float64(ends[t, r, 2]), nx, ny, nz):
                ids[m] = n
                m += 1
            else:
                for k in range(dist.shape[0]):
                    dist[k, n] = np.float32(np.float32(-1.0) * vs)
                    voxel[k, n] = 0
        return m
    # inside (the usual case): the voxel and its faces are the origin's, computed once
    bx, by, bz = vx - xo, vy - yo, vz - zo
    ax, ay, az = vx + 1 - xo, vy + 1 - yo, vz + 1 - zo
    for j in range(n1 - n0):
        e = ends[t, n0 - t * R + j]
        rx, ry, rz = np.float64(e[0]) - xo, np.float64(e[1]) - yo, np.float64(e[2]) - zo
        norm = math.sqrt(rx * rx + ry * ry + rz * rz)
        dx, dy, dz = rx / norm, ry / norm, rz / norm
        tx, dtx = _first_face(bx, ax, dx)
        ty, dty = _first_face(by, ay, dy)
        tz, dtz = _first_face(bz, az, dz)
        _put(P, Q, j, tx, ty, tz, dtx, dty, dtz, dx, dy, dz, vx, vy, vz, 0, nx, ny, nz)
        ids[j] = n0 + j
    return n1 - n0


@njit(cache=True, nogil=True, error_model="numpy")
def walk_range(occ, want, nx, ny, nz, origins, ends, vs, dist, voxel, lo, hi):
    """Rays lo..hi-1 (ray n: origin n // R, end point n % R) through the bits ``want`` (1 or
    3) of ``occ``: per grid k, ``dist[k, n]`` the exit distance of its first occupied voxel
    (metres, float32 as the CUDA kernel: ``f32(f32(t) * vs)``) and ``voxel[k, n]`` its flat
    index; the last voxel inside when there is none; (-vs, 0) for a ray that never enters."""
    R = ends.shape[1]
    n_grids = dist.shape[0]
    fs = np.zeros((N_F, LANES))
    st = np.zeros((N_I, LANES), np.int64)
    ray = np.full(LANES, -1, np.int64)
    P, Q = np.empty((BLOCK, N_START_F)), np.empty((BLOCK, N_START_I), np.int64)
    ids = np.empty(BLOCK, np.int64)
    nxt, pos, ready, walking = lo, 0, 0, 0
    while True:
        for i in range(LANES):
            if st[ALIVE, i]:
                continue
            n = ray[i]
            if n >= 0:  # finished: write it out
                found = st[FOUND, i]
                for k in range(n_grids):
                    hit = found & (1 << k)
                    dist[k, n] = np.float32(np.float32(fs[D0 + k, i] if hit else fs[DL, i]) * vs)
                    voxel[k, n] = st[V0 + k, i] if hit else st[VL, i]
                ray[i] = -1
                walking -= 1
            while pos == ready and nxt < hi:  # the next block of rays, within one origin
                end = min(hi, nxt + BLOCK, (nxt // R + 1) * R)
                ready, pos = _prepare(origins, ends, nxt, end, nx, ny, nz, vs, dist, voxel, P, Q, ids), 0
                nxt = end
            if pos < ready:
                for r in range(N_START_F):
                    fs[r, i] = P[pos, r]
                for r in range(N_START_I):
                    st[r, i] = Q[pos, r]
                st[FOUND, i], st[ALIVE, i], ray[i] = 0, 1, ids[pos]
                pos += 1
                walking += 1
        if walking == 0:
            return
        for c in range(0, LANES, W):
            _steps(fs, st, occ, c, want, nx * ny * nz)
