"""The Gaussian fit, the box voxelization and the ceiling command on hand-built GT stores."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from benchmarks.reference.splat import rotation_matrix
from guide_bench.cli import main
from guide_bench.core.geometry import box_voxels
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.gt_store import write_gt_store
from guide_bench.splat import splat_instances
from guide_bench.splat.ceiling import ceiling_predictions, iou, voxel_centres_of
from guide_bench.splat.gaussian_fit import fit_gaussians, matrix_to_quaternion
from metrics import evaluate_occupancy
from tests.metrics_helpers import V, block, lin, make_store

PROTO = load_protocol()
GRID = PROTO.grid


# ------------------------------------------------------------------ the fit


def test_one_gaussian_is_the_voxels_covariance_plus_a_voxel():
    # A 6 x 2 x 1 block of voxels rotated by construction: fit K=1.
    pts = voxel_centres_of(block(100, 106, 100, 102, 5, 6), GRID)
    m, s, q = fit_gaussians(pts, 1, 0.4)
    np.testing.assert_allclose(m[0], pts.mean(0))
    r = rotation_matrix(q[0])
    want = np.cov(pts.T, bias=True) + 0.4**2 / 12 * np.eye(3)
    np.testing.assert_allclose(r @ np.diag(s[0] ** 2) @ r.T, want, atol=1e-12)
    # x variance: 6 centres 0.4 apart -> 0.16 * (36 - 1) / 12, plus 0.16 / 12.
    assert s[0].max() ** 2 == pytest.approx(0.16 * 35 / 12 + 0.16 / 12)


def test_quaternion_of_matrix_round_trip():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    r = np.stack([rotation_matrix(x) for x in q])
    np.testing.assert_allclose(matrix_to_quaternion(r), q, atol=1e-12)


def test_fit_padding_determinism_and_errors():
    pts = voxel_centres_of(lin([10, 50, 90], [10, 50, 90], [3, 3, 3]), GRID)
    m, s, q = fit_gaussians(pts, 5, 0.4)
    assert np.isfinite(m[:3]).all() and np.isnan(m[3:]).all() and np.isnan(q[3:]).all()
    assert np.isnan(fit_gaussians(np.zeros((0, 3)), 4, 0.4)[0]).all()
    rng = np.random.default_rng(1)
    cloud = voxel_centres_of(np.unique(rng.integers(0, V, 300)), GRID)
    a, b = fit_gaussians(cloud, 16, 0.4), fit_gaussians(cloud, 16, 0.4)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="shape"):
        fit_gaussians(np.zeros((4, 2)), 2, 0.4)
    with pytest.raises(ValueError, match="k must"):
        fit_gaussians(cloud, 0, 0.4)


def test_one_gaussian_per_isolated_voxel_splats_back_exactly():
    # sigma = 0.4 / sqrt(12): at the next voxel centre p = exp(-0.5 * 12) = 0.0025 < 0.1.
    vox = np.sort(lin([100, 100, 120], [100, 103, 80], [4, 4, 9]))
    m, s, q = fit_gaussians(voxel_centres_of(vox, GRID), 3, 0.4)
    np.testing.assert_allclose(s, 0.4 / math.sqrt(12))
    out = splat_instances(m[None], s[None], q[None], GRID, protocol=PROTO)[0]
    np.testing.assert_array_equal(out, vox)


# ------------------------------------------------------------------ box voxelization


def test_box_voxels_hand_cases():
    # Centre (0.2, 0.2, 0.4) is the centre of voxel (100, 100, 3). l = 1.0 along x: centres
    # with |dx| <= 0.5 -> x 99..101; w = 0.6: |dy| <= 0.3 -> y 100; h = 1.0 -> z 2..4.
    box = [0.2, 0.2, 0.4, 1.0, 0.6, 1.0, 0.0]
    np.testing.assert_array_equal(box_voxels(np.array([box]), GRID)[0], block(99, 102, 100, 101, 2, 5))
    turned = [0.2, 0.2, 0.4, 1.0, 0.6, 1.0, math.pi / 2]  # length along y now
    np.testing.assert_array_equal(box_voxels(np.array([turned]), GRID)[0], block(100, 101, 99, 102, 2, 5))
    outside = [100.0, 0, 0, 2, 2, 2, 0]
    assert len(box_voxels(np.array([outside]), GRID)[0]) == 0


def test_box_voxels_match_a_brute_force_local_frame_test():
    rng = np.random.default_rng(2)
    boxes = np.column_stack([rng.uniform(-39, 39, (20, 2)), rng.uniform(-0.5, 4, 20),
                             rng.uniform(0.3, 12, 20), rng.uniform(0.3, 3, 20), rng.uniform(0.5, 4, 20),
                             rng.uniform(-math.pi, math.pi, 20)])
    got = box_voxels(boxes, GRID)
    centres = voxel_centres_of(np.arange(V), GRID)
    for b, g in zip(boxes, got):
        c, s = math.cos(b[6]), math.sin(b[6])
        d = centres - b[:3]
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
        inside = np.all(np.abs(local) <= b[3:6] / 2 + 1e-9, axis=1)
        near = np.all(np.abs(np.abs(local) - b[3:6] / 2) > 1e-5, axis=1)  # faces off centres
        want = np.flatnonzero(inside & near)
        assert np.isin(want, g).all() and np.isin(g, np.flatnonzero(inside)).all()


# ------------------------------------------------------------------ ceiling end to end


def hand_store():
    """Sample 0: a car that is exactly its box (3 x 3 x 3 voxels around voxel (100, 100, 3)),
    and a pedestrian of two separated voxels; sample 1: a hidden truck (no visible voxel)."""
    cam = np.ones(V, bool)
    car = block(99, 102, 99, 102, 2, 5)
    ped = lin([50, 50], [60, 62], [4, 4])
    hidden_cam = np.ones(V, bool)
    truck = block(10, 14, 10, 12, 2, 4)
    hidden_cam[truck] = False
    st = make_store([{"gts": [(0, car), (8, ped)], "cam": cam}, {"gts": [(1, truck)], "cam": hidden_cam}])
    boxes = np.zeros((3, 7))
    boxes[0] = [0.2, 0.2, 0.4, 1.2, 1.2, 1.2, 0.0]  # faces 0.6 from the centre: 3 x 3 x 3 centres
    boxes[1] = [*voxel_centres_of(lin([50], [61], [4]), GRID)[0], 0.5, 1.2, 0.5, 0.0]  # covers y 60..62
    boxes[2] = [-35.6, -35.6, 0.0, 1.6, 0.8, 0.8, 0.0]
    object.__setattr__(st, "inst_box", boxes)
    return st


def test_ceiling_box_and_gaussians_on_a_hand_store():
    st = hand_store()
    preds, labels, ious = ceiling_predictions(st, PROTO, "box", None, calibrate=True, progress=False)
    assert labels.tolist() == [0, 8]  # the hidden truck gets no prediction
    assert ious[0] == 1.0  # the car is its box
    assert ious[1] == pytest.approx(2 / 3)  # the box also takes the voxel between the two
    res = evaluate_occupancy(st, preds, PROTO).summary()
    # car: one TP of one GT -> AP 1; truck: one GT, never matched -> AP 0; pedestrian IoU 2/3
    # is a TP at every threshold -> AP 1.
    assert res["AP"]["car"]["0.3"] == pytest.approx(1.0) and res["AP"]["truck"]["0.1"] == 0.0
    assert res["AP"]["pedestrian"]["0.3"] == pytest.approx(1.0)
    preds, labels, ious = ceiling_predictions(st, PROTO, "gaussians", 32, calibrate=True, progress=False)
    np.testing.assert_allclose(ious, [1.0, 1.0])  # K >= voxels: each voxel its own Gaussian


def test_calibration_never_lowers_the_iou():
    rng = np.random.default_rng(3)
    cloud = np.unique(np.concatenate([block(100, 110, 100, 104, 2, 6), rng.integers(0, V, 5)]))
    st = make_store([{"gts": [(0, cloud)], "cam": np.ones(V, bool)}])
    _, _, raw = ceiling_predictions(st, PROTO, "gaussians", 4, calibrate=False, progress=False)
    _, _, cal = ceiling_predictions(st, PROTO, "gaussians", 4, calibrate=True, progress=False)
    assert cal[0] >= raw[0] and 0 < raw[0] < 1
    assert iou(np.array([1, 2, 3]), np.array([2, 3, 4]), np.ones(V, bool)) == pytest.approx(0.5)


def test_ceiling_command_writes_summaries(tmp_path, capsys):
    write_gt_store(tmp_path / "gt_store_test.npz", hand_store())
    rc = main(["ceiling", "--gt", str(tmp_path), "--repr", "box", "gaussians", "--k", "1,8",
               "--out", str(tmp_path / "out"), "--no-progress", "--write-preds"])
    assert rc == 0
    summary = json.loads((tmp_path / "out" / "ceiling_summary.json").read_text())
    assert list(summary["runs"]) == ["box", "gaussians_k1", "gaussians_k8"]
    assert summary["runs"]["box"]["mean_iou_per_class"]["car"]["mean_iou"] == 1.0
    per_run = json.loads((tmp_path / "out" / "gaussians_k8" / "metrics_summary.json").read_text())
    assert per_run["ceiling"]["k"] == 8 and per_run["voxel_size"] == 0.4
    assert "| box |" in (tmp_path / "out" / "ceiling.md").read_text()
    # The written Gaussians, scored by `score --splat exact`, give the ceiling's numbers.
    preds = tmp_path / "out" / "gaussians_k8" / "predictions.pkl"
    gt = ["--gt", str(tmp_path), "--no-progress"]
    assert main(["score", str(preds), *gt, "--out", str(tmp_path / "s8"), "--splat", "exact"]) == 0
    scored = json.loads((tmp_path / "s8" / "metrics_summary.json").read_text())["occupancy"]
    assert scored["mAP_occ"] == per_run["occupancy"]["mAP_occ"]
    assert main(["score", str(preds), *gt, "--out", str(tmp_path / "s2"), "--splat", "exact",
                 "--voxel-size", "0.2"]) == 0
    boxes = tmp_path / "out" / "box" / "predictions.pkl"
    assert main(["score", str(boxes), *gt, "--out", str(tmp_path / "sb")]) == 0
    # Run again: every run is found done and not recomputed (resume).
    stamp = (tmp_path / "out" / "box" / "metrics_summary.json").stat().st_mtime_ns
    assert main(["ceiling", "--gt", str(tmp_path), "--repr", "box", "gaussians", "--k", "1,8",
                 "--out", str(tmp_path / "out"), "--no-progress", "--write-preds"]) == 0
    assert "already done" in capsys.readouterr().out
    assert (tmp_path / "out" / "box" / "metrics_summary.json").stat().st_mtime_ns == stamp
    again = json.loads((tmp_path / "out" / "ceiling_summary.json").read_text())
    assert again["runs"] == summary["runs"]
    with pytest.raises(SystemExit):  # the parser refuses it (guide_bench/commands/arguments.py)
        main(["ceiling", "--gt", str(tmp_path), "--k", "0", "--out", str(tmp_path / "o2")])
    assert main(["ceiling", "--gt", str(tmp_path), "--voxel-size", "0.3", "--out", str(tmp_path / "o3")]) == 1
    assert "voxel size 0.3 m must divide" in capsys.readouterr().err


def test_ceiling_at_02m_against_the_split_gt(tmp_path):
    # The car's box faces are 0.6 m from its centre: at 0.2 m, 6 fine centres per axis are
    # inside (+-0.1, +-0.3, +-0.5), exactly the 8 sub-voxels of each of its 27 voxels.
    write_gt_store(tmp_path / "gt_store_test.npz", hand_store())
    assert main(["ceiling", "--gt", str(tmp_path), "--repr", "box", "gaussians", "--k", "64",
                 "--voxel-size", "0.2", "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    runs = json.loads((tmp_path / "out" / "ceiling_summary.json").read_text())["runs"]
    assert runs["box"]["voxel_size"] == 0.2
    assert runs["box"]["mean_iou_per_class"]["car"]["mean_iou"] == 1.0
    assert runs["gaussians_k64"]["mean_iou_per_class"]["pedestrian"]["mean_iou"] == 1.0
    per_run = json.loads((tmp_path / "out" / "box" / "metrics_summary.json").read_text())
    assert per_run["voxel_size"] == 0.2 and per_run["protocol"]["grid"]["shape"] == [400, 400, 32]
