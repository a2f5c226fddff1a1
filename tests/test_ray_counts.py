"""The numba count kernels of metrics.ray against the plain numpy references
(benchmarks/reference/ray.py) on random rays: identical counts, including ids beyond the
lookup-table range, labels outside the classes and empty samples."""

import numpy as np
import pytest

from benchmarks.reference import ray as ref
from metrics import ray_kernels
from metrics.ray import (
    MIN_SEGMENT_RAYS,
    RayConfig,
    SampleRays,
    cast_sample,
    pq_counts,
    relabel_gt_segments,
    sample_counts,
)

OCC3D = ("others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
         "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain",
         "manmade", "vegetation", "free")
CFG = RayConfig(class_names=OCC3D)
FREE = CFG.free


def random_rays(rng, n, n_ids, big_ids=False):
    """Kept rays where most ids carry one class and most predictions agree, so that segments
    overlap and some pairs match, with mixed ids, stray labels and far misses mixed in."""
    id_class = rng.choice([1, 4, 4, 7, 10, 11, 15], n_ids)
    gi = rng.integers(0, n_ids, n)
    g = np.where(rng.random(n) < 0.9, id_class[gi], rng.choice([4, 7, 11, FREE], n))
    p = np.where(rng.random(n) < 0.85, g, rng.choice([4, 7, 11, FREE], n))
    pi = np.where(rng.random(n) < 0.85, gi, rng.integers(-2, n_ids, n))
    if big_ids:
        gi, pi = gi * 9_000_001, pi * 7_000_003
    gd = rng.uniform(0, 40, n).astype(np.float32)
    pd = np.where(rng.random(n) < 0.8, gd + rng.normal(0, 1.2, n), rng.uniform(0, 40, n)).astype(np.float32)
    return g.astype(np.int64), p.astype(np.int64), gi.astype(np.int64), pi.astype(np.int64), gd, pd


@pytest.mark.parametrize("seed,n,n_ids,big", [(0, 5000, 6, False), (1, 20000, 40, False), (2, 3000, 5, True),
                                              (3, 0, 3, False), (4, 15, 2, False)])
def test_counts_equal_the_numpy_reference(seed, n, n_ids, big):
    rng = np.random.default_rng(seed)
    g, p, gi, pi, gd, pd = random_rays(rng, n, n_ids, big)
    l1 = ray_kernels.l1_errors(gd, pd)
    assert np.array_equal(l1, np.abs(pd - gd))
    got = sample_counts(CFG, SampleRays(g, p, gd, pd, gi, pi, n_cast=n))
    want = ref.reference_iou_counts(g, p, l1, CFG.thresholds, len(OCC3D))
    for a, b in zip((got.gt_cnt, got.pred_cnt, got.tp), want):
        assert np.array_equal(a, b)
    assert np.array_equal(relabel_gt_segments(CFG, g, gi), ref.reference_gt_segments(CFG.things, g, gi))
    want_pq = ref.reference_pq_counts(CFG.things, FREE, CFG.thresholds, MIN_SEGMENT_RAYS, g, gi, p, pi, l1)
    for a, b in zip(got.pq, want_pq):
        assert np.array_equal(a, b)
    if n > 1000:
        assert got.pq[0].sum() > 0 and got.pq[2].sum() > 0 and got.pq[3].sum() > 0  # TPs, FPs and FNs


def test_thresholds_compare_in_float32():
    # f32(0.7) = 0.69999999: below 0.7 in float64, not below f32(0.7); numpy compares a float32
    # array with a Python float in float32, and so does the released code
    cfg = RayConfig(class_names=OCC3D, thresholds=(0.7,))
    e = np.float32(0.7)
    assert np.float64(e) < 0.7
    rays = SampleRays(np.array([4]), np.array([4]), np.array([0.0], np.float32), np.array([e], np.float32))
    assert sample_counts(cfg, rays).tp[0, 4] == 0
    assert not (np.array([e]) < 0.7)[0]


def test_labels_outside_the_classes_and_pure_instances():
    g = np.array([4, 4, 40, 10, 10, 4])
    ids = np.array([3, 3, 3, 5, 5, 0])
    # id 3 carries car and a label outside the classes: not pure; id 5 all truck: its own segment
    assert list(relabel_gt_segments(CFG, g, ids)) == [0, 0, 0, 5, 5, 0]
    with pytest.raises(ValueError, match=">= 0"):
        pq_counts(CFG, g, np.array([1, -1, 0, 0, 0, 0]), g, ids, np.zeros(6, np.float32))


def test_kept_rays_equal_the_numpy_gather():
    rng = np.random.default_rng(5)
    shape = CFG.shape
    gt = rng.choice([4, 11, FREE, FREE], shape).astype(np.uint8)
    pred = rng.choice([4, 11, FREE], shape).astype(np.uint8)
    gi = rng.integers(0, 9, shape).astype(np.uint16)
    pi = rng.integers(-1, 9, shape).astype(np.int16)
    origins = np.array([[0.5, 0.3, 1.8], [-7.0, 4.0, 1.9]])
    for a, b in ((gi, pi), (gi, None), (None, pi), (None, None)):
        got = cast_sample(CFG, origins, gt, pred, a, b)
        full = cast_sample(CFG, origins, gt, pred, gi, pi)
        assert len(got.gt_label) > 1000
        for name in ("gt_label", "pred_label", "gt_dist", "pred_dist", "gt_voxel"):
            assert np.array_equal(getattr(got, name), getattr(full, name))
        assert (got.gt_inst is None) == (a is None) and (got.pred_inst is None) == (b is None)
    from metrics.ray_cast import cast_rays, lidar_end_points, lidar_rays, to_voxel_units

    ov = to_voxel_units(origins, CFG.range_min, CFG.voxel_size)
    ev = lidar_end_points(origins, lidar_rays(), CFG.range_min, CFG.voxel_size)
    dist, vox = cast_rays([gt != FREE, pred != FREE], shape, ov, ev, CFG.voxel_size)
    want = ref.reference_kept_rays(gt, pred, gi, pi, vox, dist, FREE)
    got = (full.gt_label, full.pred_label, full.gt_dist, full.pred_dist, full.gt_inst, full.pred_inst,
           full.gt_voxel)
    assert len(got) == len(want)
    for a, b in zip(got, want):
        assert np.array_equal(a, b)


def test_pq_counts_with_more_pairs_than_the_tables_hold():
    # One class with 1100 GT and 1000 predicted instances: 1.1 M (GT, predicted) pairs, beyond
    # the table path's 2^20, so the sorting path counts them; both equal the reference.
    rng = np.random.default_rng(11)
    n = 1100
    g = np.full(n, 4, np.int64)  # car
    gi = np.arange(1, n + 1, dtype=np.int64)
    pi = np.concatenate([np.arange(1000), rng.integers(0, 1000, n - 1000)]).astype(np.int64)
    pi[:20] = -1  # rays without a predicted instance
    gd = rng.uniform(0, 40, n).astype(np.float32)
    l1 = ray_kernels.l1_errors(gd, gd + rng.normal(0, 1, n).astype(np.float32))
    got = pq_counts(CFG, g, gi, g, pi, l1)
    want = ref.reference_pq_counts(CFG.things, FREE, CFG.thresholds, MIN_SEGMENT_RAYS, g, gi, g, pi, l1)
    for a, b in zip(got, want):
        assert np.array_equal(a, b)
    assert len(np.unique(gi)) * len(np.unique(pi[pi >= 0])) > ray_kernels.TABLE  # the sorting path
    assert got[0].sum() > 0  # a predicted instance on one ray matches its ray's GT instance
