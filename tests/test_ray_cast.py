"""The numba ray caster: hand-built rays with distances worked out here, and identical hits and
distances to the plain numpy reference on random and real grids."""

from pathlib import Path

import numpy as np
import pytest

from benchmarks.reference.ray import reference_cast
from metrics.ray_cast import cast_rays, lidar_end_points, lidar_rays, ray_endpoints, to_voxel_units

SHAPE = (200, 200, 16)
LO = (-40.0, -40.0, -1.0)
VS = 0.4
F = np.float32
REAL = Path(__file__).parent / "data" / "occ3d_real_frame" / "labels.npz"


def flat(x, y, z):
    return (x * SHAPE[1] + y) * SHAPE[2] + z


def metres(vox_units):
    """The float32 distance the caster returns for a walk parameter (voxel units)."""
    return F(F(vox_units) * F(VS))


def cast1(occ, origin, direction):
    o = np.array([origin], F)
    e = (np.asarray(origin, np.float64) + np.asarray(direction, np.float64)).astype(F)[None, None]
    d, v = cast_rays([occ], SHAPE, o, e, VS)
    return d[0, 0], int(v[0, 0])


def test_lidar_rays():
    r = lidar_rays()
    assert r.shape == (39 * 360, 3) and r.dtype == np.float32
    pitch = np.arcsin(r[::360, 2].astype(np.float64))
    assert np.allclose(pitch[:10], [-(np.pi / 2 - np.arctan(k + 1)) for k in range(10)], atol=1e-6)
    gap = pitch[9] - pitch[8]
    assert np.allclose(np.diff(pitch[9:]), gap, atol=1e-6) and pitch[-2] < 0.21 <= pitch[-1] + 1e-6
    assert np.allclose(np.degrees(pitch[[0, -1]]), [-45.0, 12.55], atol=0.01)
    assert np.allclose(np.linalg.norm(r, axis=1), 1, atol=1e-6)


def test_voxel_units_of_the_lidar_origin():
    # The current frame's lidar origin (0.986, 0, 1.84) sits exactly on a voxel face in y.
    v = to_voxel_units(np.array([[0.986, 0.0, 1.840]]), LO, VS)[0]
    assert v[1] == F(100.0)
    assert v[0] == F((0.986 + 40.0) / np.float64(F(0.4)))


def test_single_wall_along_x():
    occ = np.zeros(SHAPE, np.uint8)
    occ[150, :, :] = 1
    d, v = cast1(occ, (100.5, 100.5, 8.5), (1, 0, 0))
    assert d == metres(151 - 100.5) and v == flat(150, 100, 8)  # the wall's far face
    d, v = cast1(occ, (100.5, 100.5, 8.5), (-1, 0, 0))  # away from it: the grid exit at x = 0
    assert d == metres(100.5) and v == flat(0, 100, 8)


def test_origin_on_a_face_and_in_an_occupied_voxel():
    occ = np.zeros(SHAPE, np.uint8)
    occ[100, 100, 8] = 1
    assert cast1(occ, (100.25, 100.0, 8.5), (0, 1, 0)) == (metres(1.0), flat(100, 100, 8))
    # y = 100.0 starts in voxel 100, so going -y it is left after a zero-length step
    assert cast1(occ, (100.25, 100.0, 8.5), (0, -1, 0)) == (metres(0.0), flat(100, 100, 8))


def test_ray_through_voxel_corners_visits_the_zero_length_neighbour():
    # Along the diagonal from a voxel corner, tx == ty at every corner: y steps first (then x
    # at zero length), so (x, y + 1) is visited and (x + 1, y) is not.
    for occupied, want in (((50, 51, 8), 1.0), ((51, 50, 8), None)):
        occ = np.zeros(SHAPE, np.uint8)
        occ[occupied] = 1
        d, v = cast1(occ, (50.0, 50.0, 8.5), (1, 1, 0))
        t = np.sqrt(2.0)  # corner (51, 51) is at parameter sqrt(2)
        if want is None:
            assert v != flat(*occupied)
        else:
            assert v == flat(*occupied) and d == metres(t)
    # in z too: z before y before x on a three-way tie
    occ = np.zeros(SHAPE, np.uint8)
    occ[10, 10, 9] = 1
    d, v = cast1(occ, (10.0, 10.0, 8.0), (1, 1, 1))
    assert v == flat(10, 10, 9) and d == metres(np.sqrt(3.0))


def test_ray_that_misses_and_ray_that_never_enters():
    occ = np.zeros(SHAPE, np.uint8)
    assert cast1(occ, (100.5, 100.5, 8.5), (0, 0, 1)) == (metres(7.5), flat(100, 100, 15))
    assert cast1(occ, (100.5, 100.5, 20.5), (0, 0, 1)) == (metres(-1.0), 0)  # above the grid, going up


def test_origin_truncated_toward_zero():
    occ = np.zeros(SHAPE, np.uint8)
    occ[0, 100, 8] = 1
    # x = -0.5 is outside, but int(-0.5) = 0: the walk starts "in" voxel 0 and leaves it at x = 1
    assert cast1(occ, (-0.5, 100.5, 8.5), (1, 0, 0)) == (metres(1.5), flat(0, 100, 8))


def test_step_limit():
    # From x = -899.5 (voxel int() = -899) the walk enters at step 899; steps 899..1000 visit
    # x = 0..101, whose last exit is at parameter 1.5 + 1000.
    for wall, want in ((101, flat(101, 100, 8)), (102, flat(101, 100, 8))):
        occ = np.zeros(SHAPE, np.uint8)
        occ[wall, :, :] = 1
        assert cast1(occ, (-899.5, 100.5, 8.5), (1, 0, 0)) == (metres(1001.5), want)


def random_rays(rng, n_origins, n_rays):
    origins = rng.uniform([-5, -5, -3], [205, 205, 19], (n_origins, 3))
    origins[: n_origins // 2] = np.round(origins[: n_origins // 2])  # on voxel corners and faces
    dirs = rng.normal(size=(n_rays, 3))
    special = np.array([[1, 0, 0], [0, -1, 0], [0, 0, 1], [1, 1, 0], [-1, 1, 1], [1, -1, -1], [0, 1, 1]],
                       float)  # along axes and through edges and corners
    dirs[: len(special)] = special
    dirs = (dirs / np.linalg.norm(dirs, axis=1, keepdims=True)).astype(F)
    o = origins.astype(F)
    e = (o[:, None, :].astype(np.float64) + dirs[None].astype(np.float64) * rng.choice([1.0, 3.0])).astype(F)
    return o, e


@pytest.mark.parametrize("seed,density", [(0, 0.002), (1, 0.03), (2, 0.3)])
def test_equals_numpy_reference_on_random_grids(seed, density):
    rng = np.random.default_rng(seed)
    a = (rng.random(SHAPE) < density).astype(np.uint8)
    b = (rng.random(SHAPE) < density / 3).astype(np.uint8)
    o, e = random_rays(rng, 12, 300)
    d, v = cast_rays([a, b], SHAPE, o, e, VS)
    for k, g in enumerate((a, b)):
        rd, rv = reference_cast(g, SHAPE, o, e, VS)
        assert np.array_equal(v[k], rv) and np.array_equal(d[k], rd)
    d1, v1 = cast_rays([b], SHAPE, o, e, VS)  # one grid alone: the same as in the pair
    assert np.array_equal(d1[0], d[1]) and np.array_equal(v1[0], v[1])
    ds, vs = cast_rays([a, b], SHAPE, o, e, VS, parallel=False)  # the calling-thread kernel
    assert np.array_equal(ds, d) and np.array_equal(vs, v)


def test_lidar_end_points_equal_the_two_step_conversion():
    rng = np.random.default_rng(3)
    origins = np.concatenate([[[0.986, 0.0, 1.84]], rng.uniform(-39, 39, (7, 3))])
    want = to_voxel_units(ray_endpoints(origins, lidar_rays()), LO, VS)
    assert np.array_equal(lidar_end_points(origins, lidar_rays(), LO, VS), want)


def test_equals_numpy_reference_on_the_real_frame():
    sem = np.load(REAL)["semantics"]
    origins = np.array([[0.986, 0.0, 1.840], [12.3, -7.9, 2.1], [-35.0, 30.0, 1.5]])
    rays = lidar_rays()[::3]
    o = to_voxel_units(origins, LO, VS)
    e = to_voxel_units(ray_endpoints(origins, rays), LO, VS)
    d, v = cast_rays([sem != 17], SHAPE, o, e, VS)
    rd, rv = reference_cast((sem != 17).astype(np.uint8), SHAPE, o, e, VS)
    assert np.array_equal(v[0], rv) and np.array_equal(d[0], rd)
    hit = sem.reshape(-1)[v[0]] != 17
    assert 0.3 < hit.mean() < 1.0  # the frame stops most rays, the sky rays leave it


def test_bad_input():
    occ = np.zeros(SHAPE, np.uint8)
    o = np.zeros((1, 3), F)
    with pytest.raises(ValueError, match="zero length"):
        cast_rays([occ], SHAPE, o, o[:, None, :], VS)
    with pytest.raises(ValueError, match="voxels"):
        cast_rays([occ[:10]], SHAPE, o, o[:, None, :] + 1, VS)
    with pytest.raises(ValueError, match="not finite"):
        cast_rays([occ], SHAPE, o + np.nan, o[:, None, :] + 1, VS)
    with pytest.raises(ValueError, match="each dimension"):  # the walk's packed face counters
        cast_rays([np.zeros(40000, np.uint8)], (40000, 1, 1), o, o[:, None, :] + 1, VS)


def test_equals_numpy_reference_on_exact_ties():
    # Origins on voxel corners, edges and faces, directions of small integer ratios: the walk
    # meets many exact ties of its step parameters, also where it crosses free 8^3 blocks at once.
    rng = np.random.default_rng(7)
    occ = (rng.random(SHAPE) < 0.001).astype(np.uint8)
    occ[:, :, 0] = 1  # a floor
    o = np.stack([rng.integers(0, 200, 40), rng.integers(0, 200, 40), rng.integers(1, 16, 40)], 1)
    o = (o + rng.choice([0.0, 0.5], (40, 3))).astype(F)
    ints = np.array([(a, b, c) for a in (-2, -1, 0, 1, 2) for b in (-2, -1, 0, 1, 2) for c in (-1, 0, 1)
                     if (a, b, c) != (0, 0, 0)], np.float64)
    e = (o[:, None, :].astype(np.float64) + ints[None]).astype(F)
    d, v = cast_rays([occ], SHAPE, o, e, VS)
    rd, rv = reference_cast(occ, SHAPE, o, e, VS)
    assert np.array_equal(v[0], rv) and np.array_equal(d[0], rd)


def test_three_grids_walk_as_a_pair_and_a_single():
    # The walker follows two grids at a time; a third is walked on its own. Every grid's
    # result equals the reference's, on the calling thread and on numba's threads.
    rng = np.random.default_rng(5)
    grids = [(rng.random(SHAPE) < d).astype(np.uint8) for d in (0.01, 0.003, 0.05)]
    o, e = random_rays(rng, 5, 333)  # 333 rays an origin: the lanes' last refill is partial
    for parallel in (True, False):
        d, v = cast_rays(grids, SHAPE, o, e, VS, parallel=parallel)
        assert d.shape == v.shape == (3, 5 * 333)
        for k, g in enumerate(grids):
            rd, rv = reference_cast(g, SHAPE, o, e, VS)
            assert np.array_equal(v[k], rv) and np.array_equal(d[k], rd)
