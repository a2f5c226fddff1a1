"""Pins the Occ3D semantic metrics (metrics.occ3d_semantic) and voxel PQ (metrics.occ3d_panoptic).

Hand-built grids with expected values written as arithmetic; random grids against the plain
restatements of the released Metric_mIoU / Metric_FScore / Metric_Panoptic
(benchmarks/reference/occ3d_metrics.py); the real Occ3D frame; shards merged == one pass.
"""

import json

import numpy as np
import pytest

from benchmarks.reference.occ3d_metrics import KitFScore, KitMIoU, SparseOccPanoptic
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.occ3d import read_occ3d_labels
from metrics.occ3d_panoptic import PanopticStats
from metrics.occ3d_semantic import SemanticConfig, SemanticStats, combine_masks, semantic_config

P = load_protocol()
NAMES = P.occ3d_classes
FREE, IGN = 17, 255
car, bus, truck, road = (NAMES.index(c) for c in ("car", "bus", "truck", "driveable_surface"))
FRAME = "tests/data/occ3d_real_frame/labels.npz"


def line_cfg(n: int, **kw) -> SemanticConfig:
    """A row of n voxels along x, 0.4 m apart: centre x = -40 + 0.4 (i + 0.5), y = 0.2 m."""
    base = semantic_config(P)
    return SemanticConfig(**{**base.__dict__, "shape": (n, 1, 1), "range_min": (-40.0, 0.0, -1.0), **kw})


def grid(labels) -> np.ndarray:
    return np.array(labels, np.uint8).reshape(-1, 1, 1)


def ones(n) -> np.ndarray:
    return np.ones((n, 1, 1), bool)


def same(a, b) -> bool:
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


# ----------------------------------------------------------------------------- hand-built


def test_miou_geometry_hand_built():
    cfg = line_cfg(6)
    st = SemanticStats(cfg)
    st.update(grid([car, car, bus, FREE, FREE, IGN]), grid([car, bus, bus, car, FREE, car]), ones(6), "t")
    r = st.compute()
    # scored: the first five (GT 255 dropped). car: TP 1, GT row 2, predicted column 2 (one on free)
    assert r["IoU_per_class"]["car"] == 1 / (2 + 2 - 1)
    assert r["IoU_per_class"]["bus"] == 1 / (1 + 2 - 1)
    assert r["IoU_free"] == 1 / (2 + 1 - 1)
    assert r["mIoU"] == (1 / 3 + 1 / 2) / 2  # the 15 classes seen nowhere are NaN, left out
    assert set(r["nan_classes"]) == set(NAMES[:17]) - {"car", "bus"} and len(r["nan_classes"]) == 15
    g = r["geometry"]
    assert (g["tp"], g["fp"], g["fn"]) == (3, 1, 0)  # voxel 3: free GT predicted car
    assert (g["IoU"], g["precision"], g["recall"]) == (3 / 4, 3 / 4, 1.0)
    assert r["n_voxels"] == 5 and np.array(r["confusion"]).sum() == 5
    assert r["protocol"]["miou_divisor"] == 17 and r["protocol"]["free_id"] == 17
    assert r["protocol"]["ignore_id"] == 255 and r["protocol"]["mask"] == "camera"
    # the released constants, from the protocol
    assert (cfg.fscore_threshold_acc, cfg.fscore_threshold_complete, cfg.fscore_eps) == (0.6, 0.6, 1e-8)
    assert (cfg.panoptic_min_segment, cfg.panoptic_iou_above, len(cfg.panoptic_things)) == (20, 0.5, 8)


def test_class_only_in_prediction_is_zero_not_nan():
    cfg = line_cfg(3)
    st = SemanticStats(cfg)
    st.update(grid([car, car, FREE]), grid([car, truck, FREE]), ones(3))
    r = st.compute()
    assert r["IoU_per_class"]["truck"] == 0 / (0 + 1 - 0)
    assert r["IoU_per_class"]["car"] == 1 / (2 + 1 - 1)
    assert r["mIoU"] == (1 / 2 + 0) / 2 and "truck" not in r["nan_classes"]


def test_all_free_prediction_and_empty_mask():
    cfg = line_cfg(4)
    st = SemanticStats(cfg)
    st.update(grid([car, bus, FREE, FREE]), grid([FREE] * 4), ones(4), "a")
    r = st.compute()
    assert r["IoU_per_class"]["car"] == 0.0 and r["IoU_per_class"]["bus"] == 0.0 and r["mIoU"] == 0.0
    assert r["geometry"]["IoU"] == 0 / (0 + 0 + 2) and r["geometry"]["recall"] == 0.0
    assert np.isnan(r["geometry"]["precision"])  # nothing predicted occupied: 0 / 0
    assert r["fscore"]["F"] == 0.0  # a sample without predicted points counts 0

    empty = SemanticStats(cfg)
    empty.update(grid([car, bus, FREE, FREE]), grid([car, bus, FREE, FREE]), ~ones(4), "b")
    e = empty.compute()
    assert e["n_voxels"] == 0 and np.isnan(e["mIoU"]) and len(e["nan_classes"]) == 17
    assert np.isnan(e["geometry"]["IoU"]) and e["fscore"]["F"] == 0.0 and e["per_sample"]["F"] == [0.0]


def test_predicted_ignore_label_is_scored_as_free():
    cfg = line_cfg(3)
    a, b = SemanticStats(cfg), SemanticStats(cfg)
    a.update(grid([car, FREE, bus]), grid([IGN, IGN, bus]), ones(3))
    b.update(grid([car, FREE, bus]), grid([FREE, FREE, bus]), ones(3))
    assert same(a.compute(), b.compute())
    assert a.compute()["IoU_per_class"]["car"] == 0.0


def test_fscore_hand_built():
    cfg = line_cfg(8)
    st = SemanticStats(cfg)
    gt = grid([car, car, FREE, FREE, FREE, FREE, FREE, FREE])
    pred = grid([FREE, bus, FREE, FREE, FREE, car, FREE, FREE])
    st.update(gt, pred, ones(8), "s")
    # predicted points at 1 (a GT point there: 0 m) and 5 (nearest GT 1.6 m away): accuracy 1/2;
    # GT points at 0 (0.4 m from the prediction at 1) and 1 (0 m): completeness 1
    eps = 1e-8
    f = st.compute()["fscore"]
    assert f["accuracy"] == 1 / 2 and f["completeness"] == 1.0
    assert f["F"] == 2 / (1 / (1 / 2 + eps) + 1 / (1 + eps))
    # masked voxels are not points: masking voxel 5 out leaves a perfect prediction
    m = ones(8)
    m[5] = False
    st2 = SemanticStats(cfg)
    st2.update(gt, pred, m)
    assert st2.compute()["fscore"]["F"] == 2 / (2 / (1 + eps))
    # GT 255 is no point; a prediction there still is one (the released voiding)
    st3 = SemanticStats(cfg)
    st3.update(grid([IGN, car, FREE, FREE, FREE, FREE, FREE, FREE]), grid([car, car] + [FREE] * 6), ones(8))
    assert st3.compute()["fscore"]["accuracy"] == 1.0  # the prediction at 0 is 0.4 m from GT 1


def test_fscore_mean_over_samples_and_no_gt_points():
    cfg = line_cfg(2)
    st = SemanticStats(cfg)
    st.update(grid([car, FREE]), grid([car, FREE]), ones(2), "perfect")
    st.update(grid([car, FREE]), grid([FREE, FREE]), ones(2), "nothing predicted")
    st.update(grid([FREE, FREE]), grid([car, FREE]), ones(2), "no GT point")
    eps = 1e-8
    assert st.compute()["fscore"]["F"] == (2 / (2 / (1 + eps)) + 0 + 0) / 3
    assert st.per_sample()["token"] == ["perfect", "nothing predicted", "no GT point"]


def test_combine_masks():
    cam = np.array([1, 1, 0, 0], np.uint8)
    lid = np.array([1, 0, 1, 0], np.uint8)
    assert combine_masks(cam, lid, "camera").tolist() == [True, True, False, False]
    assert combine_masks(cam, lid, "lidar").tolist() == [True, False, True, False]
    assert combine_masks(cam, lid, "both").tolist() == [True, False, False, False]
    assert combine_masks(cam, lid, "none").tolist() == [True] * 4
    with pytest.raises(ValueError, match="mask 'either'"):
        combine_masks(cam, lid, "either")


def test_distance_bins_and_filter_hand_built():
    # BEV distances (x = -40 + 0.4 (i + 0.5), y = 0.2): i = 0 -> 39.8 m, i = 50 -> 19.8 m, i = 99 -> 0.28 m
    cfg = line_cfg(100, distance_bins_m=(0.0, 20.0, 39.0))
    st = SemanticStats(cfg)
    gt = np.full(100, FREE, np.uint8)
    pred = gt.copy()
    gt[[0, 25, 50, 99]] = car  # 25: 29.8 m
    pred[[0, 25, 99]] = car
    st.update(gt.reshape(-1, 1, 1), pred.reshape(-1, 1, 1), ones(100))
    bins = st.compute()["per_distance_bin"]
    assert [b["range_m"] for b in bins] == [[0.0, 20.0], [20.0, 39.0], [39.0, None]]
    assert [b["IoU_per_class"]["car"] for b in bins] == [1 / 2, 1.0, 1.0]  # 50 (19.8 m) missed, in bin 0
    assert sum(b["n_voxels"] for b in bins) == 100
    # FB-OCC's filter, inclusive: 19.8 <= 20 is kept, 39.8 > 39 is not
    f = SemanticStats(line_cfg(100, max_distance_m=20.0))
    f.update(gt.reshape(-1, 1, 1), pred.reshape(-1, 1, 1), ones(100))
    assert f.compute()["n_voxels"] == 50 and f.compute()["IoU_per_class"]["car"] == 1 / 2
    # measured at the lower corner (FB-OCC): voxel 50 is at 20.0 m, voxel 51 at 19.6 m
    for at, n in (("centre", 50), ("lower_corner", 49)):
        c = SemanticStats(line_cfg(100, max_distance_m=19.9, distance_at=at))
        c.update(gt.reshape(-1, 1, 1), pred.reshape(-1, 1, 1), ones(100))
        assert c.compute()["n_voxels"] == n, at


def test_refusals():
    cfg = line_cfg(3)
    st = SemanticStats(cfg)
    with pytest.raises(ValueError, match=r"sample t: predicted semantics: label 18 is not in 0..17 or 255"):
        st.update(grid([car, car, car]), grid([car, 18, car]), ones(3), "t")
    with pytest.raises(ValueError, match=r"GT semantics: shape \(2, 1, 1\), expected \(3, 1, 1\)"):
        st.update(grid([car, car]), grid([car, car, car]), ones(3))
    with pytest.raises(ValueError, match="dtype float64, expected integer"):
        st.update(grid([car] * 3), np.zeros((3, 1, 1)), ones(3))
    with pytest.raises(ValueError, match="mask: dtype uint8, expected bool"):
        st.update(grid([car] * 3), grid([car] * 3), ones(3).astype(np.uint8))
    assert st.n_samples == 0 and st.confusion.sum() == 0  # nothing half-added
    with pytest.raises(ValueError, match="mask 'cam'"):
        line_cfg(3, mask="cam")


# ----------------------------------------------------------------------------- vs the restatements


def _random_sample(rng, shape, p_free=0.6):
    n = int(np.prod(shape))
    gt = np.where(rng.random(n) < p_free, FREE, rng.integers(0, 17, n)).astype(np.uint8)
    gt[rng.random(n) < 0.03] = IGN
    pred = gt.copy()
    flip = rng.random(n) < 0.3
    pred[flip] = rng.integers(0, 18, flip.sum())
    pred[pred == IGN] = rng.integers(0, 18, (pred == IGN).sum())
    cam, lid = rng.random(n) < 0.7, rng.random(n) < 0.8
    return gt.reshape(shape), pred.reshape(shape), cam.reshape(shape), lid.reshape(shape)


@pytest.mark.parametrize("mode", ["camera", "lidar", "both", "none"])
def test_random_grids_equal_the_restated_kit(mode):
    rng = np.random.default_rng(["camera", "lidar", "both", "none"].index(mode))
    cfg = SemanticConfig(**{**semantic_config(P, mask=mode).__dict__, "shape": (14, 12, 4)})
    st, kit, fs = SemanticStats(cfg), KitMIoU(), KitFScore()
    for s in range(6):
        gt, pred, cam, lid = _random_sample(rng, cfg.shape, p_free=0.5 + 0.08 * s)
        m = combine_masks(cam, lid, mode)
        st.update(gt, pred, m, f"s{s}")
        kit.add_batch(pred, gt, m)
        fs.add_batch(pred, gt, m)
    r = st.compute()
    ref_iou = kit.per_class_iou()
    for c in range(17):
        want, got = ref_iou[c], r["IoU_per_class"][NAMES[c]]
        assert (np.isnan(want) and np.isnan(got)) or abs(want - got) <= 1e-12, NAMES[c]
    assert abs(r["mIoU"] - kit.miou()) <= 1e-12
    assert np.array_equal(np.array(r["confusion"]), kit.hist.astype(np.int64))
    assert abs(r["fscore"]["F"] - fs.fscore()) <= 1e-12
    assert np.allclose(st.per_sample()["F"], [f for f, _, _ in fs.per_sample], rtol=0, atol=1e-12)
    occ = kit.hist[:17, :17].sum()
    assert r["geometry"]["IoU"] == pytest.approx(occ / (kit.hist.sum() - kit.hist[17, 17]), abs=1e-12)


def test_random_distance_bins_equal_the_kit_on_each_ring():
    rng = np.random.default_rng(7)
    base = semantic_config(P)
    cfg = SemanticConfig(**{**base.__dict__, "shape": (200, 200, 2), "min_distance_m": 5.0,
                            "max_distance_m": 45.0, "distance_bins_m": (0.0, 20.0, 30.0, 40.0)})
    gt, pred, cam, lid = _random_sample(rng, cfg.shape)
    st = SemanticStats(cfg)
    st.update(gt, pred, cam, "x")
    # the rings, by a direct loop over BEV cells at the voxel centres
    ring = np.zeros(cfg.shape, np.int64) - 1
    kept = np.zeros(cfg.shape, bool)
    for i in range(200):
        for j in range(200):
            d = ((-40 + 0.4 * (i + 0.5)) ** 2 + (-40 + 0.4 * (j + 0.5)) ** 2) ** 0.5
            kept[i, j] = 5.0 <= d <= 45.0
            ring[i, j] = 0 if d < 20 else 1 if d < 30 else 2 if d < 40 else 3
    bins = st.compute()["per_distance_bin"]
    for b in range(4):
        kit = KitMIoU()
        kit.add_batch(pred, gt, cam & kept & (ring == b))
        assert np.array_equal(np.array(bins[b]["confusion"]), kit.hist.astype(np.int64))
        assert abs(bins[b]["mIoU"] - kit.miou()) <= 1e-12
    total = KitMIoU()
    total.add_batch(pred, gt, cam & kept)
    assert abs(st.compute()["mIoU"] - total.miou()) <= 1e-12


def test_merge_equals_one_pass():
    rng = np.random.default_rng(3)
    cfg = SemanticConfig(**{**semantic_config(P).__dict__, "shape": (10, 10, 4)})
    samples = [_random_sample(rng, cfg.shape) for _ in range(7)]
    one = SemanticStats(cfg)
    a, b = SemanticStats(cfg), SemanticStats(cfg)
    for s, (gt, pred, cam, _) in enumerate(samples):
        one.update(gt, pred, cam, f"s{s}")
        (a if s < 3 else b).update(gt, pred, cam, f"s{s}")
    assert same(a.merge(b).compute(), one.compute())
    with pytest.raises(ValueError, match="overlap in 3 samples"):
        a.merge(a)
    with pytest.raises(ValueError, match="different configurations"):
        a.merge(SemanticStats(SemanticConfig(**{**cfg.__dict__, "mask": "lidar"})))


def test_real_occ3d_frame_equals_the_kit():
    lab = read_occ3d_labels(FRAME, P)
    gt = lab.semantics
    rng = np.random.default_rng(0)
    pred = np.roll(gt, 1, axis=0)  # everything one voxel off in x
    noisy = rng.random(gt.shape) < 0.05
    pred[noisy] = rng.integers(0, 18, noisy.sum())
    for mode in ("camera", "lidar", "both"):
        m = combine_masks(lab.mask_camera, lab.mask_lidar, mode)
        st = SemanticStats(semantic_config(P, mask=mode))
        st.update(gt, pred, m, "frame")
        kit = KitMIoU()
        kit.add_batch(pred, gt, m)
        r = st.compute()
        assert abs(r["mIoU"] - kit.miou()) <= 1e-12 and 0.1 < r["mIoU"] < 0.9
        assert r["nan_classes"] == [c for c in NAMES[:17] if np.isnan(kit.per_class_iou()[NAMES.index(c)])]
    # F-score within 15 m (the brute-force reference's cost grows with the square of the points)
    near = semantic_config(P, max_distance_m=15.0)
    x = -40 + 0.4 * (np.arange(200) + 0.5)
    kept = (np.hypot(x[:, None], x[None, :]) <= 15.0)[:, :, None]
    st = SemanticStats(near)
    m = lab.mask_camera.astype(bool)
    st.update(gt, pred, m, "frame")
    fs = KitFScore()
    fs.add_batch(pred, gt, m & kept)
    assert abs(st.compute()["fscore"]["F"] - fs.fscore()) <= 1e-12 and 0.3 < fs.fscore() < 1


# ----------------------------------------------------------------------------- voxel PQ


def pano_cfg(n: int, **kw) -> SemanticConfig:
    return line_cfg(n, panoptic_min_segment=2, **kw)


def test_panoptic_hand_built_things_and_stuff():
    cfg = pano_cfg(12)
    st = PanopticStats(cfg)
    #        car A (3)    car B (2)   road (4)                    car, no instance
    gt_s = [car, car, car, car, car, road, road, road, road, FREE, car, FREE]
    gt_i = [1, 1, 1, 2, 2, 0, 0, 0, 0, 0, 0, 0]
    pr_s = [car, car, FREE, car, car, road, road, road, FREE, road, FREE, FREE]
    pr_i = [5, 5, 0, 5, 5, 0, 0, 0, 0, 0, 0, 0]
    st.update(grid(gt_s), grid(gt_i), grid(pr_s), grid(pr_i), ones(12), "t")
    r = st.compute()
    # car: GT A {0,1,2}, B {3,4}, rest {10}; one predicted segment {0,1,3,4} (id 5):
    # IoU(A) = 2 / (3 + 4 - 2) = 0.4, IoU(B) = 2 / (2 + 4 - 2) = 0.5: neither above 0.5.
    # FN: A and B (>= 2 voxels), the 1-voxel rest is too small; FP: the predicted segment.
    assert r["per_class"]["car"] == {"PQ": 0.0, "SQ": 0.0, "RQ": 0.0, "TP": 0, "FP": 1, "FN": 2}
    # road (stuff, one segment): GT {5,6,7,8}, predicted {5,6,7,9}: IoU 3 / 5 > 0.5, a TP
    road_r = r["per_class"]["driveable_surface"]
    assert (road_r["TP"], road_r["FP"], road_r["FN"]) == (1, 0, 0)
    assert road_r["SQ"] == 3 / 5 / 1 and road_r["RQ"] == 1 / (1 + 0 + 0) and road_r["PQ"] == 3 / 5
    assert r["PQ"] == (0 + 3 / 5) / 2 and len(r["nan_classes"]) == 15


def test_panoptic_instances_split_by_the_mask():
    cfg = pano_cfg(6)
    # GT instance 1 spans car and bus voxels: mixed, so its car voxels are the class's rest segment;
    # masking the bus voxel out makes it a pure car instance
    gt_s, gt_i = grid([car, car, car, bus, FREE, FREE]), grid([1, 1, 1, 1, 0, 0])
    pr_s, pr_i = grid([car, car, car, FREE, FREE, FREE]), grid([3, 3, 3, 0, 0, 0])
    m = ones(6)
    m[3] = False
    a, b = PanopticStats(cfg), PanopticStats(cfg)
    a.update(gt_s, gt_i, pr_s, pr_i, ones(6))
    b.update(gt_s, gt_i, pr_s, pr_i, m)
    # either way the car voxels {0,1,2} form one GT segment matched exactly: TP with IoU 1
    assert a.compute()["per_class"]["car"]["TP"] == 1 and b.compute()["per_class"]["car"]["TP"] == 1
    # bus: GT {3} (one voxel, below the minimum), no prediction: nothing counted unmasked either
    assert np.isnan(a.compute()["per_class"]["bus"]["PQ"])
    # the split instance matters for a thing whose pure part must match alone
    gt_i2 = grid([1, 1, 2, 2, 0, 0])  # car voxel 2 is in instance 2 with the bus voxel
    c, d = PanopticStats(cfg), PanopticStats(cfg)
    c.update(gt_s, gt_i2, pr_s, pr_i, ones(6))  # segments {0,1} (inst 1) and {2} (rest)
    d.update(gt_s, gt_i2, pr_s, pr_i, m)  # inst 2 is pure car once masked: {0,1} and {2}
    for s in (c, d):
        car_r = s.compute()["per_class"]["car"]
        # IoU({0,1}, {0,1,2}) = 2 / 3 > 0.5: TP; the 1-voxel segment is unmatched but small
        assert (car_r["TP"], car_r["FP"], car_r["FN"]) == (1, 0, 0) and car_r["SQ"] == 2 / 3


def test_panoptic_negative_predicted_ids_are_no_segment_and_empty_mask():
    cfg = pano_cfg(4)
    st = PanopticStats(cfg)
    st.update(grid([road] * 4), grid([0] * 4), grid([road] * 4), np.full((4, 1, 1), -1), ones(4))
    assert st.compute()["per_class"]["driveable_surface"]["FN"] == 1  # nothing predicted as a segment
    e = PanopticStats(cfg)
    e.update(grid([road] * 4), grid([0] * 4), grid([road] * 4), grid([0] * 4), ~ones(4))
    assert np.isnan(e.compute()["PQ"]) and e.n_samples == 1


def _random_panoptic(rng, shape):
    gt, pred, cam, _ = _random_sample(rng, shape, p_free=0.3)
    n = gt.size
    gi = rng.integers(0, 6, n) * (rng.random(n) < 0.8)
    pi = rng.integers(-1, 6, n)
    # make most things instances coherent so that TPs occur
    gi = np.where(np.isin(gt.reshape(-1), [car, bus, truck]), gt.reshape(-1) % 5 + 1, gi)
    pi = np.where(rng.random(n) < 0.7, gi, pi)
    return gt, gi.reshape(shape), pred, pi.reshape(shape), cam


def test_panoptic_random_grids_equal_the_restated_release_and_merge():
    rng = np.random.default_rng(11)
    cfg = SemanticConfig(**{**semantic_config(P).__dict__, "shape": (10, 8, 4), "panoptic_min_segment": 3})
    one, a, b = PanopticStats(cfg), PanopticStats(cfg), PanopticStats(cfg)
    ref = SparseOccPanoptic(min_points=3)
    for s in range(5):
        gt, gi, pred, pi, cam = _random_panoptic(rng, cfg.shape)
        one.update(gt, gi, pred, pi, cam, f"s{s}")
        (a if s % 2 else b).update(gt, gi, pred, pi, cam, f"s{s}")
        ref.add_batch(pred, gt, pi, gi, cam)
    r = one.compute()
    assert np.array_equal(one.tp[:17], ref.tp[:17]) and np.array_equal(one.fp[:17], ref.fp[:17])
    assert np.array_equal(one.fn[:17], ref.fn[:17]) and one.tp.sum() > 3 and one.fp.sum() > 0
    pq, sq, rq = ref.per_class()
    for c in range(17):
        got = r["per_class"][NAMES[c]]
        for name, want in (("PQ", pq[c]), ("SQ", sq[c]), ("RQ", rq[c])):
            assert (np.isnan(want) and np.isnan(got[name])) or abs(want - got[name]) <= 1e-12
    for name, want in zip(("PQ", "SQ", "RQ"), ref.means()):
        assert abs(r[name] - want) <= 1e-12
    merged = b.merge(a).compute()
    for c in NAMES[:17]:
        for k in ("TP", "FP", "FN"):
            assert merged["per_class"][c][k] == r["per_class"][c][k]
    assert abs(merged["PQ"] - r["PQ"]) <= 1e-12


@pytest.mark.parametrize("t", [0.6, 0.4, 0.5, 0.8, 1.0])
def test_fscore_lattice_path_equals_kd_tree_and_the_kit(t):
    """The grid-offset count equals nearest-neighbour distances; at 0.4 m and 0.8 m (lattice
    lengths, where float rounding decides) the KD-tree path runs and matches the restatement."""
    from metrics.occ3d_semantic import _lattice_offsets, sample_fscore

    rng = np.random.default_rng(int(t * 10))
    cfg = SemanticConfig(**{**semantic_config(P).__dict__, "shape": (16, 14, 6),
                            "fscore_threshold_acc": t, "fscore_threshold_complete": t})
    assert (_lattice_offsets(cfg.voxel_size, t) is None) == (t in (0.4, 0.8))
    kit = KitFScore(threshold_acc=t, threshold_complete=t)
    for _ in range(4):
        gt, pred, cam, _ = _random_sample(rng, cfg.shape, p_free=0.85)
        g, p, m = gt.reshape(-1), pred.reshape(-1), cam.reshape(-1)
        fast, kd = sample_fscore(g, p, m, cfg), sample_fscore(g, p, m, cfg, use_lattice=False)
        kit.add_batch(pred, gt, cam)
        assert fast == kd and abs(fast[0] - kit.per_sample[-1][0]) <= 1e-12
        assert fast[1:] == kit.per_sample[-1][1:]
