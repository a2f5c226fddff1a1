"""Pins the quaternion and batched matrix helpers of guide_bench.core.geometry against pyquaternion,
and its one box -> voxels with its two boundary conventions."""

import numpy as np
import pytest
from pyquaternion import Quaternion

from guide_bench.core.geometry import (
    box_voxel_mask,
    box_voxels,
    quat_conj,
    quat_mul,
    quat_to_matrix,
    rows_times,
    voxel_centres,
    yaw_of_quat,
)
from guide_bench.core.protocol import load_protocol

GRID = load_protocol().grid  # 200 x 200 x 16 voxels of 0.4 m from (-40, -40, -1)


def _random_quats(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_against_pyquaternion():
    a, b = _random_quats(20, 1), _random_quats(20, 2)
    for qa, qb, ab, ma in zip(a, b, quat_mul(a, b), quat_to_matrix(a)):
        np.testing.assert_allclose(ab, (Quaternion(qa) * Quaternion(qb)).elements, atol=1e-12)
        np.testing.assert_allclose(ma, Quaternion(qa).rotation_matrix, atol=1e-12)


def test_conj_inverts_and_yaw_of_rotation_about_z():
    q = _random_quats(5, 3)
    np.testing.assert_allclose(quat_mul(q, quat_conj(q)), np.tile([1.0, 0, 0, 0], (5, 1)), atol=1e-12)
    yaw = 2.5
    assert abs(yaw_of_quat([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]) - yaw) < 1e-12


def test_rows_times_is_matmul_and_independent_of_batching():
    rng = np.random.default_rng(4)
    x, m = rng.normal(size=(1000, 3)) * 40, quat_to_matrix(_random_quats(1, 5)[0])
    full = rows_times(x, m)
    np.testing.assert_allclose(full, x @ m, rtol=0, atol=1e-12)
    # row i's result never depends on the other rows (bit for bit)
    assert all(np.array_equal(rows_times(x[i : i + 7], m), full[i : i + 7]) for i in range(0, 1000, 97))


def _block(x0, x1, y0, y1, z0, z1):
    ix, iy, iz = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1), np.arange(z0, z1), indexing="ij")
    return np.sort(((ix * 200 + iy) * 16 + iz).ravel())


@pytest.mark.parametrize("boundary", ["points_in_box", "centred"])
def test_box_voxels_hand_case_in_both_conventions(boundary):
    # Centre (0.2, 0.2, 0.4) is the centre of voxel (100, 100, 3); l = 1.0 along x holds the centres
    # with |dx| <= 0.5 (x 99..101), w = 0.6 those with |dy| <= 0.3 (y 100), h = 1.0 z 2..4.
    box = np.array([[0.2, 0.2, 0.4, 1.0, 0.6, 1.0, 0.0]])
    np.testing.assert_array_equal(box_voxels(box, GRID, boundary=boundary)[0],
                                  _block(99, 102, 100, 101, 2, 5))
    turned = box.copy()
    turned[0, 6] = np.pi / 2  # the length along y now
    np.testing.assert_array_equal(box_voxels(turned, GRID, boundary=boundary)[0],
                                  _block(100, 101, 99, 102, 2, 5))
    with pytest.raises(ValueError, match="unknown box boundary convention 'inside'"):
        box_voxels(box, GRID, boundary="inside")


def test_the_conventions_agree_off_the_faces():
    """On random boxes both give the same voxels except centres within 1e-5 m of a face."""
    rng = np.random.default_rng(7)
    u = rng.uniform
    boxes = np.column_stack([u(-39, 39, (40, 2)), u(-0.5, 4, 40), u(0.3, 12, 40), u(0.3, 3, 40),
                             u(0.5, 4, 40), u(-np.pi, np.pi, 40)])
    lo = np.asarray(GRID.range_min)
    for b, a, c in zip(boxes, box_voxels(boxes, GRID), box_voxels(boxes, GRID, boundary="centred")):
        ijk = np.stack(np.unravel_index(np.setxor1d(a, c), GRID.shape), 1)
        d = lo + (ijk + 0.5) * GRID.voxel_size - b[:3]
        cos, sin = np.cos(b[6]), np.sin(b[6])
        local = np.stack([cos * d[:, 0] + sin * d[:, 1], -sin * d[:, 0] + cos * d[:, 1], d[:, 2]], 1)
        assert np.all(np.min(np.abs(np.abs(local) - b[3:6] / 2), axis=1) < 1e-5)
        win, inside = box_voxel_mask(b, GRID)  # "centred" is the mask's voxels
        assert len(c) == inside.sum()


def test_a_face_between_the_float32_and_the_float64_centre_splits_the_conventions():
    """The documented difference: points_in_box tests the float32 centre, centred the float64 one."""
    c32 = voxel_centres(GRID)[0].astype(np.float64)
    c64 = GRID.range_min[0] + (np.arange(200) + 0.5) * GRID.voxel_size
    i = int(np.flatnonzero(np.abs(c32 - c64) > 1e-7)[-1])  # a voxel whose two centres differ
    face = (c32[i] + c64[i]) / 2
    cx = c64[i] - 1.0  # x extent [cx - l/2, face]: voxel i is the last one in x
    box = np.array([[cx, 0.2, 0.4, 2 * (face - cx), 0.6, 1.0, 0.0]])
    a, c = box_voxels(box, GRID)[0], box_voxels(box, GRID, boundary="centred")[0]
    xa, xc = np.unravel_index(a, GRID.shape)[0], np.unravel_index(c, GRID.shape)[0]
    in_a, in_c = (xa == i).any(), (xc == i).any()
    assert in_a == (c32[i] <= face) and in_c == (c64[i] <= face) and in_a != in_c
    wider = a[xa == i] if in_a else c[xc == i]
    np.testing.assert_array_equal(np.setxor1d(a, c), wider)  # only that column of voxels differs


def test_the_baseline_uses_the_centred_convention():
    from guide_bench.baseline import box_voxels as baseline_box_voxels

    box = np.array([3.3, -7.1, 0.9, 4.5, 1.9, 1.6, 0.7, 1.0, -2.0])  # with velocities, as the baseline's
    np.testing.assert_array_equal(baseline_box_voxels(box, load_protocol()),
                                  box_voxels(box[:7], GRID, boundary="centred")[0])
