"""Pins the quaternion and batched matrix helpers of guide_bench.core.geometry against pyquaternion."""

import numpy as np
from pyquaternion import Quaternion

from guide_bench.core.geometry import quat_conj, quat_mul, quat_to_matrix, rows_times, yaw_of_quat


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
