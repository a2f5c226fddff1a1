"""RayIoU and RayPQ on hand-built grids with one ray per origin (directions along +x), the
numbers worked out here; GT copies score 1; shards merge to the numbers of one pass."""

from pathlib import Path

import numpy as np
import pytest

from metrics.ray import RayConfig, RayStats, cast_sample, compute, relabel_gt_segments
from metrics.ray_cast import lidar_rays

OCC3D = ("others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
         "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain",
         "manmade", "vegetation", "free")
CFG = RayConfig(class_names=OCC3D)
C = {n: i for i, n in enumerate(OCC3D)}
FREE, CAR, TRUCK, BARRIER, MANMADE = C["free"], C["car"], C["truck"], C["barrier"], C["manmade"]
SHAPE = CFG.shape
F = np.float32
VOX = np.float64(F(0.4))
PLUS_X = np.array([[1.0, 0.0, 0.0]], F)
REAL = Path(__file__).parent / "data" / "occ3d_real_frame" / "labels.npz"


def origin(vx, vy, vz):
    """Ego-frame metres whose voxel units are exactly (vx, vy, vz)."""
    return np.array([-40.0 + vx * VOX, -40.0 + vy * VOX, -1.0 + vz * VOX])


def rows(ys, z=8):
    """One origin per y row at x = 100.5, each casting one ray along +x."""
    return np.stack([origin(100.5, y + 0.5, z + 0.5) for y in ys])


def grid(fill=FREE):
    return np.full(SHAPE, fill, np.uint8)


def metres(t):
    return F(F(t) * F(0.4))


def run(pairs, rays=PLUS_X):
    """pairs: [(origins, gt_sem, pred_sem, gt_inst, pred_inst)] -> compute() of their sum."""
    st = RayStats(CFG)
    for k, (o, gs, ps, gi, pi) in enumerate(pairs):
        st.add(cast_sample(CFG, o, gs, ps, gi, pi, rays=rays), len(o), f"s{k}")
    return compute(st), st


def test_origin_helper_is_exact():
    from metrics.ray_cast import to_voxel_units

    got = to_voxel_units(rows([3, 7]), CFG.range_min, 0.4)
    assert np.array_equal(got, [[100.5, 3.5, 8.5], [100.5, 7.5, 8.5]])


def test_single_wall_rayiou():
    gt = grid()
    gt[150] = MANMADE
    near, far = grid(), grid()
    near[152] = MANMADE  # 2 voxels = 0.8 m behind the GT wall
    far[153] = MANMADE  # 1.2 m behind
    r = cast_sample(CFG, rows([100]), gt, near, rays=PLUS_X)
    assert r.gt_dist[0] == metres(151 - 100.5) and r.pred_dist[0] == metres(153 - 100.5)
    res, _ = run([(rows([100]), gt, near, None, None)])
    assert res["RayIoU_per_class"]["manmade"] == {"1": 1.0, "2": 1.0, "4": 1.0}
    assert res["RayIoU"] == 1.0  # every other class is 0 / 0: NaN, left out
    assert np.isnan(res["RayIoU_per_class"]["car"]["1"])
    res, _ = run([(rows([100]), gt, far, None, None)])
    l1 = abs(metres(153.0 + 1 - 100.5) - metres(151 - 100.5))
    assert 1.0 < l1 < 2.0
    # @1: tp 0, IoU 0 / (1 + 1 - 0); @2, @4: 1 / (1 + 1 - 1)
    assert res["RayIoU_per_class"]["manmade"] == {"1": 0.0, "2": 1.0, "4": 1.0}
    assert res["RayIoU"] == pytest.approx(2 / 3) and res["RayIoU@1"] == 0.0


def test_rays_that_miss():
    gt, pred = grid(), grid()
    gt[150, 100] = MANMADE  # only the row y = 100 has GT; the row y = 50 misses it
    pred[150, :] = MANMADE
    res, st = run([(rows([100, 50]), gt, pred, None, None)])
    assert st.n_cast == 2 and st.n_rays == 1  # the GT-free ray is dropped: its predicted hit is not an FP
    assert res["RayIoU"] == 1.0 and res["ray_counts"]["manmade"]["pred"] == 1
    res, _ = run([(rows([100]), gt, grid(), None, None)])  # prediction empty: a miss, IoU 0 / (1 + 0 - 0)
    assert res["RayIoU_per_class"]["manmade"]["4"] == 0.0 and res["RayIoU"] == 0.0


def split_car(n_a, n_b, pred_ids=None):
    """A car slab at x = 150 over y rows 0 .. n_a + n_b - 1, GT split by a box face into
    instance 3 (first n_a rows) and 4; the prediction is the same voxels as one instance 7."""
    ys = list(range(n_a + n_b))
    gs, gi = grid(), np.zeros(SHAPE, np.uint8)
    gs[150, : n_a + n_b] = CAR
    gi[150, :n_a], gi[150, n_a: n_a + n_b] = 3, 4
    pi = np.zeros(SHAPE, np.int16)
    pi[150, : n_a + n_b] = 7 if pred_ids is None else pred_ids
    return rows(ys), gs, gs.copy(), gi, pi


def car_pq(res):
    return res["RayPQ_per_class"]["car"]["1"]


def test_thing_split_by_a_box_face():
    # 11 + 9 rays: IoU(A, P) = 11 / (11 + 20 - 11) = 0.55 > 0.5, a TP; B has 9 rays (< 10): no FN
    res, _ = run([split_car(11, 9)])
    pq = car_pq(res)
    assert (pq["TP"], pq["FP"], pq["FN"]) == (1, 0, 0)
    assert pq["SQ"] == pytest.approx(0.55) and pq["RQ"] == 1.0 and pq["PQ"] == pytest.approx(0.55)
    # 10 + 10: IoU 10 / 20 = 0.5 is not > 0.5; both GT halves (10 rays) are FNs, the prediction an FP
    pq = car_pq(run([split_car(10, 10)])[0])
    assert (pq["TP"], pq["FP"], pq["FN"]) == (0, 1, 2) and pq["PQ"] == 0.0 and pq["SQ"] == 0.0
    # 12 + 10: A matches (12 / 22); B with 10 rays counts as an FN: RQ = 1 / (1 + 0 + 1 / 2)
    res, _ = run([split_car(12, 10)])
    pq = car_pq(res)
    assert (pq["TP"], pq["FP"], pq["FN"]) == (1, 0, 1)
    assert pq["PQ"] == pytest.approx(12 / 22 * (1 / 1.5))
    # every threshold agrees (l1 = 0), other classes have nothing: RayPQ = car's PQ
    assert res["RayPQ"] == pytest.approx(12 / 22 / 1.5) and res["RayPQ@4"] == res["RayPQ@1"]


def test_segment_with_9_vs_10_rays():
    # An unmatched predicted segment counts as an FP only from 10 rays on.
    for n, fp in ((9, 0), (10, 1)):
        o, gs, ps, gi, pi = split_car(20, 0)  # GT: one car instance of 20 rays
        ps[150, 20: 20 + n] = CAR  # predicted car rays where the GT is a wall
        gs[150, 20: 20 + n] = MANMADE
        pi[150, 20: 20 + n] = 8
        o = rows(range(20 + n))
        pq = car_pq(run([(o, gs, ps, gi, pi)])[0])
        assert (pq["TP"], pq["FP"], pq["FN"]) == (1, fp, 0)
        assert pq["PQ"] == pytest.approx(1.0 / (1 + fp / 2))  # the instance IoU is 20 / 20


def test_class_without_gt():
    # Truck predicted (12 rays) where the GT is car: truck has no GT. RayIoU truck = 0 / (0 + 12 - 0);
    # RayPQ truck: one FP, PQ 0 (not NaN). With 9 rays there is nothing to count: NaN, left out.
    for n, want_pq in ((12, 0.0), (9, None)):
        o, gs, ps, gi, pi = split_car(n, 0)
        ps[150, :n] = TRUCK
        res, _ = run([(o, gs, ps, gi, pi)])
        assert res["RayIoU_per_class"]["truck"]["2"] == 0.0 and res["RayIoU_per_class"]["car"]["2"] == 0.0
        truck = res["RayPQ_per_class"]["truck"]["2"]
        if want_pq is None:
            assert np.isnan(truck["PQ"])
        else:
            assert truck["PQ"] == want_pq and truck["FP"] == 1
        assert np.isnan(res["RayPQ_per_class"]["bus"]["2"]["PQ"])  # neither predicted nor in the GT
        car = res["RayPQ_per_class"]["car"]["2"]
        assert (car["TP"], car["FN"]) == (0, 1 if n >= 10 else 0)


def test_non_thing_classes_are_one_segment_per_sample():
    # Two barrier boxes (GT ids 3 and 4, 10 rays each) are one GT segment: a prediction of one
    # id over both matches it with IoU 1. The same layout as cars is two segments: IoU 0.5 each.
    for cls, want_tp in ((BARRIER, 1), (CAR, 0)):
        o, gs, ps, gi, pi = split_car(10, 10)
        gs[gs == CAR] = cls
        ps[ps == CAR] = cls
        res, _ = run([(o, gs, ps, gi, pi)])
        pq = res["RayPQ_per_class"][OCC3D[cls]]["1"]
        assert pq["TP"] == want_tp and (pq["PQ"] == 1.0 if want_tp else pq["PQ"] == 0.0)


def test_mixed_class_instance_joins_the_pseudo_segment():
    labels = np.array([CAR, CAR, TRUCK, CAR, MANMADE])
    inst = np.array([5, 5, 5, 0, 9])
    assert list(relabel_gt_segments(CFG, labels, inst)) == [0, 0, 0, 0, 0]  # 5 mixes car and truck
    assert list(relabel_gt_segments(CFG, np.array([CAR, CAR, CAR]), np.array([5, 5, 0]))) == [5, 5, 0]


def test_gt_copy_scores_one_on_the_real_frame():
    sem = np.load(REAL)["semantics"]
    x = np.arange(SHAPE[0])[:, None, None]
    # things split into two instances at x = 100; every other class one id (as RayPQ's GT sees them)
    split = CFG.things[sem] & (x >= 100)
    inst = np.where(sem != FREE, sem.astype(np.int64) * 2 + split + 1, 0).astype(np.uint8)
    o = np.array([[0.986, 0.0, 1.840], [8.0, -3.0, 1.9]])
    res, st = run([(o, sem, sem, inst, inst)], rays=lidar_rays()[::2])
    assert st.n_rays > 1000
    assert res["RayIoU"] == 1.0 and res["RayPQ"] == 1.0
    present = [c for c, d in res["ray_counts"].items() if d["gt"]]
    assert len(present) >= 6 and all(res["RayIoU_per_class"][c]["1"] == 1.0 for c in present)


def test_shards_merge_to_one_pass():
    rng = np.random.default_rng(0)
    sem = np.load(REAL)["semantics"]
    samples = []
    for k in range(4):
        pred = np.roll(sem, k - 1, axis=k % 2).copy()
        pred[rng.random(SHAPE) < 0.1] = FREE
        gi = np.where(sem != FREE, sem + 1, 0).astype(np.uint8)
        samples.append((np.array([[0.986, 0.0, 1.84], [k * 3.0, 1.0, 1.8]]), sem, pred, gi,
                        np.where(pred != FREE, pred + 1, 0)))
    rays = lidar_rays()[::5]
    whole, _ = run(samples, rays)
    a, b = RayStats(CFG), RayStats(CFG)
    for k, (o, gs, ps, gi, pi) in enumerate(samples):
        (a if k % 2 else b).add(cast_sample(CFG, o, gs, ps, gi, pi, rays=rays), len(o), f"s{k}")
    merged = compute(a.merge(b))
    assert _same(merged, whole)
    assert 0 < whole["RayIoU"] < 1 and 0 < whole["RayPQ"] < 1
    with pytest.raises(ValueError, match="overlap"):
        a.merge(a)


def _same(x, y):
    if isinstance(x, dict):
        assert x.keys() == y.keys()
        return all(_same(x[k], y[k]) for k in x)
    if isinstance(x, float) and np.isnan(x):
        assert np.isnan(y)
        return True
    assert x == y or x == pytest.approx(y, rel=1e-12), (x, y)
    return True


def test_bad_origins_and_rays():
    sem = np.full(CFG.shape, CFG.free, np.uint8)
    for origin in ([np.nan, 0.0, 1.8], [2e4, 0.0, 1.8]):  # the lidar rays: only the origins are checked
        with pytest.raises(ValueError, match="finite and within"):
            cast_sample(CFG, np.array([origin]), sem, sem)
    rays = np.array([[1, 0, 0], [0, 0, 0]], np.float32)  # given rays are checked in full
    with pytest.raises(ValueError, match="zero length"):
        cast_sample(CFG, np.array([[0.5, 0.5, 1.8]]), sem, sem, rays=rays)
    got = cast_sample(CFG, np.array([[0.5, 0.5, 1.8]]), sem, sem, rays=rays[:1])
    assert got.n_cast == 1 and len(got.gt_label) == 0  # all free: the ray is dropped
