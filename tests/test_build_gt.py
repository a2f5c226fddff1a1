"""build-gt on hand-built samples: every rule of docs/protocol.md section 2 with the expected grid
written out voxel by voxel."""

import numpy as np
import pytest

from gt_builder.box_geometry import ego_box_geometry
from gt_builder.build import build_sample, store_part
from gt_builder.kernels import pass1
from guide_bench.core.geometry import voxel_centres
from guide_bench.formats.occ3d import Occ3DLabels
from tests.build_gt_helpers import CX, OCC, SHAPE, P, box_on_bounds, box_on_centres, grid, sample

Z = 3  # every hand-built box here is one voxel layer thick, at z = 3
CAR, TRUCK, PED, OTHERS = OCC["car"], OCC["truck"], OCC["pedestrian"], OCC["others"]


def labels(sem, cam=None):
    ones = np.ones(SHAPE, np.uint8)
    return Occ3DLabels(sem, ones, ones if cam is None else cam)


def guide_scene():
    """Boxes (annotation order): A car id 5, B car id 7 (no lidar points), C car id 9 over
    free space, G1 debris id 11, G2 animal id 12, D pedestrian id 20 (hidden from cameras)."""
    sem = grid()
    sem[9:16, 20:23, Z] = CAR
    sem[12, 22, Z] = P.occ3d_classes.index("free")  # no equidistant voxel between A and B
    sem[11, 20, Z] = TRUCK  # wrong class inside A
    sem[10, 20, Z + 2] = CAR  # two voxels above A: out of reach even of the enlarged box
    sem[53, 50, Z] = CAR  # next to C, which takes nothing, so is never enlarged
    sem[30:35, 30, Z] = OTHERS  # G1 holds 30, 31; G2 holds 33, 34; 32 only in pass 2
    sem[70, 70, Z] = PED
    cam = np.ones(SHAPE, np.uint8)
    cam[70, 70, Z] = 0
    cam[10, 21, Z] = 0
    boxes = [
        box_on_centres((10, 12), (20, 21), (Z, Z)),
        box_on_centres((12, 14), (20, 21), (Z, Z)),
        box_on_centres((50, 52), (50, 52), (Z, Z)),
        box_on_centres((30, 31), (30, 30), (Z, Z)),
        box_on_centres((33, 34), (30, 30), (Z, Z)),
        box_on_centres((70, 70), (70, 70), (Z, Z)),
    ]
    names = ["car", "car", "car", "movable_object.debris", "animal", "pedestrian"]
    s = sample(boxes, names, inst=[5, 7, 9, 11, 12, 20], npts=[5, 0, 3, 2, 2, 1])
    return s, sem, cam


def expected_guide(nearest=False):
    """voxel (x, y) at z = 3 -> (instance id, semantics after the build)."""
    exp = {}
    for x in (10, 11, 12):  # pass 1, A: its car voxels (11, 20) is a truck
        for y in (20, 21):
            exp[x, y] = (5, CAR)
    del exp[11, 20]
    for x in (13, 14):  # pass 1, B: 12 was taken by A first
        for y in (20, 21):
            exp[x, y] = (7, CAR)
    for y in (20, 21, 22):  # pass 2: one voxel beyond A (x = 9) and B (x = 15)
        exp[9, y] = (5, CAR)
        exp[15, y] = (7, CAR)
    exp[10, 22] = (5, CAR)  # pass 2, only enlarged A reaches it
    exp[11, 22] = (5, CAR) if nearest else (7, CAR)  # both reach it: last box (B) wins; nearest: A
    exp[13, 22] = (7, CAR)  # both reach it; B is last and nearest
    exp[14, 22] = (7, CAR)
    code_debris = 18 + P.build_gt.general_categories.index("movable_object.debris")
    code_animal = 18 + P.build_gt.general_categories.index("animal")
    assert (code_debris, code_animal) == (19, 22)
    exp[30, 30] = exp[31, 30] = (11, code_debris)
    exp[32, 30] = (11, code_debris)  # pass 2: G1 relabels it first, so G2 no longer sees it
    exp[33, 30] = exp[34, 30] = (12, code_animal)
    exp[70, 70] = (20, PED)
    return exp


def check_grid(built, sem_in, exp):
    inst = np.full(SHAPE, -1, np.int64)
    sem = sem_in.copy()
    for (x, y), (i, s) in exp.items():
        inst[x, y, Z], sem[x, y, Z] = i, s
    got = {tuple(v[:2]): int(built.instances[tuple(v)]) for v in np.argwhere(built.instances != inst)}
    assert not got, f"voxels with unexpected ids: {got}"
    assert np.array_equal(built.semantics, sem)


@pytest.mark.parametrize("nearest", [False, True])
def test_guide_hand_built(nearest):
    s, sem, cam = guide_scene()
    built = build_sample(s, labels(sem, cam), P, "guide", "nearest" if nearest else None)
    assert built.instances.dtype == np.int64 and built.semantics.dtype == np.uint8
    check_grid(built, sem, expected_guide(nearest))
    assert built.semantics[10, 20, Z + 2] == CAR and built.instances[10, 20, Z + 2] == -1
    assert built.instances[53, 50, Z] == -1 and built.instances[11, 20, Z] == -1
    assert list(built.box_id) == [5, 7, -1, 11, 12, 20]  # C took no voxel


def test_guide_store_part_evaluation_instances():
    s, sem, cam = guide_scene()
    built = build_sample(s, labels(sem, cam), P)
    part = store_part(s, built, sem, P, "guide")
    # A (car) and D (pedestrian); B has no lidar points, C no voxels, G1/G2 are no detection class.
    assert list(part.inst_id) == [5, 20]
    assert [P.detection_classes[i] for i in part.inst_label] == ["car", "pedestrian"]
    assert list(part.inst_ann_token) == ["ann-s0-0", "ann-s0-5"]
    lin = lambda x, y: (x * SHAPE[1] + y) * SHAPE[2] + Z  # noqa: E731
    a_vox = sorted(lin(x, y) for (x, y), (i, _) in expected_guide().items() if i == 5 and (x, y) != (10, 21))
    assert list(part.vox_counts) == [len(a_vox), 0]  # D is hidden: kept, with no voxels
    assert list(part.vox_index) == a_vox
    flat_cam = cam.reshape(-1).astype(bool)
    assert np.array_equal(np.unpackbits(part.camera_bits, count=flat_cam.size).astype(bool), flat_cam)
    fg = np.flatnonzero(flat_cam & (sem.reshape(-1) >= 1) & (sem.reshape(-1) <= 10))
    assert np.array_equal(part.fg_index, fg) and np.array_equal(part.fg_class, sem.reshape(-1)[fg])
    box = part.inst_box[0]  # ego frame = LIDAR frame here; yaw -pi/2 stays
    assert np.allclose(box[:3], s.gt_boxes[0, :3]) and np.allclose(box[3:6], s.gt_boxes[0, 3:6])
    assert np.isclose(box[6], -np.pi / 2)


def test_float32_centres():
    cx, cy, cz = voxel_centres(P.grid)
    assert cx.dtype == np.float32 and cx[0] == np.float32(-39.8) and cz[0] == np.float32(-0.8)
    # (i + 0.5) / n * size + lo in float32 differs from lo + (i + 0.5) * voxel in float64:
    f64 = -40 + (np.arange(200) + 0.5) * 0.4
    assert cx[10] > f64[10] and np.abs(cx - f64).max() < 1e-5


def test_face_exactly_on_a_float32_centre_is_inside_and_float64_centre_face_is_not():
    # faces on the float32 centres of voxels 8 and 10: inclusive, all three voxels inside
    on = sample([box_on_centres((8, 10), (20, 20), (Z, Z))], ["car"])
    # upper face on the *float64* centre of voxel 10, which its float32 centre exceeds
    c8, face = float(CX[8]), -40 + 10.5 * 0.4
    assert face < float(CX[10])
    off = sample([[(c8 + face) / 2, float(voxel_centres(P.grid)[1][20]), float(voxel_centres(P.grid)[2][Z]),
                   0.0, face - c8, 0.0, -np.pi / 2]], ["car"])
    for s, want in [(on, [1, 1, 1]), (off, [1, 1, -1])]:
        sem = grid()
        sem[8:11, 20, Z] = CAR
        inst = np.full(sem.size, -1, np.int64)
        eb = ego_box_geometry(s)
        out = np.empty(1, np.int64)
        pass1(sem.reshape(-1).copy(), inst, np.ones(sem.size, np.bool_), *voxel_centres(P.grid),
               eb.geometry(), eb.index_ranges(P.grid), np.array([CAR]), np.array([-1]), np.array([1]),
               -1, -1, out)
        assert list(inst.reshape(SHAPE)[8:11, 20, Z]) == want


def test_sparseocc_hand_built():
    sem = grid()
    sem[:, :, 0] = OCC["driveable_surface"]
    sem[9:16, 20:23, Z] = CAR
    sem[11, 20, Z] = TRUCK
    sem[40, 40, Z] = OTHERS
    sem[60, 60, 5] = OCC["vegetation"]
    boxes = [box_on_bounds((10, 12), (20, 21), (Z, Z)), box_on_bounds((13, 14), (20, 21), (Z, Z)),
             box_on_bounds((40, 40), (40, 40), (Z, Z))]
    s = sample(boxes, ["car", "car", "animal"], inst=[50, 60, 70])
    built = build_sample(s, labels(sem), P, "sparseocc")
    assert built.instances.dtype == np.uint8 and np.array_equal(built.semantics, sem)  # semantics untouched
    exp = np.zeros(SHAPE, np.int64)
    exp[10:13, 20:22, Z] = 1  # pass 1: A (ids count from 1 in box order)
    exp[11, 20, Z] = 0  # the truck voxel: no truck box, not stuff
    exp[13:15, 20:22, Z] = 2  # pass 1: B
    exp[40, 40, Z] = 3  # stuff, one id per class in class order: others, driveable_surface, vegetation
    exp[:, :, 0] = 4
    exp[60, 60, 5] = 5
    exp[9, 20:23, Z] = 1  # pass 2 (boxes + 0.8 m, nearest centre)
    exp[15, 20:23, Z] = 2
    exp[10:13, 22, Z] = 1  # 12: 0.4 m from A's centre, 0.6 m from B's
    exp[13:15, 22, Z] = 2
    bad = np.argwhere(built.instances != exp)
    assert not len(bad), [(tuple(v), built.instances[tuple(v)], exp[tuple(v)]) for v in bad[:10]]
    assert list(built.box_id) == [1, 2, 0]  # the general object gets no box in sparseocc
    part = store_part(s, built, sem, P, "sparseocc")
    assert list(part.inst_id) == [1, 2] and list(part.vox_counts) == [(exp == 1).sum(), (exp == 2).sum()]


def test_sparseocc_uint8_limit_is_a_clear_error():
    sem = grid()
    boxes = []
    for n in range(300):  # 300 one-voxel cars, far enough apart
        x, y = 2 + 3 * (n % 60), 2 + 3 * (n // 60)
        sem[x, y, Z] = CAR
        boxes.append(box_on_bounds((x, x), (y, y), (Z, Z)))
    s = sample(boxes, ["car"] * 300, token="crowded")
    with pytest.raises(ValueError, match=r"crowded.*uint8.*300 ids"):
        build_sample(s, labels(sem), P, "sparseocc")
    assert (build_sample(s, labels(sem), P, "guide").instances >= 0).sum() == 300  # guide has no limit


def test_rotated_lidar2ego_matches_axis_aligned_ego_box():
    # The same ego box given in a LIDAR frame turned 90 degrees about z (nuScenes' LIDAR_TOP is).
    s_ego = sample([box_on_bounds((10, 14), (20, 22), (2, 4))], ["car"])
    b = s_ego.gt_boxes[0].copy()
    q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])  # lidar -> ego: +90 deg
    t = np.array([0.9, 0.1, 1.8])
    lidar_c = np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]]) @ (b[:3] - t)  # R^T (c - t)
    s_lidar = sample([[*lidar_c, b[3], b[4], b[5], b[6] - np.pi / 2]], ["car"], l2e_q=q, l2e_t=t)
    sem = grid()
    sem[5:20, 15:28, 1:6] = CAR
    a = build_sample(s_ego, labels(sem), P)
    c = build_sample(s_lidar, labels(sem), P)
    # pass 1 holds 5 x 3 x 3 voxels; the box + 1 m reaches one more voxel on every side
    assert np.array_equal(a.instances, c.instances) and (a.instances == 0).sum() == 7 * 5 * 5
    assert np.allclose(ego_box_geometry(s_lidar).box7, ego_box_geometry(s_ego).box7)


@pytest.mark.parametrize("convention", ["guide", "sparseocc"])
def test_sample_without_annotations(convention):
    sem = grid()
    sem[5, 5, 5] = CAR
    s = sample([], [])
    built = build_sample(s, labels(sem), P, convention)
    assert built.instances.max() == (0 if convention == "sparseocc" else -1) and built.box_id.size == 0
    part = store_part(s, built, sem, P, convention)
    assert part.inst_label.size == 0 and part.inst_box.shape == (0, 7) and list(part.fg_index) == [
        (5 * SHAPE[1] + 5) * SHAPE[2] + 5]


def test_unknown_category_name_names_the_sample():
    s = sample([box_on_bounds((1, 2), (1, 2), (1, 2))], ["vehicle.spaceship"], token="odd")
    with pytest.raises(ValueError, match=r"odd.*vehicle\.spaceship"):
        build_sample(s, labels(grid()), P)
