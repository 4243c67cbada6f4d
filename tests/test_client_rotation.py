"""service.rotation against rotations whose answers are known by hand."""

import numpy as np
import pytest

from clients.rotation import (
    action10_to_sim7,
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    matrix_to_quat,
    matrix_to_rot6d,
    quat_to_matrix,
    quat_to_rot6d,
    rot6d_to_axis_angle,
    rot6d_to_matrix,
)

S = np.sqrt(0.5)
# (quaternion xyzw, rotation matrix, axis-angle)
KNOWN = [
    ((0, 0, 0, 1), np.eye(3), (0, 0, 0)),
    ((0, 0, S, S), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], (0, 0, np.pi / 2)),     # +90 deg about z
    ((S, 0, 0, S), [[1, 0, 0], [0, 0, -1], [0, 1, 0]], (np.pi / 2, 0, 0)),     # +90 deg about x
    ((0, -S, 0, S), [[0, 0, -1], [0, 1, 0], [1, 0, 0]], (0, -np.pi / 2, 0)),   # -90 deg about y
    ((1, 0, 0, 0), [[1, 0, 0], [0, -1, 0], [0, 0, -1]], (np.pi, 0, 0)),        # 180 deg about x
    ((0, 0, 1, 0), [[-1, 0, 0], [0, -1, 0], [0, 0, 1]], (0, 0, np.pi)),        # 180 deg about z
]


@pytest.mark.parametrize("quat,matrix,axis_angle", KNOWN)
def test_known_rotations(quat, matrix, axis_angle):
    matrix = np.asarray(matrix, float)
    np.testing.assert_allclose(quat_to_matrix(quat), matrix, atol=1e-12)
    r6 = quat_to_rot6d(quat)
    # rot6d is the first two ROWS, row-major
    np.testing.assert_allclose(r6, matrix[:2, :].reshape(6), atol=1e-12)
    np.testing.assert_allclose(rot6d_to_matrix(r6), matrix, atol=1e-12)
    aa = matrix_to_axis_angle(matrix)
    if np.isclose(np.linalg.norm(axis_angle), np.pi):
        # at 180 degrees the axis sign is a free choice: compare the rotations
        np.testing.assert_allclose(np.linalg.norm(aa), np.pi, atol=1e-9)
        np.testing.assert_allclose(axis_angle_to_matrix(aa), matrix, atol=1e-9)
    else:
        np.testing.assert_allclose(aa, axis_angle, atol=1e-12)


def test_gram_schmidt_repairs_non_orthonormal_rows():
    r = rot6d_to_matrix([2.0, 0.0, 0.0, 0.3, 5.0, 0.0])  # scaled, skewed rows of the identity
    np.testing.assert_allclose(r, np.eye(3), atol=1e-12)
    rng = np.random.default_rng(0)
    m = rot6d_to_matrix(rng.normal(size=(100, 6)))
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), (100, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-12)


def test_round_trips_on_random_rotations():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    m = quat_to_matrix(q)
    np.testing.assert_allclose(matrix_to_quat(m), np.where(q[:, 3:4] < 0, -q, q), atol=1e-12)
    np.testing.assert_allclose(rot6d_to_matrix(matrix_to_rot6d(m)), m, atol=1e-12)
    np.testing.assert_allclose(axis_angle_to_matrix(matrix_to_axis_angle(m)), m, atol=1e-9)
    np.testing.assert_allclose(axis_angle_to_matrix(rot6d_to_axis_angle(quat_to_rot6d(q))), m, atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 1e-10, 1e-5, np.pi - 1e-6, np.pi])
def test_axis_angle_small_and_near_pi(angle):
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    m = axis_angle_to_matrix(axis * angle)
    np.testing.assert_allclose(axis_angle_to_matrix(matrix_to_axis_angle(m)), m, atol=1e-9)


def test_action10_to_sim7():
    m = np.asarray(KNOWN[1][1], float)  # +90 deg about z
    a10 = np.concatenate([[0.1, -0.2, 0.3], m[:2].reshape(6), [1.0]]).astype(np.float32)
    chunk = np.stack([a10, a10])
    sim = action10_to_sim7(chunk)
    assert sim.shape == (2, 7) and sim.dtype == np.float32
    np.testing.assert_allclose(sim[0], [0.1, -0.2, 0.3, 0, 0, np.pi / 2, 1.0], atol=1e-6)
    with pytest.raises(ValueError):
        action10_to_sim7(np.zeros((3, 9)))


def test_roll_pitch_yaw_is_the_xarm_fixed_axis_convention_and_round_trips():
    from clients import rotation as r

    def rx(a):
        return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])

    def ry(a):
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    def rz(a):
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])

    rng = np.random.default_rng(5)
    rpy = np.c_[rng.uniform(-np.pi, np.pi, 50), rng.uniform(-1.5, 1.5, 50), rng.uniform(-np.pi, np.pi, 50)]
    R = r.rpy_to_matrix(rpy)
    for k in range(5):
        np.testing.assert_allclose(R[k], rz(rpy[k, 2]) @ ry(rpy[k, 1]) @ rx(rpy[k, 0]), atol=1e-12)
    np.testing.assert_allclose(r.matrix_to_rpy(R), rpy, atol=1e-9)
    # gimbal lock: the rotation survives even though the angles are not unique
    locked = r.rpy_to_matrix([0.3, np.pi / 2, 0.2])
    np.testing.assert_allclose(r.rpy_to_matrix(r.matrix_to_rpy(locked)), locked, atol=1e-9)


def test_geodesic_interpolation_and_angle():
    from clients import rotation as r

    a, b = r.rpy_to_matrix([np.pi, 0, 0]), r.rpy_to_matrix([np.pi, 0.4, 0.9])
    total = r.rotation_angle(a, b)
    mid = r.interpolate_rotation(a, b, 0.25)
    assert r.rotation_angle(a, mid) == pytest.approx(0.25 * total) and r.rotation_angle(mid, b) == pytest.approx(
        0.75 * total
    )
    np.testing.assert_allclose(r.interpolate_rotation(a, b, 1.0), b, atol=1e-12)
