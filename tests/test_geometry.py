import numpy as np
from pyquaternion import Quaternion

from guide_bench.geometry import quat_conj, quat_mul, quat_to_matrix, yaw_of_quat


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
