"""Pins AP, matching (strictness, ties, camera mask), mIoU ownership and crowding on hand-built
scenes of a few voxels, expected values written as arithmetic."""

import dataclasses

import numpy as np
import pytest

from guide_bench.core.protocol import load_protocol
from metrics import evaluate_occupancy
from metrics.ap import average_precision, calc_ap
from tests.metrics_helpers import V, make_store, to_sample_predictions

P = load_protocol()
CAR, TRUCK, BARRIER = 0, 1, 5
ALL = np.ones(V, bool)


def _ap_from(curve) -> float:
    """nuScenes AP of a precision function of recall, written out: points 11..100, minus 0.1, clip."""
    return sum(max(curve(k / 100) - 0.1, 0.0) for k in range(11, 101)) / 90 / 0.9


def _score(samples, preds, protocol=P):
    store = make_store(samples)
    return evaluate_occupancy(store, to_sample_predictions(preds), protocol)


def test_calc_ap_perfect_and_zero():
    assert calc_ap(np.ones(101), 0.1, 0.1) == pytest.approx(1.0)
    assert calc_ap(np.full(101, 0.1), 0.1, 0.1) == 0.0
    ap, curve = average_precision(np.array([], bool), 3, 101, 0.1, 0.1)
    assert ap == 0.0 and not curve.any()
    ap, _ = average_precision(np.array([True]), 0, 101, 0.1, 0.1)
    assert np.isnan(ap)


def test_tp_fp_tp_tp_curve():
    # npos 3, sorted TP FP TP TP: rec 1/3 1/3 2/3 1, prec 1 1/2 2/3 3/4, linear between points.
    def p(r):
        if r < 1 / 3:
            return 1.0
        if r < 2 / 3:
            return 0.5 + (r - 1 / 3) * (2 / 3 - 0.5) / (1 / 3)
        return 2 / 3 + (r - 2 / 3) * (0.75 - 2 / 3) / (1 / 3)

    ap, _ = average_precision(np.array([1, 0, 1, 1], bool), 3, 101, 0.1, 0.1)
    assert ap == pytest.approx(_ap_from(p), abs=1e-12)


def test_one_perfect_prediction_gives_ap_one():
    res = _score([{"gts": [(CAR, [10, 11, 12, 13])], "cam": ALL}],
                 {"tok0000": [(CAR, 0.9, [10, 11, 12, 13])]})
    assert res.per_class["car"][0.3].ap == pytest.approx(1.0)
    assert res.per_class["car"][0.3].matched_iou.tolist() == [1.0]
    # every other class has no GT: NaN, left out of the means, listed
    assert res.mAP["10"][0.1] == pytest.approx(1.0) and res.mAP_occ["10"] == pytest.approx(1.0)
    assert len(res.classes_without_gt) == 9 and "car" not in res.classes_without_gt
    assert np.isnan(res.mAP_occ["general"])


def test_iou_threshold_is_strictly_greater():
    gt = list(range(100, 110))  # 10 voxels
    preds = {"tok0000": [(CAR, 0.9, gt[:1])]}  # IoU 1/10: exactly the 0.1 threshold -> FP everywhere
    res = _score([{"gts": [(CAR, gt)], "cam": ALL}], preds)
    assert [res.per_class["car"][t].tp for t in (0.1, 0.2, 0.3)] == [0, 0, 0]
    preds = {"tok0000": [(CAR, 0.9, gt[:2])]}  # IoU 2/10: TP at 0.1 only
    res = _score([{"gts": [(CAR, gt)], "cam": ALL}], preds)
    assert [res.per_class["car"][t].tp for t in (0.1, 0.2, 0.3)] == [1, 0, 0]
    assert res.per_class["car"][0.1].ap == pytest.approx(1.0) and res.per_class["car"][0.2].ap == 0.0


def test_iou_threshold_greater_or_equal_when_the_protocol_says_so():
    # the same predictions under tp_iou_strictly_greater = false: IoU equal to a threshold is a TP
    loose = dataclasses.replace(P, occupancy_map=dataclasses.replace(P.occupancy_map,
                                                                     tp_iou_strictly_greater=False))
    gt = list(range(100, 110))
    for n_vox, want in ((1, [1, 0, 0]), (2, [1, 1, 0]), (3, [1, 1, 1])):  # IoU 1/10, 2/10, 3/10
        res = _score([{"gts": [(CAR, gt)], "cam": ALL}], {"tok0000": [(CAR, 0.9, gt[:n_vox])]}, loose)
        assert [res.per_class["car"][t].tp for t in (0.1, 0.2, 0.3)] == want
        strict = _score([{"gts": [(CAR, gt)], "cam": ALL}], {"tok0000": [(CAR, 0.9, gt[:n_vox])]})
        want_strict = [1] * (n_vox - 1) + [0] * (4 - n_vox)  # IoU equal to a threshold: FP
        assert [strict.per_class["car"][t].tp for t in (0.1, 0.2, 0.3)] == want_strict
    assert res.mAP_occ["10"] == pytest.approx(1.0) and strict.mAP_occ["10"] == pytest.approx(2 / 3)


def test_prediction_is_masked_with_camera_before_iou():
    cam = ALL.copy()
    cam[20:30] = False
    # pred {0..9} U {20..29}: after the mask {0..9}, IoU with GT {0..9} = 1 (else 10/20)
    res = _score([{"gts": [(CAR, range(10))], "cam": cam}],
                 {"tok0000": [(CAR, 0.5, [*range(10), *range(20, 30)])]})
    assert res.per_class["car"][0.3].matched_iou.tolist() == [1.0]


def test_hidden_gt_counts_as_a_positive_but_never_matches():
    cam = ALL.copy()
    cam[50:60] = False
    samples = [{"gts": [(CAR, range(10)), (CAR, range(50, 60))], "cam": cam}]
    res = _score(samples, {"tok0000": [(CAR, 0.9, range(10)), (CAR, 0.8, range(50, 60))]})
    r = res.per_class["car"][0.1]
    assert (r.npos, r.tp, r.fp) == (2, 1, 1)
    # TP then FP, npos 2: rec 1/2 1/2, prec 1 1/2; np.interp gives 1 below r=1/2, 1/2 at r=1/2, 0 above
    assert r.ap == pytest.approx((39 * 0.9 + 0.4) / 90 / 0.9)


def test_ties_later_first_across_samples():
    # Two samples, one car GT each in sample 0 only; equal scores: sample 1's FP ranks first.
    samples = [{"gts": [(CAR, range(10))], "cam": ALL}, {"gts": [], "cam": ALL}]
    preds = {"tok0000": [(CAR, 0.5, range(10))], "tok0001": [(CAR, 0.5, range(500, 510))]}
    res = _score(samples, preds)
    # order FP, TP: rec 0 1, prec 0 1/2 -> precision r/2 along the recall axis
    assert res.per_class["car"][0.1].ap == pytest.approx(_ap_from(lambda r: r / 2), abs=1e-12)


def test_ties_later_first_within_a_sample_take_the_gt():
    # equal scores, same sample: instance 1 (later) is matched first and takes the only GT
    samples = [{"gts": [(CAR, range(10))], "cam": ALL}]
    preds = {"tok0000": [(CAR, 0.5, range(10)), (CAR, 0.5, range(5))]}
    res = _score(samples, preds)
    assert res.per_class["car"][0.3].matched_iou.tolist() == [0.5]


def test_running_max_keeps_the_first_of_equal_ious_and_skips_taken_gts():
    samples = [{"gts": [(CAR, [0, 1]), (CAR, [2, 3])], "cam": ALL}]
    # pred A covers half of each GT (IoU 1/3 with both): takes GT 0 (first of equal IoUs);
    # pred B (lower score) = GT 0 exactly, IoU 1 with a taken GT, so it may only match GT 1 (IoU 0)
    preds = {"tok0000": [(CAR, 0.9, [1, 2]), (CAR, 0.8, [0, 1])]}
    res = _score(samples, preds)
    r = res.per_class["car"][0.3]
    assert (r.tp, r.fp) == (1, 1) and r.matched_iou.tolist() == [pytest.approx(1 / 3)]


def test_wrong_class_and_empty_prediction_are_false_positives():
    samples = [{"gts": [(CAR, range(10))], "cam": ALL}]
    res = _score(samples, {"tok0000": [(TRUCK, 0.9, range(10)), (CAR, 0.8, [])]})
    assert res.per_class["car"][0.1].tp == 0 and res.per_class["car"][0.1].fp == 1
    assert res.per_class["truck"][0.1].fp == 1 and np.isnan(res.per_class["truck"][0.1].ap)


def test_miou_highest_score_owns_the_voxel():
    # GT: voxels 0..9 car (Occ3D 4), 10..19 barrier (Occ3D 1)
    fg = (np.arange(20), np.array([4] * 10 + [1] * 10, np.uint8))
    samples = [{"gts": [], "cam": ALL, "fg": fg}]
    # car pred 0..14 (score .9) over barrier pred 5..19 (score .5): car owns 0..14, barrier 15..19
    res = _score(samples, {"tok0000": [(BARRIER, 0.5, range(5, 20)), (CAR, 0.9, range(15))]})
    assert res.miou_counts["car"] == {"tp": 10, "fp": 5, "fn": 0}
    assert res.miou_counts["barrier"] == {"tp": 5, "fp": 0, "fn": 5}
    assert res.miou_per_class["car"] == pytest.approx(10 / 15)
    assert res.miou_per_class["barrier"] == pytest.approx(5 / 10)
    assert np.isnan(res.miou_per_class["bus"])  # neither predicted nor present: left out
    assert res.miou["mIoU_10"] == pytest.approx((10 / 15 + 5 / 10) / 2)
    assert res.miou["general"] == pytest.approx(5 / 10)


def test_crowding_levels_by_gt_count():
    def sample(n):
        return {"gts": [(CAR, [i * 16]) for i in range(n)], "cam": ALL}

    samples = [sample(20), sample(21), sample(39), sample(40)]
    preds = {"tok0000": [(CAR, 0.9, [0])], "tok0003": [(CAR, 0.9 - i / 100, [i * 16]) for i in range(9)]}
    res = _score(samples, preds)
    assert {k: v["n_samples"] for k, v in res.crowding.items()} == {"low": 1, "medium": 2, "high": 1}
    # low: 1 TP of 20 GTs -> recall 1/20 < 0.1 -> AP 0 (precision is 0 beyond recall 1/20);
    # medium: no predictions -> AP 0
    assert res.crowding["low"]["mAP"] == 0.0 and res.crowding["medium"]["mAP"] == 0.0
    # high: 9 TPs of 40 GTs -> precision 1 up to recall 0.225, 0 beyond: the 12 recall points
    # 0.11 .. 0.22 count (1 - 0.1) each -> AP = 12 * 0.9 / 90 / 0.9 = 2/15 (car is the only class with GT)
    assert res.crowding["high"]["mAP"] == pytest.approx(_ap_from(lambda r: 1.0 if r <= 0.225 else 0.0))
    assert res.crowding["high"]["mAP"] == pytest.approx(2 / 15)
    assert res.crowding["high"]["npos"]["car"] == 40


def test_caller_made_predictions_are_bounds_checked():
    from guide_bench.formats.predictions import SamplePrediction

    store = make_store([{"gts": [(CAR, range(10))], "cam": ALL}])
    bad = SamplePrediction(np.array([10]), np.array([0.5]), np.array([0, 1]), np.array([3]))
    with pytest.raises(ValueError, match="sample tok0000: prediction label outside the 10 detection classes"):
        evaluate_occupancy(store, {"tok0000": bad}, P)
    bad = SamplePrediction(np.array([0]), np.array([0.5]), np.array([0, 1]), np.array([V]))
    with pytest.raises(ValueError, match="sample tok0000: predicted voxel index outside the grid"):
        evaluate_occupancy(store, {"tok0000": bad}, P)
