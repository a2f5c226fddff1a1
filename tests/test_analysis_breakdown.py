"""Breakdowns by GT property, per-sample results, and the analysis path against the scoring path."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from guide_bench.core.protocol import load_protocol
from metrics import accumulate, compute
from metrics.analysis import accumulate_analysis
from metrics.breakdown import assign_bins, bin_labels, breakdown
from metrics.errors import FP_TYPES
from metrics.per_sample import miou_contribution, per_sample_table, worst_samples
from tests.metrics_helpers import V, block, lin, make_store, random_case, to_sample_predictions

P = load_protocol()
CAR = P.detection_classes.index("car")


def centre_x(i):
    return -40 + (i + 0.5) * 0.4


def with_boxes(store, boxes):
    return dataclasses.replace(store, inst_box=np.asarray(boxes, float))


def test_bin_edges_half_open_last_open():
    edges = (0.0, 10.0, 20.0)
    assert bin_labels(edges, " m") == ["0-10 m", "10-20 m", ">=20 m"]
    assert assign_bins(np.array([0, 9.99, 10, 19.9, 20, 500, -1, np.nan]), edges).tolist() == \
        [0, 0, 1, 1, 2, 2, -1, -1]


@pytest.mark.parametrize("seed", range(6))
def test_analysis_matching_equals_scoring(seed):
    """Same TP flags, same best IoUs and exactly the same per-class APs as metrics.compute."""
    store, preds = random_case(seed, crowd=seed % 2 == 1)
    sp = to_sample_predictions(preds)
    st = accumulate(store, sp, P)
    r = compute(st, P)
    a = accumulate_analysis(store, sp, P)
    assert np.array_equal(a.pred_match >= 0, st.pred_tp)
    assert np.array_equal(a.pred_iou, st.pred_iou)
    cls = breakdown(a, P, "class")
    crowd = breakdown(a, P, "crowding")
    from metrics.errors import error_breakdown

    e = error_breakdown(a, P)
    for c in P.detection_classes:
        for t in P.occupancy_map.iou_thresholds:
            want = r.per_class[c][t].ap
            for got in (e["AP"][c][f"{t:g}"], cls["bins"][c]["per_class"][c][f"{t:g}"]["AP"]):
                assert (math.isnan(want) and math.isnan(got)) or got == want
    for s in P.occupancy_map.class_sets:
        assert e["mAP_occ"][s] == r.mAP_occ[s] or (math.isnan(e["mAP_occ"][s]) and math.isnan(r.mAP_occ[s]))
    for lvl, d in r.crowding.items():  # crowding bins at the crowding threshold = the existing numbers
        got = crowd["bins"][lvl]["mAP"]["10"]["0.1"]
        assert (math.isnan(d["mAP"]) and math.isnan(got)) or got == d["mAP"]
        assert crowd["bins"][lvl]["npos"] == sum(d["npos"].values())


def test_a_sample_subset_analyses_like_the_full_run():
    store, preds = random_case(11)
    sp = to_sample_predictions(preds)
    sub = [1, 4, 7]
    a = accumulate_analysis(store, sp, P, samples=sub)
    st = accumulate(store, sp, P, samples=sub)
    assert np.array_equal(a.pred_match >= 0, st.pred_tp)
    assert set(a.gt_sample.tolist()) <= set(sub) and len(a.gt_label) == int(st.n_gt.sum())


def _distance_case():
    """Two cars, near (x ~ 5 m) and far (x ~ 25 m); a background FP at 25 m between their TPs."""
    near, far = block(112, 117, 100, 101, 8, 9), block(162, 167, 100, 101, 8, 9)
    fp_far = block(162, 167, 110, 111, 8, 9)  # its own centre ~25 m, no overlap
    store = make_store([{"gts": [(CAR, near), (CAR, far)], "cam": np.ones(V, bool)}])
    boxes = [[centre_x(114), centre_x(100), 0, 2, 0.4, 0.4, 0],
             [centre_x(164), centre_x(100), 0, 2, 0.4, 0.4, 0]]
    store = with_boxes(store, boxes)
    sp = to_sample_predictions({"tok0000": [(CAR, 0.9, near), (CAR, 0.8, fp_far), (CAR, 0.5, far)]})
    return store, sp


def test_distance_bins_coco_style():
    store, sp = _distance_case()
    a = accumulate_analysis(store, sp, P)
    assert a.gt_dist == pytest.approx(np.hypot([centre_x(114), centre_x(164)], centre_x(100)))
    assert a.pred_dist[1] == pytest.approx(np.hypot(centre_x(164), centre_x(110)))  # ~25.6 m
    b = breakdown(a, P, "distance")
    assert b["labels"] == ["0-10 m", "10-20 m", "20-30 m", "30-40 m", ">=40 m"]
    near, far = b["bins"]["0-10 m"], b["bins"]["20-30 m"]
    for t in ("0.1", "0.2", "0.3"):
        # near: npos 1, list [TP] (the far TP is ignored: its GT is outside; the FP is elsewhere) -> 1
        assert near["per_class"]["car"][t] == {"AP": pytest.approx(1.0), "npos": 1, "n_pred": 1, "tp": 1}
        # far: npos 1, list [FP, TP] -> 0.2 (see tests/test_analysis_errors.py)
        assert far["per_class"]["car"][t]["AP"] == pytest.approx(0.2)
        assert far["per_class"]["car"][t]["n_pred"] == 2
        assert math.isnan(b["bins"]["10-20 m"]["per_class"]["car"][t]["AP"])  # no GT there
    assert near["mAP_occ"]["10"] == pytest.approx(1.0) and far["mAP_occ"]["10"] == pytest.approx(0.2)
    assert math.isnan(b["bins"][">=40 m"]["mAP_occ"]["10"])


def test_size_and_visibility_bins():
    big, small = block(20, 30, 20, 26, 8, 9), block(60, 65, 60, 61, 8, 9)  # 60 and 5 voxels
    cam = np.ones(V, bool)
    # box of the small GT: 5 voxel centres along x (|dx| <= 0.9 m), one in y and z; 4 out of view
    cam[lin(np.array([60, 61, 62, 63]), 60, 8)] = False
    store = make_store([{"gts": [(CAR, big), (CAR, small)], "cam": cam}])
    boxes = [[centre_x(24.5), centre_x(22.5), -1 + 8.5 * 0.4, 4.0, 2.4, 0.2, 0.0],
             [centre_x(62), centre_x(60), -1 + 8.5 * 0.4, 1.8, 0.2, 0.2, 0.0]]
    store = with_boxes(store, boxes)
    sp = to_sample_predictions({"tok0000": [(CAR, 0.9, big), (CAR, 0.8, small)]})
    a = accumulate_analysis(store, sp, P)
    assert a.gt_size.tolist() == [60, 1]  # camera-visible voxels
    assert a.gt_visibility == pytest.approx([1.0, 1 / 5])
    assert a.pred_visibility == pytest.approx([1.0, 1 / 5]) and a.pred_size.tolist() == [60, 1]
    size = breakdown(a, P, "size")
    assert size["labels"] == ["0-1", "1-10", "10-50", "50-200", ">=200"]
    assert size["bins"]["50-200"]["npos"] == 1 and size["bins"]["1-10"]["npos"] == 1
    vis = breakdown(a, P, "visibility")
    assert vis["labels"] == ["0-0.01", "0.01-0.1", "0.1-0.25", "0.25-0.5", ">=0.5"]
    assert vis["bins"]["0.1-0.25"]["npos"] == 1 and vis["bins"][">=0.5"]["npos"] == 1
    assert vis["bins"]["0.1-0.25"]["per_class"]["car"]["0.1"]["AP"] == pytest.approx(1.0)


def test_per_sample_counts_and_miou_contribution_leave_one_out():
    store, preds = random_case(5, n_samples=8)
    sp = to_sample_predictions(preds)
    st = accumulate(store, sp, P)
    a = accumulate_analysis(store, sp, P)
    tab = per_sample_table(st, P, store.sample_token, a)
    T = len(P.occupancy_map.iou_thresholds)
    assert len(tab["sample"]) == 8 * T
    full = compute(st, P).miou["mIoU_10"]
    contrib = miou_contribution(st, P)
    for s in range(8):
        rest = [i for i in range(8) if i != s]
        loo = compute(accumulate(store, sp, P, samples=rest), P).miou["mIoU_10"]
        assert contrib[s] == pytest.approx(full - loo, abs=1e-12)
        for t in range(T):
            i = s * T + t
            tp = int(st.pred_tp[st.pred_sample == s, t].sum())
            assert (tab["tp"][i], tab["fn"][i]) == (tp, int(st.n_gt[s].sum()) - tp)
            assert tab["fp"][i] == int((st.pred_sample == s).sum()) - tp
            types = sum(tab[k][i] for k in FP_TYPES)
            assert types == tab["fp"][i] and tab["missed"][i] == tab["fn"][i]
    worst = worst_samples(tab, 3, 0.1)
    err = tab["fp"] + tab["fn"]
    assert [err[i] for i in worst] == sorted((err[i] for i in range(0, 8 * T, T)), reverse=True)[:3]


def test_box_visibility_matches_the_box_voxel_mask_reference():
    """The numba box walk against guide_bench.core.geometry.box_voxel_mask on random boxes."""
    from guide_bench.core.geometry import box_voxel_mask
    from metrics.analysis import box_visibility

    rng = np.random.default_rng(0)
    cams = rng.random((3, V)) < 0.6
    bits = np.packbits(cams, axis=1)
    boxes = np.column_stack([rng.uniform(-45, 45, 300), rng.uniform(-45, 45, 300), rng.uniform(-2, 6, 300),
                             rng.uniform(0.1, 12, 300), rng.uniform(0.1, 4, 300), rng.uniform(0.1, 4, 300),
                             rng.uniform(-np.pi, np.pi, 300)])
    rows = rng.integers(0, 3, 300)
    got = box_visibility(boxes, rows, bits, np.asarray(P.grid.range_min, float), P.grid.voxel_size,
                          np.asarray(P.grid.shape, np.int64))
    n_empty = 0
    for n in range(300):
        window, inside = box_voxel_mask(boxes[n], P.grid)
        cam = cams[rows[n]].reshape(P.grid.shape)[window]
        if inside.sum():
            assert got[n] == (cam & inside).sum() / inside.sum()
        else:  # no voxel centre inside: the camera bit of the centre's voxel, NaN outside the grid
            n_empty += 1
            idx = np.floor((boxes[n, :3] - np.asarray(P.grid.range_min)) / P.grid.voxel_size).astype(int)
            if np.all((idx >= 0) & (idx < np.asarray(P.grid.shape))):
                assert got[n] == float(cams[rows[n]].reshape(P.grid.shape)[tuple(idx)])
            else:
                assert np.isnan(got[n])
    assert 0 < n_empty < 300


@pytest.mark.parametrize("seed", range(3))
def test_prediction_centres_equal_numpy_unravel(seed):
    """The kernel's voxel x, y (float products, no integer division) against np.unravel_index."""
    store, preds = random_case(seed)
    sp = to_sample_predictions(preds)
    a = accumulate_analysis(store, sp, P)
    shape, lo, vs = P.grid.shape, np.asarray(P.grid.range_min[:2]), P.grid.voxel_size
    cam_of = {str(t): np.unpackbits(store.camera_bits[i])[:V].astype(bool)
              for i, t in enumerate(store.sample_token)}
    want = []
    for s, inst in zip(a.pred_sample, a.pred_inst):
        token = str(store.sample_token[s])
        v = preds[token][inst][2]
        v = np.asarray(v, np.int64)
        seen = v[cam_of[token][v]] if len(v) else v
        use = seen if len(seen) else v
        if not len(use):
            want.append(np.nan)
            continue
        ij = np.stack(np.unravel_index(use, shape)[:2], 1).mean(0)
        want.append(float(np.hypot(*(lo + (ij + 0.5) * vs))))
    assert np.allclose(a.pred_dist, want, rtol=0, atol=1e-9, equal_nan=True)
