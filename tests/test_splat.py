"""guide_bench.splat against float64 references (benchmarks/reference/splat.py) and hand cases."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from benchmarks.reference.splat import exact_dense, guide_cuda_restated, rotation_matrix, voxel_centres
from guide_bench.core.protocol import Grid, load_protocol
from guide_bench.splat import _kernels as _k
from guide_bench.splat import guide_cuda_centre_voxel, guide_cuda_geometry, splat_instances, support_qcut
from guide_bench.splat import splatting as _sp

PROTO = load_protocol()
GRID = PROTO.grid  # 200 x 200 x 16 at 0.4 m
SMALL = Grid((-4.0, -4.0, -1.0), (4.0, 4.0, 2.2), 0.4, (20, 20, 8))
TOL = PROTO.splat.exact_tolerance


def random_instances(rng, n, k, centre_box=3.0, z=(-0.5, 1.5), scale=(0.15, 0.9)):
    c = centre_box
    means = np.stack([rng.uniform(-c, c, (n, k)), rng.uniform(-c, c, (n, k)), rng.uniform(*z, (n, k))], -1)
    scales = rng.uniform(*scale, (n, k, 3))
    rotations = rng.normal(size=(n, k, 4))
    return means, scales, rotations


def dense_from_sparse(idx, probs, n_vox):
    out = np.zeros(n_vox)
    out[idx] = probs
    return out


def quat_z(deg):
    a = math.radians(deg) / 2
    return [math.cos(a), 0.0, 0.0, math.sin(a)]


# ------------------------------------------------------------------ exact vs dense reference


@pytest.mark.parametrize("voxel", [0.4, 0.2, 0.1])
def test_exact_probabilities_within_tolerance_everywhere(voxel):
    grid = SMALL.scaled(voxel)
    rng = np.random.default_rng(int(voxel * 10))
    means, scales, rots = random_instances(rng, 3, 6, centre_box=2.5, scale=(0.1, 0.6))
    # A threshold below every p > 0 returns every voxel of the support with its p.
    idx, probs = splat_instances(means, scales, rots, grid, threshold=1e-300, return_probs=True,
                                 protocol=PROTO)
    for i in range(3):
        ref = exact_dense(means[i], scales[i], rots[i], grid)
        got = dense_from_sparse(idx[i], probs[i], grid.n_voxels)
        diff = ref - got
        assert diff.max() <= TOL and diff.min() >= -1e-9, (diff.max(), diff.min())
        assert np.all(np.diff(idx[i]) > 0)


def test_exact_voxel_set_differs_only_within_tolerance_of_threshold():
    rng = np.random.default_rng(1)
    means, scales, rots = random_instances(rng, 4, 12)
    thr = np.array([0.1, 0.3, 0.5, 0.05])
    out = splat_instances(means, scales, rots, SMALL, threshold=thr, protocol=PROTO)
    for i in range(4):
        ref = exact_dense(means[i], scales[i], rots[i], SMALL)
        got = np.zeros(SMALL.n_voxels, dtype=bool)
        got[out[i]] = True
        assert np.all(ref[got] >= thr[i])  # truncation only lowers p
        assert np.all(got[ref >= thr[i] + TOL])
        assert got.sum() > 0


def test_exact_on_the_protocol_01m_grid_sparse():
    grid = GRID.scaled(0.1)
    assert grid.shape == (800, 800, 64)
    rng = np.random.default_rng(2)
    means, scales, rots = random_instances(rng, 2, 4, centre_box=1.0, scale=(0.1, 0.4))
    means[1] += [30.0, -20.0, 0.0]
    idx, probs = splat_instances(means, scales, rots, grid, threshold=0.2, return_probs=True, protocol=PROTO)
    for i in range(2):
        xyz = np.stack(np.unravel_index(idx[i], grid.shape), -1)
        pts = np.asarray(grid.range_min) + (xyz + 0.5) * 0.1
        np.testing.assert_allclose(probs[i], exact_dense(means[i], scales[i], rots[i], grid, pts), atol=TOL)
        # Every voxel with p >= thr + tol is there: check the 8-sigma box around the means.
        lo = np.floor((means[i].min(0) - 8 * 0.4 - grid.range_min) / 0.1).astype(int)
        hi = np.ceil((means[i].max(0) + 8 * 0.4 - grid.range_min) / 0.1).astype(int)
        axes = [np.arange(a, b) for a, b in zip(lo, hi)]
        sub = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        ref = exact_dense(means[i], scales[i], rots[i], grid, np.asarray(grid.range_min) + (sub + 0.5) * 0.1)
        want = np.ravel_multi_index(sub[ref >= 0.2 + TOL].T, grid.shape)
        assert np.isin(want, idx[i]).all() and len(want) > 100


def _random_precision(rng, lo_scale=0.05, hi_scale=2.0):
    r = rotation_matrix(rng.normal(size=4))
    return r @ np.diag(rng.uniform(lo_scale, hi_scale, 3) ** -2.0) @ r.T


def test_slab_recurrence_matches_direct_exp_on_random_quadratics():
    """The exact kernel's box recurrence (_mul_box: first row along z, then blocks of lanes
    E *= Ry, Ry *= e^{-Pyy h^2} row to row) against exp(-q/2) evaluated directly, on random
    3D quadratics and boxes up to 64 x 64 voxels whose q stays below the kernel's switch to
    direct exp (_Q_RECURRENCE_MAX). Stated bound: |E - exp(-q/2)| <= 2e-12 exp(-q/2) + 1e-15:
    each multiplication adds ~1 ulp, E after j rows and k lanes carries ~(j + k)^2 / 2 ulp,
    < 8192 ulp = 1.8e-12 on a 64 x 64 box (the 1e-15: E is read back as 1 - plane)."""
    rng = np.random.default_rng(7)
    tested = 0
    while tested < 60:
        prec = _random_precision(rng)
        vs = rng.choice([0.4, 0.2, 0.1])
        ny, n = rng.integers(1, 65, 2)
        d0 = rng.normal(0, 1.0, 3)  # offset of the box corner from the mean, metres
        jj, kk = np.meshgrid(np.arange(ny), np.arange(n), indexing="ij")
        d = np.stack([np.full(jj.shape, d0[0]), d0[1] + jj * vs, d0[2] + kk * vs], -1)
        q = np.einsum("...a,ab,...b->...", d, prec, d)
        if q.max() > _k._Q_RECURRENCE_MAX:
            continue
        tested += 1
        h2 = vs * vs
        pyy, pzz, pyz = prec[1, 1], prec[2, 2], prec[1, 2]
        qj = 2 * vs * (prec[0, 1] * d0[0] + pyy * d0[1] + pyz * d0[2])
        qk = 2 * vs * (prec[0, 2] * d0[0] + pyz * d0[1] + pzz * d0[2])
        nw = (n + _k.W - 1) // _k.W * _k.W
        stride = n + _k.W - 1
        plane = np.ones(ny * stride)
        _k._mul_box(plane, 0, stride, n, ny, q[0, 0], qj, qk, pyy * h2, pzz * h2, pyz * h2, 0.0,
                    math.exp(-pzz * h2), math.exp(-pyy * h2), math.exp(-pyz * h2))
        e = 1.0 - plane.reshape(ny, stride)[:, :n]
        want = np.exp(-0.5 * q)
        err = np.abs(e - want)
        assert np.all(err <= 2e-12 * want + 1e-15), (err.max(), vs, ny, n)
        # Padding lanes (past the box, up to the vector width) contribute nothing.
        assert np.all(plane.reshape(ny, stride)[:, n:nw] == 1.0)


def test_box_recurrence_touches_only_its_box():
    """_mul_box on a plane of sentinel values: rows and lanes outside the box (before it,
    past its last lane within the vector padding, past its last row) keep their values
    exactly; an empty box (0 rows or 0 lanes) changes nothing."""
    stride, ny, n, off = 11, 3, 5, 2 * 11 + 1
    for rows, lanes in ((ny, n), (0, n), (ny, 0)):
        plane = np.full(8 * stride, 0.75)
        _k._mul_box(plane, off, stride, lanes, rows, 0.5, 0.1, -0.2, 0.05, 0.08, 0.01, 0.0,
                    math.exp(-0.08), math.exp(-0.05), math.exp(-0.01))
        touched = np.zeros(plane.shape, dtype=bool)
        for j in range(rows):
            touched[off + j * stride: off + j * stride + lanes] = True
        assert np.all(plane[~touched] == 0.75)
        assert np.all(plane[touched] < 0.75)


def test_thin_tilted_gaussian_uses_direct_exp_and_stays_within_tolerance():
    """A flat Gaussian (3 cm thick) tilted 45 degrees: q at the corners of its section's
    (y, z) box exceeds the recurrence's range (checked below), so the kernel evaluates exp
    directly there; the result is still within tolerance of the dense reference."""
    s = math.sin(math.pi / 8)
    rot = [math.cos(math.pi / 8), s, 0.0, 0.0]  # 45 degrees about x: the thin axis leans in y-z
    means, scales, rots = [[[0.2, 0.2, 0.4]]], [[[0.5, 0.5, 0.03]]], [[rot]]
    r = rotation_matrix(rot)
    cov = r @ np.diag(np.square(scales[0][0])) @ r.T
    cond = cov[1:, 1:] - np.outer(cov[1:, 0], cov[0, 1:]) / cov[0, 0]  # (y, z) | x
    half = np.sqrt(np.diag(cond) * support_qcut(1, TOL))  # the section box at the mean's x
    q_corner = max(d @ np.linalg.inv(cond) @ d for d in (half, half * [1, -1]))
    assert q_corner > _k._Q_RECURRENCE_MAX
    for voxel in (0.4, 0.1):
        grid = SMALL.scaled(voxel)
        idx, probs = splat_instances(means, scales, rots, grid, threshold=1e-300, return_probs=True,
                                     protocol=PROTO)
        diff = exact_dense(means[0], scales[0], rots[0], grid) - dense_from_sparse(idx[0], probs[0],
                                                                                     grid.n_voxels)
        assert diff.max() <= TOL and diff.min() >= -1e-9 and len(idx[0]) > 10


def test_hand_values_single_isotropic_gaussian():
    s = 0.5
    centre = [0.2, 0.2, 0.4]  # the centre of voxel (100, 100, 3)
    idx, probs = splat_instances([[centre]], [[[s, s, s]]], [[[1, 0, 0, 0]]], GRID, threshold=0.5,
                                 return_probs=True, protocol=PROTO)
    p = dict(zip(idx[0].tolist(), probs[0].tolist()))
    at = lambda x, y, z: p.get((x * 200 + y) * 16 + z)  # noqa: E731
    assert at(100, 100, 3) == pytest.approx(1.0)
    assert at(101, 100, 3) == pytest.approx(math.exp(-0.5 * (0.4 / s) ** 2))  # 0.726
    assert at(101, 101, 3) == pytest.approx(math.exp(-0.5 * 2 * (0.4 / s) ** 2))  # 0.527
    assert at(101, 101, 4) is None  # exp(-0.5 * 3 * 0.64) = 0.383 < 0.5
    assert len(idx[0]) == 1 + 6 + 12


def test_support_cut_formula():
    # Dropping K terms each below tolerance / K: q_cut = 2 ln(K / tol).
    assert support_qcut(48, 1e-3) == pytest.approx(2 * math.log(48_000))
    assert math.exp(-0.5 * support_qcut(48, 1e-3)) * 48 == pytest.approx(1e-3)


# ------------------------------------------------------------------ conventions


def extent(idx, grid):
    xyz = np.stack(np.unravel_index(idx, grid.shape), -1)
    return xyz.max(0) - xyz.min(0) + 1, xyz


def test_quaternion_rotation_90_about_z_turns_x_elongation_into_y():
    for q in (quat_z(0), quat_z(90)):
        idx = splat_instances([[[0.2, 0.2, 1.0]]], [[[1.5, 0.2, 0.2]]], [[q]], GRID, protocol=PROTO)[0]
        ext, _ = extent(idx, GRID)
        if q[3] == 0:
            assert ext[0] > 3 * ext[1]
        else:
            assert ext[1] > 3 * ext[0]


def test_exact_and_conjugate_rotations_differ_at_45_degrees():
    means, scales, rots = [[[0.2, 0.2, 1.0]]], [[[1.5, 0.2, 0.2]]], [[quat_z(45)]]
    box = [[0.2, 0.2, 1.0, 10.0, 10.0, 3.0, 0.0]]  # a large box: the gating cuts nothing
    exact = splat_instances(means, scales, rots, GRID, protocol=PROTO)[0]
    cuda = splat_instances(means, scales, rots, GRID, convention="guide-cuda", labels=[0], boxes=box,
                           protocol=PROTO)[0]

    def diagonal(idx):  # +1: along x = y, -1: along x = -y
        _, xyz = extent(idx, GRID)
        d = xyz[:, :2] - [100, 100]
        return np.sign(np.sum(d[:, 0] * d[:, 1]))

    assert diagonal(exact) == 1  # Sigma = R S^2 R^T: the x axis rotated by +45 degrees
    assert diagonal(cuda) == -1  # Sigma = R^T S^2 R: rotated by -45 degrees


def test_rotation_about_x_turns_y_elongation_into_z():
    a = math.radians(90) / 2
    q = [math.cos(a), math.sin(a), 0, 0]
    idx = splat_instances([[[0.2, 0.2, 2.2]]], [[[0.2, 1.0, 0.2]]], [[q]], GRID, protocol=PROTO)[0]
    ext, _ = extent(idx, GRID)
    assert ext[2] > 2 * ext[1]


# ------------------------------------------------------------------ edge cases


def test_empty_outside_huge_and_k1():
    nan = [np.nan] * 3
    means = np.array([[nan, nan], [[500.0, 0, 0], nan], [[0.0, 0, 1.0], nan], [[0.0, 0, 1.0], nan]])
    scales = np.array([[nan, nan], [[1.0] * 3, nan], [[1000.0] * 3, nan], [[0.3] * 3, nan]])
    rots = np.array([[[np.nan] * 4] * 2, [[1.0, 0, 0, 0], [np.nan] * 4], [[1.0, 0, 0, 0], [np.nan] * 4],
                     [[1.0, 0, 0, 0], [np.nan] * 4]])
    out = splat_instances(means, scales, rots, GRID, protocol=PROTO)
    assert len(out[0]) == 0 and out[0].dtype == np.int64  # empty instance
    assert len(out[1]) == 0  # Gaussian far outside the grid
    assert len(out[2]) == GRID.n_voxels  # huge: p ~ 1 everywhere
    # K = 1, isotropic 0.3 m: voxels with exp(-q/2) >= 0.1, i.e. |d| <= 0.3 sqrt(2 ln 10).
    d = voxel_centres(GRID) - [0.0, 0, 1.0]
    want = np.flatnonzero(np.exp(-0.5 * (d**2).sum(1) / 0.09) >= 0.1)
    np.testing.assert_array_equal(out[3], want)
    assert splat_instances(np.zeros((0, 3, 3)), np.ones((0, 3, 3)), np.ones((0, 3, 4)), GRID,
                           protocol=PROTO) == []


def test_padding_and_valid_mask_equal_the_unpadded_instance():
    rng = np.random.default_rng(3)
    means, scales, rots = random_instances(rng, 1, 5)
    base = splat_instances(means, scales, rots, SMALL, protocol=PROTO)[0]
    pm = np.concatenate([means, np.full((1, 3, 3), np.nan)], 1)
    ps = np.concatenate([scales, np.full((1, 3, 3), np.nan)], 1)
    pr = np.concatenate([rots, np.full((1, 3, 4), np.nan)], 1)
    np.testing.assert_array_equal(splat_instances(pm, ps, pr, SMALL, protocol=PROTO)[0], base)
    valid = np.array([[True] * 5 + [False] * 3])
    junk = np.nan_to_num(pm, nan=7.0), np.nan_to_num(ps, nan=-1.0), np.nan_to_num(pr, nan=0.0)
    np.testing.assert_array_equal(splat_instances(*junk, SMALL, valid=valid, protocol=PROTO)[0], base)


def test_parallel_equals_serial(monkeypatch):
    monkeypatch.setattr("guide_bench.splat.splatting._PARALLEL_MIN_VOXELS", 0)  # small input, threads anyway
    rng = np.random.default_rng(4)
    means, scales, rots = random_instances(rng, 20, 8, centre_box=30.0)
    a = splat_instances(means, scales, rots, GRID, parallel=True, protocol=PROTO)
    b = splat_instances(means, scales, rots, GRID, parallel=False, protocol=PROTO)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    means, scales, rots, labels, boxes = cuda_cases(rng, 20, 6)
    kw = dict(convention="guide-cuda", labels=labels, boxes=boxes, protocol=PROTO)
    a = splat_instances(means, scales, rots, GRID, parallel=True, **kw)
    b = splat_instances(means, scales, rots, GRID, parallel=False, **kw)
    assert sum(len(x) for x in a) > 0
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_on_threads_false_runs_a_prange_kernel_on_the_calling_thread_alone():
    """_on_threads(False, ...) runs every iteration of a prange kernel on one thread and
    restores numba's thread count afterwards, also when the kernel raises."""
    threads = numba.get_num_threads()
    ids = np.full(4096, -1, dtype=np.int64)
    _sp._on_threads(False, _thread_ids, ids)
    assert set(ids.tolist()) == {0}
    assert numba.get_num_threads() == threads
    with pytest.raises(ValueError, match="probe"):
        _sp._on_threads(False, _thread_ids_or_raise, ids)
    assert numba.get_num_threads() == threads


@numba.njit(parallel=True)
def _thread_ids(out):
    for i in numba.prange(len(out)):
        out[i] = numba.get_thread_id()


@numba.njit(parallel=True)
def _thread_ids_or_raise(out):
    if len(out) > 0:
        raise ValueError("probe")
    for i in numba.prange(len(out)):
        out[i] = numba.get_thread_id()


def test_batches_are_consecutive_ranges_within_the_budget(monkeypatch):
    """_batches: consecutive instance ranges of at most _BATCH_VOXELS region voxels (an
    instance over the budget alone in its batch); one range when everything fits."""
    monkeypatch.setattr("guide_bench.splat.splatting._BATCH_VOXELS", 10)
    sizes = np.array([5, 5, 5, 20, 1, 0, 9])
    # 5 + 5 = 10 fits; + 5 would be 15; 20 alone; 1 + 0 + 9 = 10 fits
    assert list(_sp._batches(sizes)) == [(0, 2), (2, 3), (3, 4), (4, 7)]
    assert list(_sp._batches(np.array([3, 3, 4]))) == [(0, 3)]


def test_batches_and_kept_buffers_give_the_same_sets(monkeypatch):
    """Many small batches through the kept capacity buffers (grown, reused, and released
    when over _KEEP_VOXELS) equal one batch; a stale kept buffer must not leak members."""
    rng = np.random.default_rng(7)
    means, scales, rots = random_instances(rng, 20, 8, centre_box=30.0)
    one, p_one = splat_instances(means, scales, rots, GRID, return_probs=True, protocol=PROTO)
    monkeypatch.setattr("guide_bench.splat.splatting._BATCH_VOXELS", 1)  # one instance per batch
    for keep in (10**9, 0):
        monkeypatch.setattr("guide_bench.splat.splatting._KEEP_VOXELS", keep)
        for _ in range(2):
            many, p_many = splat_instances(means, scales, rots, GRID, return_probs=True, protocol=PROTO)
            assert sum(len(x) for x in many) > 0
            for x, y, px, py in zip(one, many, p_one, p_many):
                np.testing.assert_array_equal(x, y)
                np.testing.assert_array_equal(px, py)


@pytest.mark.parametrize("kwargs, match", [
    (dict(means=np.zeros((2, 3))), "shape"),
    (dict(scales=-np.ones((1, 2, 3))), "scales must be > 0"),
    (dict(rotations=np.zeros((1, 2, 4))), "quaternion is zero"),
    (dict(means=np.array([[[np.nan, 0, 0], [0, 0, 0]]])), "partly NaN"),
    (dict(threshold=1.5), "thresholds must be in"),
    (dict(threshold=[0.1, 0.2]), "threshold must be"),
    (dict(convention="nope"), "unknown convention"),
    (dict(convention="guide-cuda"), "needs labels"),
    (dict(convention="guide-cuda", labels=[10], boxes=[[0, 0, 0, 1, 1, 1, 0]]), "detection classes"),
    (dict(convention="guide-cuda", labels=[0], boxes=[[0, 0, 0, 1, 0, 1, 0]]), "sizes"),
    (dict(tolerance=2.0), "tolerance"),
    (dict(grid="0.4"), "Grid"),
])
def test_validation_errors(kwargs, match):
    args = dict(means=np.zeros((1, 2, 3)), scales=np.ones((1, 2, 3)), rotations=np.ones((1, 2, 4)), grid=GRID,
                protocol=PROTO)
    args.update(kwargs)
    with pytest.raises((ValueError, TypeError), match=match):
        splat_instances(**args)


# ------------------------------------------------------------------ guide-cuda


def test_guide_cuda_float32_point_index_table():
    # The released config's crop is 50 x 50 x 20 cells; the kernel files crop point j under
    # int((j*0.4 - 10 + 10) / 0.4) in float32: j = 1, 3, 8 -> 0, 2, 7 on x; 2, 4 -> 1, 3 on z.
    nc, half, half_m, pts, lut = guide_cuda_geometry(GRID, PROTO)
    assert list(nc) == [50, 50, 20] and list(half) == [25, 25, 10] and list(half_m) == [10, 10, 4]
    assert lut[0, :9].tolist() == [0, 0, 2, 2, 4, 5, 6, 7, 7]
    assert lut[2, :6].tolist() == [0, 1, 1, 3, 3, 5]
    assert (lut[0, :50] == np.arange(50)).sum() == 47


def test_guide_cuda_centre_voxel_in_the_decoder_range():
    # int((c + 51.2) / 0.4) clamped to 0..255, minus 28 (x, y); int((z + 3) / 0.4) to 0..25, minus 5.
    c = np.array([[0.2, -39.9, 0.4], [-60.0, 70.0, -9.0], [-42.1, 40.3, 7.0]])
    np.testing.assert_array_equal(guide_cuda_centre_voxel(c, GRID, PROTO),
                                  [[100, 0, 3], [-28, 227, -5], [-6, 200, 20]])


def cuda_cases(rng, n, k):
    classes = PROTO.detection_classes
    labels = rng.integers(0, len(classes), n)
    lwh = {"car": (4.6, 1.9, 1.7), "bus": (11.0, 2.9, 3.5), "trailer": (14.0, 2.9, 3.9),
           "pedestrian": (0.7, 0.7, 1.8), "traffic_cone": (0.4, 0.4, 1.0)}
    boxes = np.zeros((n, 7))
    boxes[:, 0] = rng.uniform(-41, 41, n)  # some centres outside the grid
    boxes[:, 1] = rng.uniform(-41, 41, n)
    boxes[:, 2] = rng.uniform(-1.5, 4.0, n)
    boxes[:, 3:6] = [lwh.get(classes[c], (3.0, 2.0, 2.0)) for c in labels]
    boxes[:, 3:6] *= rng.uniform(0.7, 1.3, (n, 3))
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, n)
    local = rng.uniform(-0.6, 0.6, (n, k, 3)) * boxes[:, None, 3:6]
    local[0] *= 3  # means clamped to the crop
    means = boxes[:, None, :3] + local
    scales = rng.uniform(0.1, 1.2, (n, k, 3)) * np.array([1.5, 1.0, 1.0])
    return means, scales, rng.normal(size=(n, k, 4)), labels, boxes


def test_guide_cuda_equals_restated_released_rules():
    rng = np.random.default_rng(5)
    means, scales, rots, labels, boxes = cuda_cases(rng, 40, 6)
    means[3, 2:] = np.nan  # padding
    scales[3, 2:] = np.nan
    rots[3, 2:] = np.nan
    out = splat_instances(means, scales, rots, GRID, convention="guide-cuda", labels=labels, boxes=boxes,
                          protocol=PROTO)
    n_nonempty = 0
    for i in range(40):
        want = guide_cuda_restated(means[i], scales[i], rots[i], labels[i], boxes[i], GRID, PROTO)
        np.testing.assert_array_equal(out[i], want, err_msg=f"instance {i}")
        n_nonempty += len(want) > 0
    assert n_nonempty > 20


def test_guide_cuda_at_02m_equals_restated_rules_and_threshold_override():
    rng = np.random.default_rng(6)
    grid = GRID.scaled(0.2)
    means, scales, rots, labels, boxes = cuda_cases(rng, 6, 4)
    boxes[:, :2] = rng.uniform(-20, 20, (6, 2))
    means = boxes[:, None, :3] + rng.uniform(-0.5, 0.5, (6, 4, 3)) * boxes[:, None, 3:6]
    out = splat_instances(means, scales, rots, grid, threshold=0.2, convention="guide-cuda",
                          labels=labels, boxes=boxes, protocol=PROTO)
    for i in range(6):
        want = guide_cuda_restated(means[i], scales[i], rots[i], labels[i], boxes[i], grid, PROTO,
                                   threshold=0.2)
        np.testing.assert_array_equal(out[i], want)


def test_guide_cuda_fill_box_for_large_vehicles():
    # A bus whose Gaussian is far too small to reach the threshold anywhere still gets the
    # voxels of its box scaled by 0.8; a car does not.
    box = np.array([[0.2, 0.2, 1.0, 10.0, 2.8, 3.2, 0.0]] * 2)
    labels = np.array([PROTO.detection_classes.index("bus"), PROTO.detection_classes.index("car")])
    tiny = np.full((2, 1, 3), 0.01)
    means = box[:, None, :3] + 0.13
    out = splat_instances(means, tiny, np.tile([1.0, 0, 0, 0], (2, 1, 1)), GRID, convention="guide-cuda",
                          labels=labels, boxes=box, protocol=PROTO)
    # 0.8 box: x in [-3.8, 4.2] -> voxels floor(36.2/.4)=90 .. ceil(44.2/.4)=111 (excl.): 21,
    # y in [-0.92, 1.32] -> 97 .. 104: 7, z in [-0.28, 2.28] -> 1 .. 9: 8.
    assert len(out[0]) == 21 * 7 * 8
    assert len(out[1]) == 0
