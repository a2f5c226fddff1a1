"""Gaussian-to-voxel splatting (docs/protocol.md section 6), sparse output.

Per instance, K Gaussians (mean in ego metres, scale = per-axis standard deviation,
rotation quaternion w, x, y, z) give ``p(x) = 1 - prod_k (1 - p_k(x))`` with
``p_k(x) = exp(-1/2 (x - m_k)^T Sigma_k^-1 (x - m_k))``; the instance's voxels are those
with ``p >= threshold``. Two conventions (docs/splat.md):

- ``exact``: Sigma = R S S^T R^T at true voxel centres; each Gaussian's support is cut at
  the ellipsoid ``d^T Sigma^-1 d <= 2 ln(K / tolerance)``, so ``0 <= p_true - p <= tolerance``.
- ``guide-cuda``: what the released GUIDE CUDA kernel and decoder compute (conjugate
  rotation, cube support, evaluation points offset from the box centre, per-class
  thresholds, box gating and large-vehicle fill).

Output: per instance a sorted int64 array of linear C-order voxel indices
``(x * ny + y) * nz + z``. Memory is proportional to the instances' regions, never a dense
grid per instance.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading

import numba
import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.protocol import Grid, Protocol
from guide_bench.splat import _kernels as _k

log = logging.getLogger(__name__)

CONVENTIONS = ("exact", "guide-cuda")
# Region voxels per kernel call (each reserves 8 bytes of output capacity, 16 with probs).
_BATCH_VOXELS = 32_000_000
# Capacity buffers up to this many entries are kept between calls (64 MB of int64).
_KEEP_VOXELS = 8_000_000
# Below this many region voxels in a call, the exact splat runs on one thread.
_PARALLEL_MIN_VOXELS = 100_000


def splat_instances(
    means,
    scales,
    rotations,
    grid: Grid,
    threshold=None,
    convention: str = "exact",
    labels=None,
    boxes=None,
    return_probs: bool = False,
    tolerance: float | None = None,
    *,
    valid=None,
    protocol: Protocol,
    parallel: bool = True,
):
    """Voxel sets of N instances of K Gaussians each.

    means, scales: (N, K, 3); rotations: (N, K, 4) quaternions w, x, y, z (normalised here).
    K may vary per instance: pad with Gaussians whose 10 numbers are all NaN, or pass
    ``valid`` (N, K) bool (False entries are ignored whatever they hold).
    protocol (keyword, required): the evaluation protocol, source of the defaults below.
    threshold: float or (N,); None means the protocol's ``splat.default_threshold`` for
    ``exact`` and the per-class ``splat.guide_cuda_class_thresholds`` for ``guide-cuda``.
    labels: (N,) indices into the protocol's detection classes; boxes: (N, 7) ego-frame
    ``[x, y, z, l, w, h, yaw]``; both required by ``guide-cuda`` only.
    tolerance (``exact`` only): bound on ``p_true - p`` from the support cut; None means the
    protocol's ``splat.exact_tolerance``.
    Returns a list of N sorted int64 arrays, and a list of N float64 arrays of p at those
    voxels when ``return_probs`` (1.0 for guide-cuda fill-box voxels).
    """
    if not isinstance(grid, Grid):
        raise UserError(f"splat: grid must be a guide_bench.core.protocol.Grid, got {type(grid).__name__}")
    if convention not in CONVENTIONS:
        raise UserError(f"splat: unknown convention {convention!r}; use one of {list(CONVENTIONS)}")
    means, scales, rotations, ok = _check_gaussians(means, scales, rotations, valid)
    n = means.shape[0]
    if convention == "exact":
        if labels is not None or boxes is not None:
            log.debug("splat exact: labels and boxes are not used")
        thr = _check_threshold(threshold, n, protocol.splat.default_threshold)
        tol = _check_tolerance(protocol.splat.exact_tolerance if tolerance is None else tolerance)
        return _splat_exact(means, scales, rotations, ok, grid, thr, tol, return_probs, parallel)
    if tolerance is not None:
        raise UserError("splat: tolerance applies to convention 'exact' only")
    labels, boxes = _check_labels_boxes(labels, boxes, n, protocol)
    if threshold is None:
        per_class = protocol.splat.guide_cuda_class_thresholds
        table = np.array([per_class[c] for c in protocol.detection_classes])
        thr = table[labels] if n else np.zeros(0)
    else:
        thr = _check_threshold(threshold, n, None)
    return _splat_guide_cuda(means, scales, rotations, ok, grid, thr, labels, boxes, protocol,
                             return_probs, parallel)


# ---------------------------------------------------------------- validation


def _as_float(name, value, shape_tail):
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise UserError(f"splat: {name} must be a numeric array") from None
    if arr.ndim != 2 + len(shape_tail) or arr.shape[2:] != shape_tail:
        raise UserError(f"splat: {name} must have shape (N, K, {', '.join(map(str, shape_tail))}), "
                         f"got {arr.shape}")
    return arr


def _check_gaussians(means, scales, rotations, valid):
    means = _as_float("means", means, (3,))
    scales = _as_float("scales", scales, (3,))
    rotations = _as_float("rotations", rotations, (4,))
    if not (means.shape[:2] == scales.shape[:2] == rotations.shape[:2]):
        raise UserError(f"splat: means {means.shape}, scales {scales.shape} and rotations "
                         f"{rotations.shape} disagree on (N, K)")
    means, scales, rotations = (np.ascontiguousarray(x) for x in (means, scales, rotations))
    if valid is None:
        ok = np.empty(means.shape[:2], dtype=bool)
    else:
        ok = np.asarray(valid)
        if ok.dtype != bool or ok.shape != means.shape[:2]:
            raise UserError(f"splat: valid must be a bool array of shape {means.shape[:2]}")
        ok = np.ascontiguousarray(ok)
    # One compiled pass (numpy's dozen passes cost as much as a small splat): the first
    # offending Gaussian of each kind, reported in this order.
    first = _k._scan_gaussians(means, scales, rotations, ok, valid is None)
    what = ["is partly NaN (padding must be all NaN)", "has non-finite values", "scales must be > 0",
            "rotation quaternion is zero"]
    for code in range(4):
        if first[code] >= 0:
            i, k = divmod(int(first[code]), means.shape[1])
            vals = np.concatenate([means[i, k], scales[i, k], rotations[i, k]]).tolist()
            if code == 0:
                raise UserError(f"splat: instance {i}, Gaussian {k} is partly NaN (padding must be "
                                 f"all NaN): {vals}")
            if code == 1:
                raise UserError(f"splat: instance {i}, Gaussian {k} has non-finite values {vals}")
            if code == 2:
                raise UserError(f"splat: instance {i}, Gaussian {k}: scales must be > 0, "
                                 f"got {scales[i, k].tolist()}")
            raise UserError(f"splat: instance {i}, Gaussian {k}: {what[code]}")
    return means, scales, rotations, ok


def _check_threshold(threshold, n, default):
    if threshold is None:
        threshold = default
    thr = np.asarray(threshold, dtype=np.float64)
    if thr.ndim == 0:
        thr = np.full(n, float(thr))
    if thr.shape != (n,):
        raise UserError(f"splat: threshold must be a number or shape ({n},), got shape {thr.shape}")
    if n and not ((thr > 0) & (thr <= 1)).all():
        raise UserError(f"splat: thresholds must be in (0, 1], got {thr[~((thr > 0) & (thr <= 1))][:3]}")
    return thr


def _check_tolerance(tol):
    tol = float(tol)
    if not 1e-9 <= tol < 1:  # the kernels' exp is accurate for q_cut = 2 ln(K / tol) < 80
        raise UserError(f"splat: tolerance must be in [1e-9, 1), got {tol}")
    return tol


def _check_labels_boxes(labels, boxes, n, protocol):
    if labels is None or boxes is None:
        raise UserError("splat: convention 'guide-cuda' needs labels (N,) and boxes (N, 7)")
    labels = np.asarray(labels)
    if labels.shape != (n,) or (n and labels.dtype.kind not in "iu"):
        raise UserError(f"splat: labels must be ({n},) integers, got shape {labels.shape} "
                         f"dtype {labels.dtype}")
    n_cls = len(protocol.detection_classes)
    if n and (labels.min() < 0 or labels.max() >= n_cls):
        raise UserError(f"splat: labels must index the {n_cls} detection classes, "
                         f"got {labels.min()}..{labels.max()}")
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.shape != (n, 7):
        raise UserError(f"splat: boxes must have shape ({n}, 7) [x, y, z, l, w, h, yaw], got {boxes.shape}")
    if not np.isfinite(boxes).all():
        raise UserError("splat: boxes must be finite")
    if n and not (boxes[:, 3:6] > 0).all():
        raise UserError("splat: box sizes l, w, h must be > 0")
    return labels.astype(np.int64), boxes


# ---------------------------------------------------------------- exact


def support_qcut(k: int, tolerance: float) -> float:
    """Mahalanobis^2 radius of the support ellipsoid: dropping K terms each below
    tolerance/K changes p = 1 - prod(1 - p_k) by at most tolerance (docs/splat.md)."""
    return 2.0 * math.log(max(k, 1) / tolerance)


def _compact(means, scales, rotations, ok, conjugate, parallel=True):
    """Valid Gaussians as one parameter table, instance i owning rows g_off[i]:g_off[i+1]
    (computed straight from the (N, K) inputs: the old copy-then-compute took 3.8 ms at 900 x 48)."""
    counts = ok.sum(axis=1)
    g_off = np.zeros(len(counts) + 1, dtype=np.int64)
    np.cumsum(counts, out=g_off[1:])
    parallel = parallel and ok.size >= 1024  # waking the threads costs more for a few Gaussians
    gauss = _on_threads(parallel, _k._gaussian_params_masked, np.ascontiguousarray(means),
                        np.ascontiguousarray(scales), np.ascontiguousarray(rotations),
                        np.ascontiguousarray(ok), g_off, conjugate)
    return gauss, g_off, counts


def _on_threads(parallel, kernel, *args):
    """``kernel(*args)``, a ``prange`` kernel, on numba's threads, or with ``parallel`` False
    on the calling thread alone (numba's thread count is per calling thread, so this does not
    affect other threads): waking the threads costs more than a small job."""
    if parallel:
        return kernel(*args)
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        return kernel(*args)
    finally:
        numba.set_num_threads(threads)


def _grid_args(grid):
    return (np.asarray(grid.range_min, dtype=np.float64), float(grid.voxel_size),
            np.asarray(grid.shape, dtype=np.int64))


def _region_sizes(reg):
    return np.prod(np.maximum(reg[:, 1::2] - reg[:, 0::2], 0), axis=1)


def _batches(sizes):
    """Consecutive instance ranges whose regions (the output capacity reserved for them,
    ``np.empty``, so pages never written cost nothing) total at most _BATCH_VOXELS."""
    if int(sizes.sum()) <= _BATCH_VOXELS:
        yield 0, len(sizes)
        return
    start, acc = 0, 0
    for i, s in enumerate(sizes.tolist()):
        if acc and acc + s > _BATCH_VOXELS:
            yield start, i
            start, acc = i, 0
        acc += s
    yield start, len(sizes)


def _run_batches(kernel, per_inst, shared, sizes, want_probs, n, parallel):
    """Call ``kernel`` batch by batch (on the threads if ``parallel``); per_inst are arrays
    indexed by instance (g_off-like offsets are sliced and rebased), shared the arguments
    after them."""
    idx_out, p_out = [None] * n, [None] * n
    batches = list(_batches(sizes))
    cap = max(int(sizes[a:b].sum()) for a, b in batches)
    # Members are written as int32 when every linear index fits (half the bytes to write and
    # fault in: 0.1 m grids have 41 M voxels) and widened to int64 when packed.
    idx_dtype = np.int32 if int(np.prod(shared[-1], dtype=np.int64)) < 2**31 else np.int64
    with _scratch(cap, want_probs, idx_dtype) as (buf_idx, buf_p):
        for a, b in batches:
            _run_batch(kernel, per_inst, shared, sizes, want_probs, a, b, buf_idx, buf_p, idx_out, p_out,
                       parallel)
    return (idx_out, p_out) if want_probs else idx_out


# Capacity buffers kept between calls (the kernel writes members there before they are
# packed): a fresh one costs its page faults and zeroing on every call, 6 ms of a 900 x 48
# frame at 0.4 m. At most _KEEP_VOXELS entries each (64 MB; 128 MB with probs) are kept.
_SCRATCH_LOCK = threading.Lock()
_SCRATCH = {"idx": np.empty(0, dtype=np.int32), "p": np.empty(0)}


@contextlib.contextmanager
def _scratch(cap, want_probs, idx_dtype):
    """Output capacity buffers of at least cap entries: the kept ones, grown if needed; fresh
    ones if another thread is using them (the lock is not waited for)."""
    if not _SCRATCH_LOCK.acquire(blocking=False):
        yield np.empty(cap, dtype=idx_dtype), np.empty(cap if want_probs else 0)
        return
    try:
        if len(_SCRATCH["idx"]) < cap or _SCRATCH["idx"].dtype != idx_dtype:
            _SCRATCH["idx"] = np.empty(cap, dtype=idx_dtype)
        if want_probs and len(_SCRATCH["p"]) < cap:
            _SCRATCH["p"] = np.empty(cap)
        yield _SCRATCH["idx"], _SCRATCH["p"] if want_probs else np.empty(0)
        if cap > _KEEP_VOXELS:  # do not hold on to more
            _SCRATCH["idx"], _SCRATCH["p"] = np.empty(0, dtype=idx_dtype), np.empty(0)
    finally:
        _SCRATCH_LOCK.release()


def _run_batch(kernel, per_inst, shared, sizes, want_probs, a, b, buf_idx, buf_p, idx_out, p_out, parallel):
    """Instances a:b into idx_out[a:b] (and p_out), through the capacity buffers."""
    r_off = np.zeros(b - a + 1, dtype=np.int64)
    np.cumsum(sizes[a:b], out=r_off[1:])
    out_idx = buf_idx[: r_off[-1]]
    out_p = buf_p[: r_off[-1] if want_probs else 0]
    counts = np.zeros(b - a, dtype=np.int64)
    _on_threads(parallel, kernel, *per_inst(a, b, r_off), *shared, want_probs, out_idx, out_p, counts)
    # Members packed into one array per batch, each instance a view of it.
    c_off = np.zeros(b - a + 1, dtype=np.int64)
    np.cumsum(counts, out=c_off[1:])
    packed = np.empty(c_off[-1], dtype=np.int64)
    _on_threads(parallel, _k._pack, out_idx, r_off, counts, c_off, packed)
    if want_probs:
        packed_p = np.empty(c_off[-1])
        _on_threads(parallel, _k._pack, out_p, r_off, counts, c_off, packed_p)
    c = c_off.tolist()  # python ints slice faster than numpy ones (900 views: 0.40 -> 0.15 ms)
    for j in range(b - a):
        idx_out[a + j] = packed[c[j]:c[j + 1]]
        if want_probs:
            p_out[a + j] = packed_p[c[j]:c[j + 1]]


def _balanced_order(sizes, parallel):
    """An order of the instances whose contiguous equal-count shares (how prange splits it
    over the threads) have about equal total region size: by size, dealt out snake-wise."""
    n = len(sizes)
    threads = numba.get_num_threads() if parallel else 1
    if threads <= 1 or n <= threads:
        return np.arange(n, dtype=np.int64)
    ranked = np.argsort(-sizes, kind="stable")
    cycle = np.concatenate([np.arange(threads), np.arange(threads)[::-1]])
    group = cycle[np.arange(n) % (2 * threads)]
    return ranked[np.argsort(group, kind="stable")].astype(np.int64)


def _splat_exact(means, scales, rotations, ok, grid, thr, tol, want_probs, parallel):
    n = means.shape[0]
    if n == 0:
        return ([], []) if want_probs else []
    gauss, g_off, counts = _compact(means, scales, rotations, ok, conjugate=False, parallel=parallel)
    qcut = 2.0 * np.log(np.maximum(counts, 1) / tol)  # support_qcut per instance
    lo, vs, shape = _grid_args(grid)
    reg = _on_threads(parallel and n >= 8, _k._exact_regions, gauss, g_off, qcut, lo, vs, shape)
    sizes = _region_sizes(reg)
    # Threads pay off only with enough work (waking them costs more than a small frame).
    parallel = parallel and sizes.sum() >= _PARALLEL_MIN_VOXELS and n >= 8

    def per_inst(a, b, r_off):
        g0 = g_off[a]
        return (gauss[g0:g_off[b]], g_off[a:b + 1] - g0, qcut[a:b], reg[a:b], r_off, thr[a:b],
                _balanced_order(sizes[a:b], parallel))

    return _run_batches(_k._splat_exact_batch, per_inst, (lo, vs, shape), sizes, want_probs, n, parallel)


# ---------------------------------------------------------------- guide-cuda


def guide_cuda_geometry(grid: Grid, protocol: Protocol):
    """The released decoder's crop at this voxel size: cells per axis, half cells, half size
    (m), and per axis the float32 crop points and the cell the kernel assigns to each point.

    The crop is ``guide_cuda_crop_voxels`` cells of ``guide_cuda_support_voxel`` m (the
    released config: 50 x 50 x 20 of 0.4 m); at another voxel size the same metric crop is
    used (docs/splat.md). The kernel's cell of point j is ``int((p_j - pc_min) / vs)`` in
    float32, which is j - 1 for a few j (j = 1, 3, 8 on x at 0.4 m): reproduced exactly by
    this table.
    """
    sp = protocol.splat
    vs = float(grid.voxel_size)
    f32 = np.float32
    nc = np.array([int(round(c * sp.guide_cuda_support_voxel / vs)) for c in sp.guide_cuda_crop_voxels])
    half_m = np.array([c * vs / 2.0 for c in nc])  # the decoder's h * voxel_size / 2
    pts = np.full((3, nc.max()), np.nan)
    lut = np.zeros((3, nc.max()), dtype=np.int64)
    inv = f32(1.0) / f32(vs)  # torch divides by a python scalar as a * (1 / b) in float32
    for a in range(3):
        p = np.arange(nc[a], dtype=f32) * f32(vs) - f32(half_m[a])
        pts[a, : nc[a]] = p
        lut[a, : nc[a]] = ((p - f32(-half_m[a])) * inv).astype(np.int32)
    return nc, nc // 2, half_m, pts, lut


def guide_cuda_centre_voxel(centres, grid: Grid, protocol: Protocol) -> np.ndarray:
    """Grid voxel the crop is anchored at, as the decoder computes it: the box centre's cell
    ``int((c - pc_min) / vs)`` (float32) in its padded range ``guide_cuda_decoder_range``,
    clamped to that range's cells, minus the grid's offset in it (28, 28, 5 at 0.4 m). May
    lie outside the grid (the crop is then partly outside and clipped)."""
    f32 = np.float32
    vs = float(grid.voxel_size)
    rng = protocol.splat.guide_cuda_decoder_range
    pc_min, pc_max = np.asarray(rng[:3]), np.asarray(rng[3:])
    pad_shape = np.round((pc_max - pc_min) / vs).astype(np.int64)
    offset = np.array([int((lo - m) / vs) for lo, m in zip(grid.range_min, pc_min)])  # python trunc
    idx = ((np.asarray(centres, dtype=np.float64).astype(f32) - pc_min.astype(f32)) * (f32(1.0) / f32(vs)))
    idx = np.clip(idx.astype(np.int64), 0, pad_shape - 1)
    return idx - offset


def box_footprint(boxes, grid: Grid, scale: float = 1.0):
    """Voxel index ranges [x0, x1, y0, y1, z0, z1) (clipped to the grid) overlapped by each
    box's axis-aligned footprint, as the released ``bbox_to_voxels`` computes them: corners
    in float32, lower index floor((min - lo) / vs), upper ceil((max - lo) / vs)."""
    f32 = np.float32
    b = np.asarray(boxes, dtype=np.float64).astype(f32)
    if scale != 1.0:
        b[:, 3:6] = b[:, 3:6] * f32(scale)
    x, y, z, length, width, h, yaw = (b[:, i] for i in range(7))
    c, s = np.cos(yaw), np.sin(yaw)
    lo = np.asarray(grid.range_min, dtype=np.float64)
    vs = float(grid.voxel_size)
    out = np.zeros((len(b), 6), dtype=np.int64)
    cx = np.stack([-length / 2, length / 2, length / 2, -length / 2], axis=1)
    cy = np.stack([-width / 2, -width / 2, width / 2, width / 2], axis=1)
    # (corner row) @ [[c, -s], [s, c]], as the released code multiplies.
    gx = cx * c[:, None] + cy * s[:, None] + x[:, None]
    gy = cx * (-s[:, None]) + cy * c[:, None] + y[:, None]
    for a, (mn, mx) in enumerate([(gx.min(1), gx.max(1)), (gy.min(1), gy.max(1)), (z - h / 2, z + h / 2)]):
        i0 = np.floor((mn.astype(np.float64) - lo[a]) / vs).astype(np.int64)
        i1 = np.ceil((mx.astype(np.float64) - lo[a]) / vs).astype(np.int64)
        out[:, 2 * a] = np.clip(i0, 0, grid.shape[a])
        out[:, 2 * a + 1] = np.clip(i1, 0, grid.shape[a])
    out[:, 1::2] = np.maximum(out[:, 1::2], out[:, 0::2])
    return out


def _splat_guide_cuda(means, scales, rotations, ok, grid, thr, labels, boxes, protocol, want_probs,
                      parallel=True):
    n = means.shape[0]
    if n == 0:
        return ([], []) if want_probs else []
    f32 = np.float32
    sp = protocol.splat
    vs = float(grid.voxel_size)
    inv = f32(1.0) / f32(vs)
    nc, half, half_m, pts, lut = guide_cuda_geometry(grid, protocol)
    shape = np.asarray(grid.shape, dtype=np.int64)
    vc = guide_cuda_centre_voxel(boxes[:, :3], grid, protocol)
    win = vc - half  # first grid voxel of the crop (may be outside the grid)
    # Local means (model output, float32), clamped inside the crop; their crop cell.
    clamp = (half_m - sp.guide_cuda_mean_clamp_margin).astype(f32)
    local = np.where(ok[..., None], means - boxes[:, None, :3], 0.0).astype(f32)
    local = np.clip(local, -clamp, clamp)
    gvox = ((local - (-half_m).astype(f32)) * inv).astype(np.int64)
    max_scale = np.where(ok, scales.max(axis=2), 0.0).astype(f32)
    radius = np.maximum(np.ceil(max_scale * inv).astype(np.int64), 1)
    gauss, g_off, _ = _compact(means, scales, rotations, ok, conjugate=True, parallel=parallel)
    gvox, radius = gvox[ok], radius[ok]
    # Evaluation point of grid voxel u: the float32 crop point of cell u - win.
    dloc = local[ok].astype(np.float64)
    reg = box_footprint(boxes, grid)
    ev = reg.copy()
    ev[:, 0::2] = np.maximum(reg[:, 0::2], win)
    ev[:, 1::2] = np.minimum(reg[:, 1::2], win + nc)
    ev[:, 1::2] = np.maximum(ev[:, 1::2], ev[:, 0::2])
    fill_cls = np.array([c in sp.guide_cuda_fill_classes for c in protocol.detection_classes])
    fill = box_footprint(boxes, grid, sp.guide_cuda_fill_scale)
    fill[~fill_cls[labels]] = 0
    thr32 = thr.astype(f32).astype(np.float64)  # the kernel compares float32 p with float32 thr
    sizes = _region_sizes(reg)

    def per_inst(a, b, r_off):
        g0, g1 = g_off[a], g_off[b]
        return (gauss[g0:g1], g_off[a:b + 1] - g0, gvox[g0:g1], radius[g0:g1], dloc[g0:g1],
                win[a:b], reg[a:b], ev[a:b], fill[a:b], r_off, thr32[a:b])

    parallel = parallel and sizes.sum() >= _PARALLEL_MIN_VOXELS and n >= 8
    return _run_batches(_k._splat_cuda_batch, per_inst, (lut, pts, vs, shape), sizes, want_probs, n,
                        parallel)


# ---------------------------------------------------------------- score --splat


def voxelizer(convention: str, protocol: Protocol, grid: Grid | None = None):
    """``score --splat NAME``: a function ``(gaussians, labels) -> N voxel index arrays`` that
    splats a sample's ``gaussians`` entry on ``grid`` (default the protocol's; a finer one for
    ``--voxel-size``). The entry is ``{"means", "scales", "rotations"}`` (N, K, ...) plus, for
    guide-cuda, ``"boxes"`` (N, 7) ego ``[x, y, z, l, w, h, yaw]``; optional ``"valid"`` (N, K)
    bool. Thresholds are the protocol's (default, or per class for guide-cuda)."""
    if convention not in CONVENTIONS:
        raise UserError(f"--splat {convention!r}: no such splat convention (known: {sorted(CONVENTIONS)})")
    grid = grid or protocol.grid

    def voxelize(gaussians, labels):
        if not isinstance(gaussians, dict):
            raise UserError(f"field gaussians must be a dict, got {type(gaussians).__name__}")
        allowed = {"means", "scales", "rotations", "boxes", "valid"}
        unknown = sorted(set(gaussians) - allowed)
        missing = sorted({"means", "scales", "rotations"} - set(gaussians))
        if unknown or missing:
            raise UserError(f"field gaussians: unknown keys {unknown}, missing keys {missing} "
                             f"(allowed {sorted(allowed)})")
        n = len(labels)
        means = np.asarray(gaussians["means"], dtype=np.float64)
        if means.ndim != 3 or len(means) != n:
            raise UserError(f"field gaussians.means must be (N={n}, K, 3), got shape {means.shape}")
        valid = gaussians.get("valid")
        return splat_instances(means, gaussians["scales"], gaussians["rotations"], grid,
                               convention=convention, labels=labels if convention != "exact" else None,
                               boxes=gaussians.get("boxes") if convention != "exact" else None,
                               valid=None if valid is None else np.asarray(valid, dtype=bool),
                               protocol=protocol)

    return voxelize
