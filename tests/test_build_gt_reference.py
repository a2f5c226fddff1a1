"""The numba builder equals the plain restatement of the released tools (devkit Box and
points_in_box over all candidate voxels) on random scenes, and its box geometry equals the
devkit's."""

import numpy as np
import pytest
from nuscenes.utils.data_classes import Box
from pyquaternion import Quaternion

from benchmarks.reference.released_gt import ego_boxes, reference_guide, reference_sparseocc
from gt_builder.box_geometry import ego_box_geometry
from gt_builder.build import build_sample
from gt_builder.loaders import global_to_lidar
from guide_bench.formats.occ3d import Occ3DLabels
from tests.build_gt_helpers import OCC, SHAPE, P, sample

NAMES = list(P.detection_classes) + list(P.build_gt.general_categories) + ["vehicle.car", "vehicle.bus.rigid"]


def random_scene(seed: int, n_boxes: int = 30, spread: float = 35.0, names=NAMES):
    """Boxes of random size, yaw and class, a random tilted lidar2ego; the voxels around each
    box mostly of its class, with stuff and free elsewhere, so the passes have work to do."""
    rng = np.random.default_rng(seed)
    gt = np.zeros((n_boxes, 7))
    gt[:, :2] = rng.uniform(-spread, spread, (n_boxes, 2))
    gt[:, 2] = rng.uniform(-1, 3, n_boxes)
    gt[:, 3:6] = rng.uniform([0.3, 0.3, 0.5], [8.0, 3.0, 3.5], (n_boxes, 3))
    gt[:, 6] = rng.uniform(-np.pi, np.pi, n_boxes)
    names = rng.choice(names, n_boxes)
    q = Quaternion(axis=[0, 0, 1], radians=rng.uniform(-np.pi, np.pi)) * Quaternion(
        axis=rng.normal(size=3), radians=rng.uniform(0, 0.05))
    s = sample(gt, names, inst=rng.permutation(5000)[:n_boxes], token=f"rand{seed}",
               l2e_q=q.q, l2e_t=rng.normal(size=3) * [0.5, 0.5, 1.0])
    sem = rng.choice([11, 13, 15, 16, 17], SHAPE, p=[0.1, 0.05, 0.05, 0.05, 0.75]).astype(np.uint8)
    eb = ego_box_geometry(s)
    vs, lo = P.grid.voxel_size, np.array(P.grid.range_min)
    for b in range(n_boxes):
        occ = OCC.get(str(names[b]), OCC["car"] if "vehicle" in names[b] else 0)
        if str(names[b]) in P.category_to_detection:
            occ = OCC[P.category_to_detection[str(names[b])]]
        c = ((eb.centre[b] - lo) / vs).astype(int)
        r = (eb.half[b].max() / vs + 2).astype(int)
        sl = tuple(slice(max(0, c[a] - r), max(0, c[a] + r + 1)) for a in range(3))
        patch = sem[sl]
        patch[rng.random(patch.shape) < 0.7] = occ
    sem[rng.random(SHAPE) < 0.01] = rng.integers(0, 11)  # stray thing voxels
    return s, sem


def labels(sem):
    ones = np.ones(SHAPE, np.uint8)
    return Occ3DLabels(sem, ones, ones)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_guide_equals_released_restatement(seed):
    s, sem = random_scene(seed)
    built = build_sample(s, labels(sem), P)
    ref_sem, ref_inst = reference_guide(s, sem, P)
    assert (ref_inst >= 0).sum() > 500  # the scene exercises the passes
    assert np.array_equal(built.instances, ref_inst)
    assert np.array_equal(built.semantics, ref_sem)


def test_guide_nearest_equals_restatement():
    s, sem = random_scene(3, n_boxes=40, spread=8.0, names=["car", "pedestrian", "animal"])
    built = build_sample(s, labels(sem), P, "guide", "nearest")
    ref_sem, ref_inst = reference_guide(s, sem, P, nearest=True)
    assert np.array_equal(built.instances, ref_inst) and np.array_equal(built.semantics, ref_sem)
    last = build_sample(s, labels(sem), P, "guide", "last")
    assert not np.array_equal(last.instances, built.instances)  # the rule matters on this scene


@pytest.mark.parametrize("seed", [4, 5])
def test_sparseocc_equals_released_restatement(seed):
    s, sem = random_scene(seed)
    built = build_sample(s, labels(sem), P, "sparseocc")
    ref_sem, ref_inst = reference_sparseocc(s, sem, P)
    assert ref_inst.max() <= 255 and (ref_inst > 0).sum() > 500
    assert np.array_equal(built.instances, ref_inst.astype(np.uint8))
    assert np.array_equal(built.semantics, ref_sem)


def test_box_geometry_equals_devkit_boxes():
    s, _ = random_scene(6, n_boxes=50)
    eb = ego_box_geometry(s)
    geo = eb.geometry()
    geo_big = eb.geometry(1.0)
    for b, box in enumerate(ego_boxes(s)):
        for g, bx in [(geo[b], box), (geo_big[b], _enlarged(box))]:
            c = bx.corners()
            p1 = c[:, 0]
            assert np.allclose(g[:3], p1, atol=1e-9)
            for k, corner in enumerate((4, 1, 3)):
                e = c[:, corner] - p1
                assert np.allclose(g[3 + 3 * k: 6 + 3 * k], e, atol=1e-9)
                assert np.isclose(g[12 + k], e @ e, rtol=1e-12)
        assert np.allclose(eb.centre[b], box.center, atol=1e-9)


def _enlarged(box):
    big = box.copy()
    big.wlh = big.wlh + 1.0
    return big


def test_global_to_lidar_equals_devkit_transform():
    rng = np.random.default_rng(7)
    n = 20
    centre = rng.normal(size=(n, 3)) * 30 + [600, 1600, 1]
    wlh = rng.uniform(0.5, 5, (n, 3))
    qs = [Quaternion(axis=[0, 0, 1], radians=a) * Quaternion(axis=rng.normal(size=3), radians=0.03)
          for a in rng.uniform(-np.pi, np.pi, n)]
    pose_q = Quaternion(axis=[0.01, 0.02, 1], radians=1.1)
    cs_q = Quaternion(axis=[0, 0, 1], radians=-np.pi / 2) * Quaternion(axis=[1, 0, 0], radians=0.01)
    pose_t, cs_t = np.array([610.0, 1590.0, 0.1]), np.array([0.94, 0.0, 1.84])
    got = global_to_lidar(centre, wlh, np.array([q.q for q in qs]), pose_t, pose_q.q, cs_t, cs_q.q)
    for k in range(n):
        box = Box(centre[k], wlh[k], qs[k])  # what nusc.get_sample_data does, then the converter
        box.translate(-pose_t)
        box.rotate(pose_q.inverse)
        box.translate(-cs_t)
        box.rotate(cs_q.inverse)
        want = [*box.center, box.wlh[1], box.wlh[0], box.wlh[2], box.orientation.yaw_pitch_roll[0]]
        assert np.allclose(got[k], want, atol=1e-9)
