"""``guide-bench score`` and ``compare`` end to end on a small random store."""

import json

import numpy as np
import pytest

from benchmarks.reference.occupancy_eval import reference_map, reference_miou
from guide_bench.cli import main
from guide_bench.core.protocol import load_protocol
from tests.metrics_helpers import random_case, write_case, write_preds

P = load_protocol()


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    d = tmp_path_factory.mktemp("score")
    store, preds = random_case(21, n_samples=12)
    write_case(d, store, preds)
    worse = {t: [(lbl, s, v[: len(v) // 3]) for lbl, s, v in plist] for t, plist in preds.items()}
    write_preds(d / "worse.pkl", dict(list(worse.items())[:-1]))  # one sample left out
    return d, store, preds


def test_score_writes_summary_in_the_agreed_layout(case, capsys):
    d, store, preds = case
    rc = main(["score", str(d / "preds.pkl"), "--gt", str(d / "gt"), "--out", str(d / "out"),
               "--no-progress", "--bootstrap", "20"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "mAP_occ" in out and "classes without GT" in out
    s = json.loads((d / "out" / "metrics_summary.json").read_text())
    assert s["schema"] == "guide-bench-metrics-summary" and s["schema_version"] == 1
    assert s["protocol"]["name"] == "guide-occ-v1" and s["voxel_size"] == 0.4 and s["n_samples"] == 12
    assert set(s["inputs"]) == {"predictions", "gt_store"} and len(s["inputs"]["gt_store"]["sha256"]) == 64
    occ = s["occupancy"]
    assert set(occ) == {"mAP_occ", "mAP", "AP", "classes_without_gt", "miou", "crowding"}
    assert set(occ["mAP_occ"]) == {"10", "8", "general"} and set(occ["mAP"]["8"]) == {"0.1", "0.2", "0.3"}
    assert set(occ["crowding"]["low"]) == {"n_samples", "mAP_0.1"}
    assert s["detection"] is None and s["tracking"] is None
    ref = reference_map(store, preds, P)
    assert occ["mAP_occ"]["10"] == pytest.approx(ref["mAP_occ"]["10"], abs=1e-9)
    assert occ["AP"]["car"]["0.2"] == pytest.approx(ref["AP"]["car"][0.2], abs=1e-9)
    assert occ["AP"]["trailer"]["0.1"] is None and "trailer" in occ["classes_without_gt"]
    assert occ["miou"]["mIoU_10"] == pytest.approx(reference_miou(store, preds, P)["mIoU"], abs=1e-9)
    lo, hi = s["bootstrap"]["ci95"]["occupancy.mAP_occ.10"]
    assert lo <= hi and s["bootstrap"]["n"] == 20 and s["bootstrap"]["unit"] == "scene"
    det = json.loads((d / "out" / "metrics_details.json").read_text())
    car = det["occupancy"]["per_class"]["car"]["0.1"]
    assert len(car["precision"]) == 101 and car["tp"] + car["fp"] == car["n_pred"]
    assert set(det["occupancy"]["miou"]["car"]) == {"tp", "fp", "fn", "IoU"}
    smp = det["occupancy"]["samples"]
    assert smp["id"] == store.sample_token.tolist() and smp["n_gt"] == np.diff(store.inst_offsets).tolist()
    assert all(lvl == P.crowding.level(n) for lvl, n in zip(smp["crowding_level"], smp["n_gt"]))


def test_missing_samples_error_or_allowed(case, capsys):
    d, store, _ = case
    rc = main(["score", str(d / "worse.pkl"), "--gt", str(d / "gt"), "--out", str(d / "o2"), "--no-progress"])
    assert rc == 1
    assert "1 sample(s) of the split have no predictions" in capsys.readouterr().err
    rc = main(["score", str(d / "worse.pkl"), "--gt", str(d / "gt"), "--out", str(d / "o2"), "--no-progress",
               "--allow-missing"])
    assert rc == 0 and "1 of 12 samples have no predictions" in capsys.readouterr().out
    s = json.loads((d / "o2" / "metrics_summary.json").read_text())
    assert s["n_samples_without_predictions"] == 1


def test_compare_paired_bootstrap(case, capsys):
    d, _, _ = case
    rc = main(["compare", str(d / "preds.pkl"), str(d / "preds.pkl"), "--gt", str(d / "gt"), "--n", "30",
               "--no-progress", "--out", str(d / "cmp_same")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "A-B 0.00 (95% CI [0.00, 0.00]" in out and "no significant difference" in out  # exact zeros
    rc = main(["compare", str(d / "preds.pkl"), str(d / "worse.pkl"), "--gt", str(d / "gt"), "--n", "30",
               "--no-progress", "--allow-missing", "--out", str(d / "cmp")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "occupancy.mAP_occ.10: A 7.54  B 2.52  A-B +5.02 (95% CI [+4.11, +10.11]" in out
    assert "A beats B" in out


def test_bootstrap_identity_weights_reproduce_the_point_estimate(case):
    from metrics import accumulate, compute
    from metrics.bootstrap import _Prepared
    from tests.metrics_helpers import to_sample_predictions

    d, store, preds = case
    stats = accumulate(store, to_sample_predictions(preds), P)
    res = compute(stats, P).summary()
    vals = _Prepared(stats, P).values(np.ones(stats.n_samples, np.int64))
    assert vals["occupancy.mAP_occ.10"] == pytest.approx(res["mAP_occ"]["10"], abs=1e-12)
    assert vals["occupancy.miou.mIoU_10"] == pytest.approx(res["miou"]["mIoU_10"], abs=1e-12)
    got = vals["occupancy.crowding.low.mAP_0.1"]
    assert got == pytest.approx(res["crowding"]["low"]["mAP_0.1"], abs=1e-12)
    # doubling every scene doubles every mIoU count (tp, pred and gt alike): mIoU unchanged
    twice = _Prepared(stats, P).values(np.full(stats.n_samples, 2, np.int64))
    assert twice["occupancy.miou.mIoU_10"] == pytest.approx(res["miou"]["mIoU_10"], abs=1e-12)


def test_bootstrap_weight_two_is_the_split_taken_twice(case):
    """Weights of 2 give the APs of the split with every sample duplicated; the AP curve is not
    invariant under doubling, so this compares with compute() on the duplicated statistics.
    Scores are made distinct so each copy sits next to its original in the pooled order, as
    the bootstrap assumes (random_case's scores tie)."""
    import dataclasses

    from metrics import accumulate, compute
    from metrics.bootstrap import _Prepared
    from tests.metrics_helpers import to_sample_predictions

    d, store, preds = case
    stats = accumulate(store, to_sample_predictions(preds), P)
    n_pred = len(stats.pred_score)
    stats = dataclasses.replace(stats, pred_score=np.random.default_rng(0).permutation(n_pred) / n_pred)
    shift = int(stats.sample_index.max()) + 1
    copy = dataclasses.replace(stats, sample_index=stats.sample_index + shift,
                               pred_sample=stats.pred_sample + shift)
    doubled = compute(stats.merge(copy), P).summary()
    once = _Prepared(stats, P).values(np.ones(stats.n_samples, np.int64))
    twice = _Prepared(stats, P).values(np.full(stats.n_samples, 2, np.int64))
    assert twice["occupancy.mAP_occ.10"] == pytest.approx(doubled["mAP_occ"]["10"], abs=1e-12)
    assert twice["occupancy.mAP_occ.10"] != pytest.approx(once["occupancy.mAP_occ.10"], abs=1e-6)
    got = twice["occupancy.crowding.low.mAP_0.1"]
    assert got == pytest.approx(doubled["crowding"]["low"]["mAP_0.1"], abs=1e-12)
