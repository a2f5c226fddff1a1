"""Hand-built cases for every error type of the TIDE-style breakdown (metrics/errors.py).

GTs are 20-voxel rows along x (one y, one z), so IoUs are k/20 for a prediction of k of its
voxels. Expected APs are worked out from the protocol's AP (101 recall points, the first 11
dropped, less 0.1, / 0.9):
- one GT, list [TP]: precision 1 at every recall -> AP 1;
- one GT, list [FP, TP]: precision rises linearly from 0 at recall 0 to 0.5 at recall 1,
  p(r) = r / 2, positive after the 0.1 floor for r > 0.2: sum_{k=21}^{100} (k/200 - 0.1) = 16.2,
  / 90 points / 0.9 -> AP 0.2;
- two GTs, list [TP]: precision 1 up to recall 0.5, 0 after (right=0): 40 of the 90 points ->
  AP 4/9;
- one GT, list [FP] or []: AP 0.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from guide_bench.core.protocol import load_protocol
from metrics import accumulate, compute
from metrics.analysis import accumulate_analysis
from metrics.errors import FP_TYPES, error_breakdown, fp_types
from metrics.occupancy import pooled_order
from tests.metrics_helpers import V, block, make_store, to_sample_predictions

P = load_protocol()
CAR, TRUCK = P.detection_classes.index("car"), P.detection_classes.index("truck")
THS = ("0.1", "0.2", "0.3")


def row(x0, n=20):
    """n voxels x0..x0+n-1 at y = 100, z = 8."""
    return block(x0, x0 + n, 100, 101, 8, 9)


def run(gts, preds):
    """Error breakdown of one sample (camera sees everything)."""
    store = make_store([{"gts": gts, "cam": np.ones(V, bool)}])
    sp = to_sample_predictions({"tok0000": preds})
    a = accumulate_analysis(store, sp, P)
    return error_breakdown(a, P), a, compute(accumulate(store, sp, P), P)


def counts(e, t, cls="car"):
    c = dict(e["counts"][t][cls])
    return {k: v for k, v in c.items() if v}


def test_background_fixed_by_removing_it():
    g = row(10)
    e, _, r = run([(CAR, g)], [(CAR, 0.9, row(100)), (CAR, 0.5, g)])
    for t in THS:
        assert counts(e, t) == {"tp": 1, "background": 1}
        assert e["AP"]["car"][t] == pytest.approx(0.2)  # [FP, TP], one GT
        assert e["AP_fixed"]["background"]["car"][t] == pytest.approx(1.0)  # [TP]
    assert r.mAP_occ["10"] == pytest.approx(0.2)
    assert e["dmAP_occ"]["background"]["10"] == pytest.approx(0.8)
    assert e["dmAP_occ"]["background"]["8"] == pytest.approx(0.8)
    assert math.isnan(e["dmAP_occ"]["background"]["general"])  # no barrier / cone GT
    for other in ("classification", "localisation", "both", "duplicate", "missed"):
        assert e["dmAP_occ"][other]["10"] == 0.0


def test_duplicate_is_an_fp_overlapping_a_taken_gt():
    g1, g2 = row(10), row(40)
    dup = g1[:16]  # IoU 16/20 = 0.8 with g1, already taken by the 0.9 prediction
    e, a, _ = run([(CAR, g1), (CAR, g2)], [(CAR, 0.9, g1), (CAR, 0.8, dup), (CAR, 0.7, g2)])
    for t in THS:
        assert counts(e, t) == {"tp": 2, "duplicate": 1}
        assert e["AP_fixed"]["duplicate"]["car"][t] == pytest.approx(1.0)  # [TP, TP], two GTs
    assert a.pred_same_iou[1] == pytest.approx(0.8) and a.pred_iou[1, 0] == 0.0  # nothing left untaken
    assert e["dmAP_occ"]["duplicate"]["10"] == pytest.approx(1.0 - e["mAP_occ"]["10"])
    assert e["dmAP_occ"]["duplicate"]["10"] > 0


def test_localisation_only_above_the_background_threshold():
    g = row(10)
    part = g[:5]  # IoU 5/20 = 0.25: TP at 0.1 and 0.2, localisation error at 0.3
    e, _, r = run([(CAR, g)], [(CAR, 0.9, part)])
    assert counts(e, "0.1") == counts(e, "0.2") == {"tp": 1}
    assert counts(e, "0.3") == {"localisation": 1, "missed": 1}
    assert r.mAP_occ["10"] == pytest.approx((1 + 1 + 0) / 3)
    assert e["AP_fixed"]["localisation"]["car"]["0.3"] == pytest.approx(1.0)  # becomes the TP of g
    assert e["dmAP_occ"]["localisation"]["10"] == pytest.approx(1 / 3)
    assert e["dmAP_occ"]["missed"]["10"] == 0.0  # a class with no TP keeps AP 0 under the missed oracle


def test_localisation_on_a_taken_gt_is_removed_not_credited():
    g = row(10)
    e, _, _ = run([(CAR, g)], [(CAR, 0.95, g), (CAR, 0.9, g[:5])])  # second: IoU 0.25 with the taken g
    assert counts(e, "0.3") == {"tp": 1, "localisation": 1}
    assert counts(e, "0.1") == {"tp": 1, "duplicate": 1}  # IoU 0.25 > 0.1 with a taken GT
    assert e["AP_fixed"]["localisation"]["car"]["0.3"] == pytest.approx(1.0)  # [TP] only


def test_classification_moves_the_prediction_to_the_gt_class():
    gc, gt = row(10), row(40)
    # car prediction exactly on the truck GT: IoU 1 with another class, 0 with every car
    e, _, r = run([(CAR, gc), (TRUCK, gt)], [(CAR, 0.9, gt), (CAR, 0.5, gc)])
    for t in THS:
        assert counts(e, t) == {"tp": 1, "classification": 1}
        assert counts(e, t, "truck") == {"missed": 1}
        assert e["AP_fixed"]["classification"]["car"][t] == pytest.approx(1.0)  # [TP]
        assert e["AP_fixed"]["classification"]["truck"][t] == pytest.approx(1.0)  # gains it as a TP
    assert r.mAP_occ["10"] == pytest.approx((0.2 + 0.0) / 2)
    assert e["dmAP_occ"]["classification"]["10"] == pytest.approx(0.9)
    assert e["dmAP_occ"]["false_positives"]["10"] == pytest.approx((1.0 + 0.0) / 2 - 0.1)
    assert e["dmAP_occ"]["missed"]["10"] == pytest.approx(0.0)  # truck has no TP: stays 0


def test_both_is_wrong_class_and_poorly_localised():
    gc, gt = row(10), row(40)
    three = gt[:3]  # IoU 3/20 = 0.15 with the truck GT: classification at 0.1, both at 0.2 and 0.3
    e, _, r = run([(CAR, gc), (TRUCK, gt)], [(CAR, 0.9, three), (CAR, 0.5, gc), (TRUCK, 0.4, gt)])
    assert counts(e, "0.1") == {"tp": 1, "classification": 1}
    assert counts(e, "0.2") == counts(e, "0.3") == {"tp": 1, "both": 1}
    assert r.mAP_occ["10"] == pytest.approx((0.2 + 1.0) / 2)
    # both fixed at 0.2 and 0.3 only: mAP_t (0.6, 1, 1)
    assert e["dmAP_occ"]["both"]["10"] == pytest.approx((0.6 + 1 + 1) / 3 - 0.6)
    # classification fixed at 0.1 only; the truck GT is taken, so nothing moves to truck
    assert e["dmAP_occ"]["classification"]["10"] == pytest.approx((1 + 0.6 + 0.6) / 3 - 0.6)
    assert e["AP_fixed"]["classification"]["truck"]["0.1"] == pytest.approx(1.0)


def test_missed_gt_leaves_npos():
    g1, g2 = row(10), row(40)
    e, _, r = run([(CAR, g1), (CAR, g2)], [(CAR, 0.9, g1)])
    for t in THS:
        assert counts(e, t) == {"tp": 1, "missed": 1}
        assert e["AP"]["car"][t] == pytest.approx(4 / 9)
    assert e["dmAP_occ"]["missed"]["10"] == pytest.approx(1 - 4 / 9)
    assert r.mAP_occ["10"] == pytest.approx(4 / 9)


def test_hidden_gt_is_always_missed():
    g = row(10)
    cam = np.ones(V, bool)
    cam[g] = False  # every voxel outside mask_camera: the GT keeps an empty set
    store = make_store([{"gts": [(CAR, g)], "cam": cam}])
    sp = to_sample_predictions({"tok0000": [(CAR, 0.9, g)]})
    e = error_breakdown(accumulate_analysis(store, sp, P), P)
    assert counts(e, "0.1") == {"background": 1, "missed": 1}


def test_types_partition_the_false_positives():
    """Every FP gets exactly one type; the type follows the definitions on random IoUs."""
    from tests.metrics_helpers import random_case

    store, preds = random_case(3)
    a = accumulate_analysis(store, to_sample_predictions(preds), P)
    codes = fp_types(a, 0.1)
    for t, thr in enumerate(a.thresholds):
        fp = a.pred_match[:, t] < 0
        assert np.array_equal(codes[:, t] >= 0, fp)
        same, other = a.pred_same_iou[fp], a.pred_other_iou[fp]
        c = codes[fp, t]
        want = np.where(same > thr, FP_TYPES.index("duplicate"),
                        np.where(other > thr, FP_TYPES.index("classification"),
                                 np.where(same > 0.1, FP_TYPES.index("localisation"),
                                          np.where(other > 0.1, FP_TYPES.index("both"),
                                                   FP_TYPES.index("background")))))
        assert np.array_equal(c, want)
        if thr == 0.1:
            assert not np.any(np.isin(c, [FP_TYPES.index("localisation"), FP_TYPES.index("both")]))


def _insert_positions_loop(a, later_first, kept, added):
    """Reference: per added row, count the kept rows strictly before it, one comparison at a time."""
    pos = []
    for r in added:
        before = 0
        for k in kept:
            if a.pred_score[k] != a.pred_score[r]:
                before += a.pred_score[k] > a.pred_score[r]
            else:
                kk, rr = (a.pred_sample[k], a.pred_inst[k]), (a.pred_sample[r], a.pred_inst[r])
                before += (kk > rr) if later_first else (kk < rr)
        pos.append(before)
    return np.array(pos, np.int64)


@pytest.mark.parametrize("seed", [0, 3])
def test_insert_positions_equal_a_pairwise_count_with_many_ties(seed):
    from metrics.errors import ClassLists
    from tests.metrics_helpers import random_case

    store, preds = random_case(seed, n_samples=16)
    tied = {t: [(lab, round(score, 1), v) for lab, score, v in p] for t, p in preds.items()}  # many ties
    a = accumulate_analysis(store, to_sample_predictions(tied), P)
    lists = ClassLists(a, P)
    rng = np.random.default_rng(seed)
    n_ties = 0
    for c in range(len(P.detection_classes)):
        o = lists.orders[c]
        if len(o) < 4:
            continue
        pick = rng.random(len(o)) < 0.3
        kept, added = o[~pick], o[pick]
        want = _insert_positions_loop(a, lists.later_first, kept, added)
        assert np.array_equal(lists.insert_positions(kept, added), want)
        n_ties += len(o) - len(np.unique(a.pred_score[o]))
    assert n_ties > 10                                              # ties were exercised


@pytest.mark.parametrize("seed", range(4))
def test_classification_oracle_insertion_equals_a_full_resort(seed):
    """Inserting the reclassified TPs by rank gives the list a full pooled re-sort gives."""
    from metrics.errors import ClassLists
    from tests.metrics_helpers import random_case

    store, preds = random_case(seed, n_samples=16)
    a = accumulate_analysis(store, to_sample_predictions(preds), P)
    lists = ClassLists(a, P)
    n_added = 0
    for c in range(len(P.detection_classes)):
        for t in range(len(a.thresholds)):
            o = lists.orders[c]
            tp, code = lists.lists(c, t)
            keep = code != FP_TYPES.index("classification")
            added = lists.reclassified(c, t)
            n_added += len(added)
            fast = np.insert(tp[keep], lists.insert_positions(o[keep], added), True)
            rows = np.concatenate([o[keep], added])
            flags = np.concatenate([tp[keep], np.ones(len(added), bool)])
            resort = pooled_order(a.pred_score[rows], a.pred_sample[rows], a.pred_inst[rows],
                                  lists.later_first)
            assert np.array_equal(fast, flags[resort])
    assert n_added > 0


@pytest.mark.parametrize("later_first", [True, False])
def test_class_orders_equal_a_sort_of_each_class_alone(later_first):
    """The one pooled sort restricted to a class gives that class's own sort, ties included."""
    from metrics.analysis import class_orders, pooled_ranks
    from tests.metrics_helpers import random_case

    store, preds = random_case(1, n_samples=16)
    tied = {t: [(lab, round(score, 1), v) for lab, score, v in p] for t, p in preds.items()}
    a = accumulate_analysis(store, to_sample_predictions(tied), P)
    orders = class_orders(a, later_first)
    for c in range(len(a.class_names)):
        rows = np.flatnonzero(a.pred_label == c)
        want = rows[pooled_order(a.pred_score[rows], a.pred_sample[rows], a.pred_inst[rows], later_first)]
        assert np.array_equal(orders[c], want)
        assert np.array_equal(rows[np.argsort(pooled_ranks(a, later_first)[1][rows])], want)
    assert sum(len(o) for o in orders) == len(a.pred_label) > 20
