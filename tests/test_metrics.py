"""mAP_occ, mIoU and crowding against the plain restatement (benchmarks/reference/occupancy_eval.py)."""

import dataclasses

import numpy as np
import pytest

from benchmarks.reference.occupancy_eval import reference_crowding, reference_map, reference_miou
from guide_bench.core.protocol import load_protocol
from metrics import accumulate, compute, evaluate_occupancy
from tests.metrics_helpers import random_case, to_sample_predictions

P = load_protocol()


def _close(a, b, tol=1e-9):
    if np.isnan(a) or np.isnan(b):
        return np.isnan(a) and np.isnan(b)
    return abs(a - b) <= tol


def _check_against_reference(store, preds, protocol):
    res = evaluate_occupancy(store, to_sample_predictions(preds), protocol)
    ref = reference_map(store, preds, protocol)
    for c in protocol.detection_classes:
        for t in protocol.occupancy_map.iou_thresholds:
            r = res.per_class[c][t]
            assert r.npos == ref["npos"][c]
            assert r.tp == ref["tp"][c][t], (c, t)
            assert _close(r.ap, ref["AP"][c][t]), (c, t, r.ap, ref["AP"][c][t])
    for k in protocol.occupancy_map.class_sets:
        assert _close(res.mAP_occ[k], ref["mAP_occ"][k])
        for t in protocol.occupancy_map.iou_thresholds:
            assert _close(res.mAP[k][t], ref["mAP"][k][t])
    mi = reference_miou(store, preds, protocol)
    for c in protocol.miou.classes:
        assert _close(res.miou_per_class[c], mi["per_class"][c]), c
        assert tuple(res.miou_counts[c].values()) == mi["counts"][c]
    assert _close(res.miou["mIoU_10"], mi["mIoU"]) and _close(res.miou["general"], mi["general"])
    return res


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_equals_reference_on_random_predictions(seed):
    store, preds = random_case(seed)
    res = _check_against_reference(store, preds, P)
    # the generator leaves classes 2 (construction_vehicle), 4 (trailer), 7 (bicycle) without GT
    assert res.classes_without_gt == ["construction_vehicle", "trailer", "bicycle"]
    assert np.isnan(res.per_class["trailer"][0.1].ap)
    assert res.summary()["AP"]["trailer"]["0.1"] is None


def test_equals_reference_with_earlier_first_ties():
    occ = dataclasses.replace(P.occupancy_map, tie_order="earlier_first")
    proto = dataclasses.replace(P, occupancy_map=occ)
    store, preds = random_case(7)
    _check_against_reference(store, preds, proto)


def test_crowding_levels_equal_reference():
    store, preds = random_case(11, n_samples=9, crowd=True, max_gt=45)
    res = evaluate_occupancy(store, to_sample_predictions(preds), P)
    ref = reference_crowding(store, preds, P)
    for lvl in ("low", "medium", "high"):
        assert res.crowding[lvl]["n_samples"] == ref[lvl]["n_samples"]
        assert _close(res.crowding[lvl]["mAP"], ref[lvl]["mAP"]), lvl
    assert sum(res.crowding[lvl]["n_samples"] for lvl in ref) == store.n_samples


def test_shard_merge_equals_scoring_at_once():
    store, preds = random_case(5, n_samples=16)
    sp = to_sample_predictions(preds)
    whole = compute(accumulate(store, sp, P), P)
    a = accumulate(store, sp, P, samples=range(0, 7))
    b = accumulate(store, sp, P, samples=range(7, 16))
    for merged in (a.merge(b), b.merge(a)):  # order of shards must not matter (tie keys kept)
        res = compute(merged, P)
        assert res.summary() == whole.summary()
        for c in P.detection_classes:
            for t in P.occupancy_map.iou_thresholds:
                np.testing.assert_array_equal(res.per_class[c][t].precision, whole.per_class[c][t].precision)
    with pytest.raises(ValueError, match="share samples"):
        a.merge(a)


def test_overlapping_gt_sets_use_the_pairwise_path():
    """A malformed store whose GT sets share voxels is still scored exactly (slow path)."""
    from tests.metrics_helpers import make_store

    cam = np.ones(200 * 200 * 16, bool)
    store = make_store([{"gts": [(0, [1, 2, 3, 4]), (0, [3, 4, 5, 6])], "cam": cam}])
    preds = {"tok0000": [(0, 0.9, [3, 4, 5]), (0, 0.8, [1, 2, 3]), (0, 0.7, [3, 4])]}
    _check_against_reference(store, preds, P)
