"""build-gt --convention sparseocc follows SparseOcc's released tool where it differs from plain
float64 arithmetic and name mapping: pass 2 stores its best distance in float32, and boxes with
raw nuScenes category names are skipped. Expected ids are worked out here from the float32
arithmetic itself."""

import logging

import numpy as np
import pytest

from benchmarks.reference.released_gt import reference_sparseocc
from gt_builder.build import build_sample
from gt_builder.runner import run_build
from guide_bench.formats.occ3d import Occ3DLabels
from tests.build_gt_helpers import CX, CY, CZ, OCC, SHAPE, P, box_on_bounds, grid, sample, write_occ3d

C, Z = 100, 3  # the crossing voxel of the two boxes
CAR = OCC["car"]
DIAGONAL = [(C + dx, C + dy) for dx in (-1, 1) for dy in (-1, 1)]


def labels(sem):
    ones = np.ones(SHAPE, np.uint8)
    return Occ3DLabels(sem, ones, ones)


def axis_box(centre, size):
    """Infos box with an exactly identity rotation (yaw -pi/2) and extents ``size`` along ego
    x, y, z (the infos l runs along y there)."""
    return [*centre, size[1], size[0], size[2], -np.pi / 2]


def cross(shift_b=0.0):
    """Two cars crossing at voxel (C, C, Z): A a 5 x 1 bar along x, B a 1 x 5 bar along y whose
    centre is A's moved by ``shift_b`` metres in x. Pass 1: A takes its row, B its column.
    Enlarged by 0.8 m (0.4 m, one voxel, per side) both reach exactly the four diagonal
    neighbours of the crossing, so pass 2 decides those by distance to the box centres."""
    centre = np.array([CX[C], CY[C], CZ[Z]], np.float64) + [0.01, -0.02, 0.03]  # off the float32 grid
    sem = grid()
    sem[C - 2:C + 3, C - 2:C + 3, Z] = CAR
    boxes = [axis_box(centre, (2.0, 0.4, 0.4)), axis_box(centre + [shift_b, 0, 0], (0.4, 2.0, 0.4))]
    return sample(boxes, ["car", "car"]), sem, centre


def sq_dist(c, x, y):
    """The released tool's distance: float64 box centre minus float32 voxel centre, squared and
    summed in axis order."""
    d = c - np.array([CX[x], CY[y], CZ[Z]], np.float32).astype(np.float64)
    return (d[0] * d[0] + d[1] * d[1]) + d[2] * d[2]


def check_cross(built, want):
    """The 5 x 5 car block: pass 1 gives A its row and B its column without the crossing; pass 2
    gives (C +- 2, C +- 1) to A and (C +- 1, C +- 2) to B (only one enlarged box reaches them),
    the corners to nobody, and the four diagonal neighbours as ``want`` says."""
    exp = np.zeros((5, 5), np.int64)
    exp[:, 1:4] = 1  # A: its row and one voxel beyond it in y
    exp[1:4, :] = 2  # B: its column and one voxel beyond it in x
    exp[:, 2] = 1  # A's row, crossing included (A comes first)
    for (x, y), ident in want.items():
        exp[x - C + 2, y - C + 2] = ident
    got = built.instances[C - 2:C + 3, C - 2:C + 3, Z]
    assert np.array_equal(got, exp), (got, exp)
    assert (built.instances > 0).sum() == 21


def test_shared_centre_is_decided_by_the_float32_stored_best():
    s, sem, centre = cross()
    want = {}
    for x, y in DIAGONAL:
        d = sq_dist(centre, x, y)  # the same float64 value for A and B
        # A stores f32(d); B then wins unless d >= f32(d), i.e. unless f32 rounded d down.
        want[x, y] = 2 if np.float64(np.float32(d)) > d else 1
    assert set(want.values()) == {1, 2}  # both rounding directions occur: with a float64 best, A takes all
    built = build_sample(s, labels(sem), P, "sparseocc")
    check_cross(built, want)
    _, ref = reference_sparseocc(s, sem, P)
    assert np.array_equal(built.instances, ref.astype(np.uint8))


def test_near_tie_is_decided_by_float32_rounding():
    shift = 1e-9  # B's centre 1 nm from A's: distances differ by ~1e-9 m^2, float32 steps by 3e-8
    s, sem, centre = cross(shift)
    want, flipped = {}, 0
    for x, y in DIAGONAL:
        da, db = sq_dist(centre, x, y), sq_dist(centre + [shift, 0, 0], x, y)
        want[x, y] = 2 if db < np.float64(np.float32(da)) else 1
        flipped += (db < da) != (want[x, y] == 2)  # float64 would pick the other box
    assert flipped >= 1
    check_cross(build_sample(s, labels(sem), P, "sparseocc"), want)


def test_guide_nearest_keeps_a_float64_best():
    # The guide convention's own nearest rule is unchanged: an exact tie stays with the earlier box.
    s, sem, _ = cross()
    built = build_sample(s, labels(sem), P, "guide", "nearest")
    assert {int(built.instances[x, y, Z]) for x, y in DIAGONAL} == {int(s.instance_inds[0])}


def raw_name_sample(token="raw", labels_path=""):
    """Three cars, the middle one named by its raw nuScenes category, and a debris box."""
    sem = grid()
    for x0 in (20, 40, 60):
        sem[x0:x0 + 3, 20:22, Z] = CAR
    sem[80, 20, Z] = OCC["others"]
    boxes = [box_on_bounds((x0, x0 + 2), (20, 21), (Z, Z)) for x0 in (20, 40, 60)]
    boxes.append(box_on_bounds((80, 80), (20, 20), (Z, Z)))
    names = ["car", "vehicle.car", "car", "movable_object.debris"]
    return sample(boxes, names, inst=[7, 8, 9, 10], token=token, labels_path=labels_path), sem


def test_raw_category_names_are_skipped():
    s, sem = raw_name_sample()
    built = build_sample(s, labels(sem), P, "sparseocc")
    assert list(built.box_id) == [1, 0, 2, 0]  # ids count over the boxes it uses: the third car is 2
    inst = built.instances[:, :, Z]
    assert (inst[20:23, 20:22] == 1).all() and (inst[60:63, 20:22] == 2).all()
    assert (inst[40:43, 20:22] == 0).all()  # no box claims the raw-named car's voxels
    assert inst[80, 20] == 3  # others: stuff, one id for the class
    _, ref = reference_sparseocc(s, sem, P)
    assert np.array_equal(built.instances, ref.astype(np.uint8))
    guide = build_sample(s, labels(sem), P, "guide")
    assert list(guide.box_id) == [7, 8, 9, 10]  # the guide convention maps vehicle.car to car


@pytest.mark.parametrize("convention", ["sparseocc", "guide"])
def test_run_build_logs_the_skipped_boxes(tmp_path, caplog, convention):
    samples = []
    for k in range(2):
        s, sem = raw_name_sample(f"raw{k}")
        path = write_occ3d(tmp_path / "gts" / s.scene_name / s.token / "labels.npz", sem)
        samples.append(raw_name_sample(f"raw{k}", str(path))[0])
    with caplog.at_level(logging.WARNING, logger="gt_builder.runner"):
        summary = run_build(samples, tmp_path / "out", split="val", source="infos", convention=convention,
                            workers=1, progress=False, protocol=P)
    assert summary.ok
    msgs = [r.getMessage() for r in caplog.records if "raw nuScenes category" in r.getMessage()]
    assert msgs == (["sparseocc convention: skipping 2 boxes named by a raw nuScenes category (e.g. "
                     "vehicle.car), as SparseOcc's tool does (it only knows Occ3D's class names)"]
                    if convention == "sparseocc" else [])
