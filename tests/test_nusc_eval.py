"""Pins the nuScenes detection / tracking path: results JSON rules, the devkit wrappers and the
faster tracking metrics (metrics/nusc_results.py, nusc_eval.py, nusc_tracking.py)."""

from __future__ import annotations

import json
import logging
import re
from collections import defaultdict

import numba
import numpy as np
import pytest
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.detection.data_classes import DetectionBox
from nuscenes.eval.detection.evaluate import DetectionEval
from nuscenes.eval.tracking.data_classes import TrackingBox
from nuscenes.eval.tracking.evaluate import TrackingEval
from nuscenes.utils.data_classes import Box
from pyquaternion import Quaternion

from guide_bench.core.protocol import load_protocol
from metrics import nusc_eval as ne
from metrics import nusc_results as nr
from metrics import nusc_tracking as nt
from metrics.summary import nan_to_null

P = load_protocol()


def _pose(rng):
    q = Quaternion(axis=rng.normal(size=3), angle=rng.uniform(-0.2, 0.2)) * Quaternion(
        axis=[0, 0, 1], angle=rng.uniform(-np.pi, np.pi))
    return rng.uniform(-500, 500, 3), q


def test_ego_to_global_matches_devkit_box_transform():
    rng = np.random.default_rng(0)
    for _ in range(20):
        t, q = _pose(rng)
        boxes = np.column_stack([rng.uniform(-40, 40, (5, 3)), rng.uniform(0.5, 10, (5, 3)),
                                 rng.uniform(-np.pi, np.pi, 5), rng.normal(size=(5, 2))])
        g = nr.ego_boxes_to_global(boxes, t, q.elements)
        for i, b in enumerate(boxes):
            # devkit: a box in the ego frame, rotated then translated by the ego pose.
            box = Box(b[:3], [b[4], b[3], b[5]], Quaternion(axis=[0, 0, 1], angle=b[6]),
                      velocity=(b[7], b[8], 0.0))
            box.rotate(q)
            box.translate(t)
            np.testing.assert_allclose(g["translation"][i], box.center, atol=1e-9)
            np.testing.assert_allclose(g["size"][i], box.wlh)
            np.testing.assert_allclose(g["velocity"][i], box.velocity[:2], atol=1e-12)
            # same rotation (q and -q are one rotation)
            assert abs(abs(np.dot(g["rotation"][i], box.orientation.elements)) - 1) < 1e-12
            assert g["rotation"][i][0] >= 0


def _samples(n, scene="sc", t0=1_532_402_927_647_951, dt=500_000):
    q = np.array([1.0, 0, 0, 0])
    return [nr.SampleInfo(f"s{i}", scene, t0 + i * dt, np.zeros(3), q) for i in range(n)]


def _dets(n, labels=None, **extra):
    rng = np.random.default_rng(n)
    boxes = np.column_stack([rng.uniform(-30, 30, (n, 3)), np.full((n, 3), 2.0), np.zeros((n, 3))])
    d = {"boxes": boxes, "labels": np.zeros(n, int) if labels is None else np.asarray(labels),
         "scores": np.linspace(0.9, 0.1, n)}
    d.update(extra)
    return d


def test_results_every_sample_present_top_limit_and_default_attributes():
    samples = _samples(3)
    n = P.detection.max_boxes_per_sample + 7
    det = _dets(n, labels=np.arange(n) % len(P.detection_classes))
    det["scores"] = np.random.default_rng(1).permutation(n) / n
    res = nr.build_results({"s1": det}, samples, "detection", P)["results"]
    assert set(res) == {"s0", "s1", "s2"} and res["s0"] == [] and res["s2"] == []
    assert len(res["s1"]) == P.detection.max_boxes_per_sample
    kept = sorted(b["detection_score"] for b in res["s1"])
    assert kept[0] == np.sort(det["scores"])[7]  # the 7 lowest scores dropped
    for b in res["s1"]:
        assert b["attribute_name"] == P.detection.default_attributes[b["detection_name"]]


def test_tracking_results_filter_score_and_classes():
    samples = _samples(1)
    names = list(P.detection_classes)
    labels = [names.index(c) for c in ("car", "barrier", "pedestrian", "car")]
    det = _dets(4, labels=labels, scores=np.array([0.9, 0.9, 0.5, 0.9]),
                cls_scores=np.array([0.5, 0.9, 0.5, 0.1]), track_ids=np.array([3, 4, 5, 6]))
    res = nr.build_results({"s0": det}, samples, "tracking", P)["results"]["s0"]
    # barrier is not a tracking class; the last car's classification score is below 0.2.
    assert [(b["tracking_name"], b["tracking_id"]) for b in res] == [("car", "3"), ("pedestrian", "5")]
    with pytest.raises(ValueError, match="track_ids"):
        nr.build_results({"s0": _dets(2)}, samples, "tracking", P)


def test_results_bad_input_named():
    samples = _samples(2)
    with pytest.raises(ValueError, match="not in the evaluated split"):
        nr.build_results({"zz": _dets(1)}, samples, "detection", P)
    bad = _dets(2)
    bad["boxes"] = bad["boxes"][:, :7]
    with pytest.raises(ValueError, match=r"sample s0.*\(D, 9\)"):
        nr.build_results({"s0": bad}, samples, "detection", P)
    with pytest.raises(ValueError, match="labels"):
        nr.build_results({"s0": _dets(2, labels=[0, 10])}, samples, "detection", P)
    with pytest.raises(ValueError, match="'scores' has 3 values for 2 boxes"):
        nr.build_results({"s0": _dets(2, scores=np.ones(3))}, samples, "detection", P)


@pytest.mark.parametrize("dt", [0.5, 500, 500_000_000])
def test_timestamps_not_microseconds(dt):
    with pytest.raises(ValueError, match="microseconds"):
        nr.check_timestamps(_samples(4, t0=0, dt=dt), "db")
    nr.check_timestamps(_samples(4), "db")  # real nuScenes spacing passes


def test_results_file_missing_and_extra_samples(tmp_path):
    samples = _samples(3)
    path = tmp_path / "r.json"
    path.write_text(json.dumps({"meta": {}, "results": {"s0": [], "s1": []}}))
    with pytest.raises(ValueError, match=r"1 of 3 samples .* missing.*s2"):
        nr.check_results_file(path, samples, "detection", P)
    path.write_text(json.dumps({"meta": {}, "results": {"s0": [], "s1": [], "s2": [], "x": []}}))
    with pytest.raises(ValueError, match="not in the split"):
        nr.check_results_file(path, samples, "detection", P)
    path.write_text(json.dumps({"meta": {}, "results": {"s0": [{"tracking_name": "barrier"}], "s1": [],
                                                        "s2": []}}))
    with pytest.raises(ValueError, match="tracking_name 'barrier'"):
        nr.check_results_file(path, samples, "tracking", P)


# --------------------------------------------------------------------- devkit on hand-made boxes


def _det_box(token, x, name, score=-1.0, attr="vehicle.parked", vel=(1.0, 0.0)):
    return DetectionBox(sample_token=token, translation=(x, 5.0, 1.0), size=(2.0, 4.0, 1.5),
                        rotation=(1.0, 0.0, 0.0, 0.0), velocity=vel, ego_translation=(x, 5.0, 1.0),
                        num_pts=10, detection_name=name, detection_score=score, attribute_name=attr)


def _detection_eval(gt, pred):
    ev = object.__new__(DetectionEval)  # the devkit's evaluate() on our boxes, no database
    ev.cfg, ev.gt_boxes, ev.pred_boxes, ev.verbose = config_factory("detection_cvpr_2019"), gt, pred, False
    return ev


def test_detection_gt_copy_scores_one_and_absent_classes_reported(caplog):
    gt, pred = EvalBoxes(), EvalBoxes()
    for s in range(4):
        gt.add_boxes(f"s{s}", [_det_box(f"s{s}", 3.0 * k, "car") for k in range(3)])
        pred.add_boxes(f"s{s}", [_det_box(f"s{s}", 3.0 * k, "car", score=0.9) for k in range(3)])
    with caplog.at_level(logging.WARNING):
        out = ne.detection_from_eval(_detection_eval(gt, pred))
    assert out["per_class_AP"]["car"] == pytest.approx(1.0)
    # the devkit's trap: 9 classes without GT score AP 0 and mAP averages over all 10
    assert out["mAP"] == pytest.approx(1 / 10)
    assert out["classes_without_gt"] == [c for c in config_factory("detection_cvpr_2019").class_names
                                         if c != "car"]
    assert "classes without GT" in caplog.text
    car = out["per_class_tp_errors"]["car"]
    assert car["ATE"] == 0 and car["AVE"] == 0 and car["AAE"] == 0 and car["ASE"] == pytest.approx(0)
    # absent classes count as the worst TP error 1 in the devkit's means: mATE = (0 + 9 * 1) / 10
    assert out["mATE"] == pytest.approx(9 / 10)
    assert set(out["per_class_AP_dist"]["car"]) == {"0.5", "1.0", "2.0", "4.0"}


def test_detection_perturbed_equals_direct_devkit():
    rng = np.random.default_rng(3)
    gt, pred = EvalBoxes(), EvalBoxes()
    for s in range(6):
        gt.add_boxes(f"s{s}", [_det_box(f"s{s}", 5.0 * k, name) for k, name in
                               enumerate(["car", "truck", "pedestrian"])])
        pred.add_boxes(f"s{s}", [
            _det_box(f"s{s}", 5.0 * k + rng.normal(0, 1), name, score=float(rng.random()))
            for k, name in enumerate(["car", "truck", "car"])])
    out = ne.detection_from_eval(_detection_eval(gt, pred))
    metrics, _ = _detection_eval(gt, pred).evaluate()
    direct = metrics.serialize()
    assert out["mAP"] == direct["mean_ap"] and out["NDS"] == direct["nd_score"]
    assert out["mATE"] == direct["tp_errors"]["trans_err"]
    assert 0 < out["per_class_AP"]["car"] < 1 and out["per_class_AP"]["pedestrian"] == 0


def _tracks(gt, n_t=8, jitter=0.0, swap_at=None):
    config_factory("tracking_nips_2019")  # the devkit's TrackingBox checks names against a global it sets
    rng = np.random.default_rng(5)
    tr = defaultdict(lambda: defaultdict(list))
    for t in range(n_t):
        for k in range(3):
            tid = str(k)
            if swap_at is not None and t >= swap_at and k < 2:
                tid = str(1 - k)  # an identity switch between tracks 0 and 1
            tr["scene"][t * 500_000].append(TrackingBox(
                sample_token=f"s{t}", translation=(6.0 * k + 0.5 * t + jitter * rng.normal(), 0.0, 0.0),
                size=(2.0, 4.0, 1.5), rotation=(1.0, 0.0, 0.0, 0.0), velocity=(1.0, 0.0), tracking_id=tid,
                tracking_name="car", tracking_score=-1.0 if gt else 0.8))
    return tr


def _tracking_eval(gt, pred, tmp_path):
    ev = object.__new__(TrackingEval)
    ev.cfg, ev.tracks_gt, ev.tracks_pred = config_factory("tracking_nips_2019"), gt, pred
    ev.verbose, ev.output_dir, ev.render_classes = False, str(tmp_path), None
    return ev


def test_tracking_gt_copy_and_identity_switch(tmp_path):
    out = ne.tracking_from_eval(_tracking_eval(_tracks(True), _tracks(False), tmp_path))
    assert out["AMOTA"] == 1.0 and out["IDS"] == 0 and out["MOTA"] == 1.0
    assert out["per_class"]["car"]["AMOTA"] == 1.0
    assert np.isnan(out["per_class"]["bus"]["AMOTA"]) and "bus" in out["classes_without_gt"]
    switched = ne.tracking_from_eval(_tracking_eval(_tracks(True), _tracks(False, swap_at=4), tmp_path))
    assert switched["IDS"] == 2  # both tracks change identity once
    assert switched["MOTA"] == pytest.approx(1 - 2 / 24)  # 24 GT boxes, 2 switches, no FP / FN


def test_nan_to_null():
    got = nan_to_null({"a": float("nan"), "b": [np.float32(0.5), np.int64(2)]})
    assert got == {"a": None, "b": [0.5, 2]}
    assert nan_to_null((np.float64("inf"),)) == [float("inf")]  # left for the strict dump to refuse


# --------------------------------------------------------------------- the synthetic nuScenes dataset


@pytest.fixture(scope="module")
def synth_nusc(tmp_path_factory):
    synth = pytest.importorskip("guide_bench.synth")
    root = tmp_path_factory.mktemp("synth")
    synth.generate(root, P, "tiny", seed=0)
    return ne.load_nusc(root, "v1.0-trainval")


def _gt_copy(nusc, samples, jitter=0.0, seed=0):
    """The split's GT boxes taken to the ego frame (inverse of the conversion under test),
    with their devkit velocities, GT attributes and instance ids as track ids."""
    rng = np.random.default_rng(seed)
    names = list(P.detection_classes)
    dets, attrs = {}, {}
    attr_name = {a["token"]: a["name"] for a in nusc.attribute}
    inst_index = {r["token"]: i for i, r in enumerate(nusc.instance)}
    for s in samples:
        R = Quaternion(s.rotation).rotation_matrix
        q_inv = Quaternion(s.rotation).inverse
        boxes, labels, tids, att = [], [], [], []
        for tok in nusc.get("sample", s.token)["anns"]:
            ann = nusc.get("sample_annotation", tok)
            name = P.category_to_detection.get(ann["category_name"])
            if name is None or ann["num_lidar_pts"] + ann["num_radar_pts"] == 0:
                continue  # the devkit drops GT without points; a copy of it would be a false positive
            c = R.T @ (np.asarray(ann["translation"]) - s.translation)
            yaw = (q_inv * Quaternion(ann["rotation"])).yaw_pitch_roll[0]
            v = nusc.box_velocity(tok)
            v = np.zeros(3) if np.any(np.isnan(v)) else v
            v_ego = (R.T @ np.array([v[0], v[1], 0.0]))[:2]
            w, ln, h = ann["size"]
            c = c + rng.normal(0, jitter, 3) * np.array([1, 1, 0])
            boxes.append([*c, ln, w, h, yaw, *v_ego])
            labels.append(names.index(name))
            tids.append(inst_index[ann["instance_token"]])
            att.append(attr_name[ann["attribute_tokens"][0]] if ann["attribute_tokens"] else "")
        n = len(boxes)
        dets[s.token] = {"boxes": np.asarray(boxes).reshape(n, 9), "labels": np.asarray(labels, int),
                         "scores": np.linspace(0.9, 0.5, n) if n else np.zeros(0),
                         "track_ids": np.asarray(tids, int)}
        attrs[s.token] = att
    return dets, attrs


def test_synth_gt_copy_scores_one(synth_nusc, tmp_path):
    samples = nr.split_samples(synth_nusc, "val")
    dets, attrs = _gt_copy(synth_nusc, samples)
    path = tmp_path / "det.json"
    nr.write_results(path, nr.build_results(dets, samples, "detection", P, attributes=attrs))
    det = ne.run_detection_eval(synth_nusc, path, "val", tmp_path / "d", P)
    present = [c for c in P.detection_classes if c not in det["classes_without_gt"]]
    assert present, "the synthetic split has GT"
    for c in present:
        assert det["per_class_AP"][c] == pytest.approx(1.0)
    n_cls = len(P.detection_classes)
    assert det["mAP"] == pytest.approx(len(present) / n_cls)
    if not det["classes_without_gt"]:
        assert det["NDS"] == pytest.approx(1.0, abs=1e-6)
    res = ne.evaluate_boxes(dets, None, "v1.0-trainval", "val", tmp_path / "run", P, nusc=synth_nusc)
    assert res["tracking"]["AMOTA"] == pytest.approx(1.0) and res["tracking"]["IDS"] == 0


def test_synth_perturbed_equals_direct_devkit(synth_nusc, tmp_path):
    from nuscenes.eval.detection.evaluate import DetectionEval

    samples = nr.split_samples(synth_nusc, "val")
    dets, _ = _gt_copy(synth_nusc, samples, jitter=0.8, seed=1)
    for d in dets.values():
        del d["track_ids"]  # detection only here: the devkit's tracking eval is slow (pandas)
    res = ne.evaluate_boxes(dets, None, "v1.0-trainval", "val", tmp_path, P, nusc=synth_nusc)
    assert res["tracking"] is None
    direct = DetectionEval(synth_nusc, config_factory("detection_cvpr_2019"),
                           str(tmp_path / "results_nusc_detection.json"), "val", str(tmp_path / "direct"),
                           verbose=False).evaluate()[0].serialize()
    assert res["detection"]["mAP"] == direct["mean_ap"] and res["detection"]["NDS"] == direct["nd_score"]
    assert res["detection"]["mATE"] == direct["tp_errors"]["trans_err"]
    assert 0 < res["detection"]["mAP"] < 1


def test_synth_user_results_json_and_split_errors(synth_nusc, tmp_path):
    samples = nr.split_samples(synth_nusc, "val")
    assert [s.timestamp for s in samples] == sorted(s.timestamp for s in samples)
    dets, _ = _gt_copy(synth_nusc, samples, jitter=0.5, seed=2)
    path = tmp_path / "mine.json"
    nr.write_results(path, nr.build_results(dets, samples, "detection", P))
    given = ne.evaluate_boxes(None, None, "v1.0-trainval", "val", tmp_path / "a", P, detection_json=path,
                              nusc=synth_nusc)
    built = ne.evaluate_boxes({t: {k: v for k, v in d.items() if k != "track_ids"} for t, d in dets.items()},
                              None, "v1.0-trainval", "val", tmp_path / "b", P, nusc=synth_nusc)
    assert given["detection"]["NDS"] == built["detection"]["NDS"] and given["tracking"] is None
    with pytest.raises(ValueError, match="needs a v1.0-mini dataset"):
        nr.split_samples(synth_nusc, "mini_val")
    with pytest.raises(ValueError, match="splits.json"):
        nr.split_samples(synth_nusc, "my_split")
    with pytest.raises(FileNotFoundError, match="sample.json not found"):
        ne.load_nusc(tmp_path, "v1.0-trainval")


def test_score_command_json_needs_nusc(tmp_path, capsys):
    from guide_bench.cli import main

    code = main(["score", str(tmp_path / "p.pkl"), "--gt", str(tmp_path), "--out", str(tmp_path / "o"),
                 "--detection-json", str(tmp_path / "r.json")])
    assert code == 1 and "need --nusc DIR" in capsys.readouterr().err


def test_track_ids_everywhere_or_nowhere():
    assert nr.has_tracks({"a": _dets(2, track_ids=np.arange(2)), "b": _dets(0)})
    assert not nr.has_tracks({"a": _dets(2), "b": None})
    with pytest.raises(ValueError, match="1 of 2 samples with boxes lack 'track_ids'"):
        nr.has_tracks({"a": _dets(2, track_ids=np.arange(2)), "b": _dets(1)})


# --------------------------------------------------------------------- faster TID / LGD / FRAG


def _random_events(seed, n_frames=30, n_obj=8, n_hyp=10):
    from motmetrics.metrics import events_to_df_map
    from nuscenes.eval.tracking.mot import MOTAccumulatorCustom

    rng = np.random.default_rng(seed)
    accs = []
    for _scene in range(2):  # merged like the devkit does, frame ids and object ids renumbered
        acc = MOTAccumulatorCustom()
        alive = rng.random((n_frames, n_obj)) < 0.6
        for f in range(n_frames):
            oids = [f"o{k}" for k in np.flatnonzero(alive[f])]
            hids = [f"h{k}" for k in rng.choice(n_hyp, int(rng.integers(0, n_hyp)), replace=False)]
            d = rng.uniform(0, 3, (len(oids), len(hids)))
            d[d > 2.0] = np.nan
            acc.update(oids, hids, d, frameid=f)
        accs.append(acc)
    df = events_to_df_map(MOTAccumulatorCustom.merge_event_dataframes(accs))
    return df, df.noraw.OId.value_counts()


@pytest.mark.parametrize("seed", range(6))
def test_fast_custom_tracking_metrics_equal_the_devkit(seed):
    from nuscenes.eval.tracking import metrics as devkit

    df, freq = _random_events(seed)
    assert nt._num_fragmentations(df, freq) == devkit.num_fragmentations_custom(df, freq)
    assert nt._track_initialization_duration(df, freq) == devkit.track_initialization_duration(df, freq)
    assert nt._longest_gap_duration(df, freq) == devkit.longest_gap_duration(df, freq)


def test_fast_tracking_eval_equals_devkit_eval(tmp_path):
    gt = _tracks(True, n_t=12)
    pred = _tracks(False, n_t=12, jitter=0.6, swap_at=5)
    rng = np.random.default_rng(0)
    for boxes in pred["scene"].values():  # drop boxes to make gaps and fragments
        for b in [b for b in boxes if rng.random() < 0.3]:
            boxes.remove(b)
        for b in boxes:
            b.tracking_score = float(rng.uniform(0.2, 1.0))
    fast = ne.tracking_from_eval(_tracking_eval(gt, pred, tmp_path), fast=True)
    slow = ne.tracking_from_eval(_tracking_eval(gt, pred, tmp_path), fast=False)
    assert json.dumps(nan_to_null(fast)) == json.dumps(nan_to_null(slow))
    assert 0 < fast["AMOTA"] < 1 and fast["FRAG"] > 0


@numba.njit(parallel=True)
def _parallel_numba_sum(a):
    s = 0.0
    for i in numba.prange(a.shape[0]):
        s += a[i]
    return s


def test_tracking_classes_in_parallel_give_the_sequential_numbers(tmp_path):
    from nuscenes.eval.tracking.algo import TrackingEvaluation

    def two_classes(gt, **kw):
        tr = _tracks(gt, n_t=10, **kw)
        for boxes in tr["scene"].values():  # a pedestrian track beside the cars
            boxes += [TrackingBox(sample_token=b.sample_token, translation=(b.translation[0], 5.0, 0.0),
                                  size=(0.6, 0.6, 1.7), rotation=b.rotation, velocity=b.velocity,
                                  tracking_id="p" + b.tracking_id, tracking_name="pedestrian",
                                  tracking_score=b.tracking_score) for b in boxes[:2]]
        return tr

    gt, pred = two_classes(True), two_classes(False, jitter=0.6, swap_at=5)
    _parallel_numba_sum(np.ones(10_000))   # score runs numba's threads before it forks the workers
    seq = ne.tracking_from_eval(_tracking_eval(gt, pred, tmp_path), workers=1)
    par = ne.tracking_from_eval(_tracking_eval(gt, pred, tmp_path), workers=2)
    assert json.dumps(nan_to_null(par)) == json.dumps(nan_to_null(seq))
    assert 0 < seq["per_class"]["pedestrian"]["AMOTA"] <= 1 and 0 < seq["per_class"]["car"]["AMOTA"] < 1
    original = TrackingEvaluation.accumulate
    with nt.classes_in_parallel(_tracking_eval(gt, pred, tmp_path), 2):
        assert TrackingEvaluation.accumulate is not original    # the workers' data is what evaluate reads
    assert TrackingEvaluation.accumulate is original


def test_devkit_draws_no_bars_of_its_own_and_ours_says_devkit(synth_nusc, tmp_path, capfd):
    samples = nr.split_samples(synth_nusc, "val")
    dets, _ = _gt_copy(synth_nusc, samples)
    for d in dets.values():
        del d["track_ids"]  # detection only (the devkit's tracking eval is slow)
    capfd.readouterr()
    with ne.devkit_bars(True):
        ne.evaluate_boxes(dets, None, "v1.0-trainval", "val", tmp_path / "a", P, nusc=synth_nusc)
    bars = [seg for seg in re.split(r"[\r\n]", capfd.readouterr().err) if "|" in seg]
    assert bars and all(seg.startswith("nuScenes devkit:") for seg in bars), bars
    with ne.devkit_bars(False):
        ne.evaluate_boxes(dets, None, "v1.0-trainval", "val", tmp_path / "b", P, nusc=synth_nusc)
    assert "|" not in capfd.readouterr().err
    from nuscenes.eval.common import loaders

    assert loaders.tqdm is __import__("tqdm")  # the devkit's module is given back its tqdm


def test_ctrl_c_in_the_devkit_says_where(synth_nusc, tmp_path, monkeypatch):
    from guide_bench.core import interrupt

    samples = nr.split_samples(synth_nusc, "val")
    dets, _ = _gt_copy(synth_nusc, samples)

    def stop(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ne, "run_tracking_eval", stop)
    interrupt.reset()
    with pytest.raises(KeyboardInterrupt):
        ne.evaluate_boxes(dets, None, "v1.0-trainval", "val", tmp_path, P, nusc=synth_nusc)
    assert interrupt.message() == "interrupted after 1 of 2 nuScenes devkit evaluations; nothing written"
    interrupt.reset()
