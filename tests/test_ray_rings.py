"""RayIoU per BEV distance ring of the rays' GT hits: hand-built rays whose ring numbers are
worked out here, random samples against a loop over the kept rays, rings that partition the
whole, shards that merge to one pass, the same rings as the semantic metrics', and the
results frame and report table of a summary with rings."""

import math

import numpy as np
import pytest

from guide_bench import results
from guide_bench.core.protocol import load_protocol
from metrics.ray import RayConfig, RayStats, cast_sample, compute, ray_rings
from metrics.ray_cast import lidar_rays
from metrics.ray_eval import ray_config
from metrics.schema import SCHEMA_VERSION, SUMMARY_SCHEMA
from reports import tables

OCC3D = ("others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
         "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain",
         "manmade", "vegetation", "free")
CFG = RayConfig(class_names=OCC3D)
C = {n: i for i, n in enumerate(OCC3D)}
FREE, CAR, MANMADE, VEG = C["free"], C["car"], C["manmade"], C["vegetation"]
VOX = np.float64(np.float32(0.4))
PLUS_X = np.array([[1.0, 0.0, 0.0]], np.float32)
RING_COUNTS = ("ring_rays", "ring_gt_cnt", "ring_pred_cnt", "ring_tp")


def origin(vx, vy, vz=8.5):
    """Ego-frame metres whose voxel units are exactly (vx, vy, vz)."""
    return np.array([-40.0 + vx * VOX, -40.0 + vy * VOX, -1.0 + vz * VOX])


def grid():
    return np.full(CFG.shape, FREE, np.uint8)


def rings_of(res):
    return {tuple(b["range_m"]): b for b in res["RayIoU_per_distance_bin"]}


def test_hand_built_rings():
    # One ray along +x per row y, at z = 8. Voxel centres: x = -40 + 0.4 (i + 0.5), so x = 120
    # is 8.2 m, x = 150 is 20.2 m; row y = 100 is 0.2 m, y = 10 is -35.8 m.
    gt, pred = grid(), grid()
    o = [origin(25.5, 100.5)]  # 29.8 m behind the ego: the ring is the hit's distance from the ego
    gt[120, 100] = pred[120, 100] = MANMADE  # ring 0-20 (8.2 m); hit exactly
    for y in (101, 102, 103):  # ring 20-30 (20.2 to 20.3 m)
        o.append(origin(100.5, y + 0.5))
        gt[150, y] = CAR
    pred[150, 101] = CAR  # hit exactly
    pred[153, 102] = CAR  # 1.2 m too far: a TP at 2 and 4 m, not at 1 m
    pred[150, 103] = MANMADE  # the wrong class
    o.append(origin(100.5, 10.5))
    gt[150, 10] = VEG  # ring >= 40 (hypot(20.2, 35.8) = 41.1 m); predicted nothing
    o.append(origin(100.5, 50.5))
    pred[150, 50] = CAR  # GT free along this row: the ray is dropped
    st = RayStats(CFG)
    st.add(cast_sample(CFG, np.stack(o), gt, pred, rays=PLUS_X), len(o), "s")
    res = compute(st)
    rings = rings_of(res)
    assert list(rings) == [(0.0, 20.0), (20.0, 30.0), (30.0, 40.0), (40.0, None)]
    assert [b["n_rays"] for b in rings.values()] == [1, 3, 0, 1] and res["n_rays_kept"] == 5
    # 0-20 m: manmade gt 1, pred 1, tp 1 at every threshold
    assert {k: v for k, v in rings[0.0, 20.0].items() if k.startswith("RayIoU")} == {
        "RayIoU": 1.0, "RayIoU@1": 1.0, "RayIoU@2": 1.0, "RayIoU@4": 1.0}
    # 20-30 m: car gt 3, pred 2, tp 1 / 2 / 2 -> IoU 1/4, 2/3, 2/3; manmade gt 0, pred 1 -> 0
    r = rings[20.0, 30.0]
    assert r["RayIoU@1"] == pytest.approx((1 / 4 + 0) / 2)
    assert r["RayIoU@2"] == pytest.approx((2 / 3 + 0) / 2) and r["RayIoU@4"] == r["RayIoU@2"]
    assert r["RayIoU"] == pytest.approx((1 / 4 + 2 / 3 + 2 / 3) / 6)
    assert all(math.isnan(v) for k, v in rings[30.0, 40.0].items() if k.startswith("RayIoU"))  # no ray
    assert rings[40.0, None]["RayIoU"] == 0.0  # vegetation gt 1, pred 0
    # the whole: manmade gt 1, pred 2, tp 1 -> 1/2; car as its ring; vegetation 0
    assert res["RayIoU@1"] == pytest.approx((1 / 2 + 1 / 4 + 0) / 3)
    assert res["RayIoU"] == pytest.approx((3 * 1 / 2 + 1 / 4 + 2 / 3 + 2 / 3) / 9)


def random_sample(rng):
    """Sparse random grids (rays travel) and origins spread over the rings."""
    shape = CFG.shape
    gt = np.where(rng.random(shape) < 0.03, rng.choice([0, 4, 11, 15], shape), FREE).astype(np.uint8)
    other = np.where(rng.random(shape) < 0.03, rng.choice([4, 11, 15], shape), FREE)
    pred = np.where(rng.random(shape) < 0.6, gt, other).astype(np.uint8)
    ego = np.array([[0.5, 0.3], [-25.0, 4.0], [2.0, 33.0], [37.0, 37.5], [-6.0, -14.0]])
    origins = np.column_stack([ego + rng.uniform(-1, 1, ego.shape), rng.uniform(1.0, 2.5, len(ego))])
    return origins, gt, pred


def reference_ring_counts(cfg, rays):
    """(no ring, rings) counts by a loop over the kept rays: each ray in the ring of its GT hit
    voxel's centre, its BEV distance from the ego; entry 0 the rays below the first edge."""
    B, J, K = len(cfg.distance_bins_m), len(cfg.thresholds), len(cfg.class_names)
    n, gt, pred, tp = np.zeros(B + 1, int), np.zeros((B + 1, K), int), np.zeros((B + 1, K), int), \
        np.zeros((B + 1, J, K), int)
    for v, g, p, gd, pd in zip(rays.gt_voxel, rays.gt_label, rays.pred_label, rays.gt_dist, rays.pred_dist):
        ix, iy, _ = np.unravel_index(v, cfg.shape)
        cx = cfg.range_min[0] + (ix + 0.5) * cfg.voxel_size
        cy = cfg.range_min[1] + (iy + 0.5) * cfg.voxel_size
        d = math.sqrt(cx * cx + cy * cy)
        b = max((i + 1 for i, e in enumerate(cfg.distance_bins_m) if d >= e), default=0)
        n[b] += 1
        gt[b, g] += 1
        if 0 <= p < K:
            pred[b, p] += 1
        for j, t in enumerate(cfg.thresholds):
            if g == p and abs(pd - gd) < np.float32(t):
                tp[b, j, g] += 1
    return n, gt, pred, tp


def reference_rayiou(cfg, gt, pred, tp):
    """(RayIoU, [RayIoU@t]) of one ring's counts by the definition."""
    F = cfg.free
    iou = [[tp[j, c] / (gt[c] + pred[c] - tp[j, c]) for c in range(F) if gt[c] + pred[c]]
           for j in range(len(cfg.thresholds))]
    mean = [sum(row) / len(row) if row else math.nan for row in iou]
    flat = [x for row in iou for x in row]
    return (sum(flat) / len(flat) if flat else math.nan), mean


@pytest.mark.parametrize("edges", [(0.0, 20.0, 30.0, 40.0), (5.0, 12.5, 25.0)])
def test_random_samples_equal_a_loop_over_the_rays(edges):
    cfg = RayConfig(class_names=OCC3D, distance_bins_m=edges)
    rng = np.random.default_rng(7)
    st, want = RayStats(cfg), None
    for k in range(3):
        o, gt, pred = random_sample(rng)
        rays = cast_sample(cfg, o, gt, pred, rays=lidar_rays()[::9])
        assert np.array_equal(gt.reshape(-1)[rays.gt_voxel], rays.gt_label)  # the GT hit voxel
        st.add(rays, len(o), f"s{k}")
        ref = reference_ring_counts(cfg, rays)
        want = ref if want is None else tuple(a + b for a, b in zip(want, ref))
    n, gt, pred, tp = want
    assert (n[1:] > 500).all()  # every ring has rays
    for got, w in zip((st.ring_rays, st.ring_gt_cnt, st.ring_pred_cnt, st.ring_tp), want):
        assert np.array_equal(got, w[1:])
    # the rings and the rays below the first edge partition the kept rays: their counts add up
    assert n.sum() == st.n_rays
    for whole, w in zip((st.gt_cnt, st.pred_cnt, st.tp), (gt, pred, tp)):
        assert np.array_equal(whole, w.sum(0))
    for b, ring in enumerate(compute(st)["RayIoU_per_distance_bin"]):
        miou, per_t = reference_rayiou(cfg, gt[b + 1], pred[b + 1], tp[b + 1])
        assert ring["n_rays"] == n[b + 1] and ring["RayIoU"] == pytest.approx(miou, rel=1e-12)
        assert [ring[f"RayIoU@{t:g}"] for t in cfg.thresholds] == pytest.approx(per_t, rel=1e-12)
        assert 0 < ring["RayIoU"] < 1


def test_rings_partition_the_whole_and_shards_merge_to_one_pass():
    rng = np.random.default_rng(3)
    samples = [random_sample(rng) for _ in range(4)]
    rays = lidar_rays()[::11]
    one, a, b = RayStats(CFG), RayStats(CFG), RayStats(CFG)
    for k, (o, gt, pred) in enumerate(samples):
        r = cast_sample(CFG, o, gt, pred, rays=rays)
        one.add(r, len(o), f"s{k}")
        (a if k % 2 else b).add(r, len(o), f"s{k}")
    # edges from 0: every kept ray is in a ring, so the rings' counts are the whole's
    assert one.ring_rays.sum() == one.n_rays > 0
    assert np.array_equal(one.ring_gt_cnt.sum(0), one.gt_cnt)
    assert np.array_equal(one.ring_pred_cnt.sum(0), one.pred_cnt)
    assert np.array_equal(one.ring_tp.sum(0), one.tp)
    merged = b.merge(a)
    for k in RING_COUNTS:
        assert np.array_equal(getattr(merged, k), getattr(one, k)), k
    got, want = compute(merged), compute(one)
    assert got["RayIoU_per_distance_bin"] == want["RayIoU_per_distance_bin"]  # counts equal: numbers equal
    with pytest.raises(ValueError, match="different configurations"):
        one.merge(RayStats(RayConfig(class_names=OCC3D, distance_bins_m=(0.0, 25.0))))


def test_rays_without_gt_voxels_are_in_no_ring():
    o, gt, pred = random_sample(np.random.default_rng(1))
    rays = cast_sample(CFG, o, gt, pred, rays=lidar_rays()[::15])
    with_voxels, without = RayStats(CFG), RayStats(CFG)
    with_voxels.add(rays, len(o))
    rays.gt_voxel = None  # hand-built rays: the whole is counted, no ring
    without.add(rays, len(o))
    assert compute(without)["RayIoU"] == compute(with_voxels)["RayIoU"]
    assert without.ring_rays.sum() == 0 and without.n_rays == with_voxels.n_rays


def test_the_semantic_metrics_rings_and_the_protocol_edges():
    from metrics.occ3d_semantic import SemanticStats, semantic_config

    p = load_protocol()
    cfg = ray_config(p)
    assert cfg.distance_bins_m == tuple(p.semantic.distance_bins_m) == (0.0, 20.0, 30.0, 40.0)
    st = SemanticStats(semantic_config(p, mask="none"))
    free = np.full(cfg.shape, cfg.free, np.uint8)
    st.update(free, free, np.ones(cfg.shape, bool))
    # every voxel is in the same ring for both metrics: the voxel counts per ring agree
    n = np.bincount(ray_rings(cfg, np.arange(free.size)), minlength=cfg.n_bins)
    assert list(n) == [b["n_voxels"] for b in st.compute()["per_distance_bin"]]
    with pytest.raises(ValueError, match="increasing edges"):
        RayConfig(class_names=OCC3D, distance_bins_m=(0.0, 30.0, 20.0))


def ray_block(rings):
    return {"n_samples": 2, "RayIoU": 0.5, "RayIoU@1": 0.25, "RayIoU@2": 0.5, "RayIoU@4": 0.75,
            "thresholds_m": [1.0, 2.0, 4.0],
            "RayIoU_per_distance_bin": [{"range_m": list(r), "n_rays": 10 * (i + 1), "RayIoU": 0.125 * i,
                                         "RayIoU@1": None, "RayIoU@2": 0.25, "RayIoU@4": 0.5}
                                        for i, r in enumerate(rings)]}


def test_results_frame_and_report_table(tmp_path):
    import json

    four = [(0.0, 20.0), (20.0, 30.0), (30.0, 40.0), (40.0, None)]
    summaries = {"a": ray_block(four), "b": ray_block([(0.0, 20.0), (20.0, None)]), "old": ray_block([])}
    del summaries["old"]["RayIoU_per_distance_bin"]  # scored before the rings
    for name, ray in summaries.items():
        (tmp_path / name).mkdir()
        s = {"schema": SUMMARY_SCHEMA, "schema_version": SCHEMA_VERSION, "occupancy": None, "ray": ray}
        (tmp_path / name / "metrics_summary.json").write_text(json.dumps(s))
    r = results.load([tmp_path / n for n in summaries])
    df = r.ray_bins()
    assert list(df.columns) == ["run", "range", "range_lo", "range_hi", "n_rays", "RayIoU", "RayIoU@1",
                                "RayIoU@2", "RayIoU@4"]
    assert list(df.run) == ["a"] * 4 + ["b"] * 2  # "old" has no rings: left out
    assert list(df.range.cat.categories) == ["0-20 m", "20-30 m", "30-40 m", ">=40 m", ">=20 m"]
    a = df[df.run == "a"]
    assert list(a.n_rays) == [10, 20, 30, 40] and list(a.RayIoU) == [0.0, 0.125, 0.25, 0.375]
    assert a.range_hi.iloc[-1] == math.inf and a["RayIoU@1"].isna().all()
    with pytest.raises(ValueError, match="no run has RayIoU per distance ring"):
        results.load(tmp_path / "old").ray_bins()
    (tmp_path / "old" / "metrics_summary.json").write_text(json.dumps(
        {"schema": SUMMARY_SCHEMA, "schema_version": SCHEMA_VERSION, "occupancy": None}))
    with pytest.raises(ValueError, match=r"no run has RayIoU numbers \(old; score with --ray\)"):
        results.load(tmp_path / "old").ray_bins()
    runs = [tables.Run(n, {"ray": ray}) for n, ray in summaries.items()]
    t = tables.ray_distance_table(runs)
    assert [c.header for c in t.columns] == [f"{h} {lab}" for h in ("RayIoU", "rays")
                                            for lab in ("0-20 m", "20-30 m", "30-40 m", ">=40 m")]
    assert [row.label for row in t.rows] == ["a", "b"]
    assert t.value("a", "ray.RayIoU_per_distance_bin.1.RayIoU") == 0.125
    assert t.value("b", "ray.RayIoU_per_distance_bin.1.n_rays") == 20.0
    assert "old: its ray block has no distance rings (scored by an older guide-bench)." in t.notes
    assert any(note.startswith("b: scored with other rings (0-20 m, >=20 m)") for note in t.notes)
