"""Rotation conversions in numpy: the one implementation, used by the server runtime, the
clients, the simulator, the scripted experts and the demo reader (no torch anywhere).

Conventions (docs/architecture.md): quaternions are (x, y, z, w); the 6D rotation
is the first two ROWS of the rotation matrix, row-major, ``R[:2, :].reshape(6)``.
Every function accepts any leading batch shape.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def _as_float(x) -> np.ndarray:
    x = np.asarray(x)
    return x if x.dtype in (np.float32, np.float64) else x.astype(np.float64)


def matrix_to_rot6d(matrix) -> np.ndarray:
    m = _as_float(matrix)
    return m[..., :2, :].reshape(*m.shape[:-2], 6)


def rot6d_to_matrix(rot6d) -> np.ndarray:
    """Gram-Schmidt on the two stored rows; the third row is their cross product.

    A degenerate input (zero or parallel rows) does not raise; it yields a matrix of
    zeros/NaN-free values only as far as the inputs allow, so callers that need a
    guarantee should check ``np.isfinite`` on the result.
    """
    r = _as_float(rot6d)
    a1, a2 = r[..., 0:3], r[..., 3:6]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), _EPS)
    a2p = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2p / np.maximum(np.linalg.norm(a2p, axis=-1, keepdims=True), _EPS)
    b3 = np.stack((b1[..., 1] * b2[..., 2] - b1[..., 2] * b2[..., 1],
                   b1[..., 2] * b2[..., 0] - b1[..., 0] * b2[..., 2],
                   b1[..., 0] * b2[..., 1] - b1[..., 1] * b2[..., 0]), axis=-1)
    return np.stack((b1, b2, b3), axis=-2)


def quat_to_matrix(quat) -> np.ndarray:
    q = _as_float(quat)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    )
    return np.stack(rows, axis=-1).reshape(*q.shape[:-1], 3, 3)


# For candidate k (x, y, z, w largest), which of (s^2/4, d01, d02, d12, s01, s02, s12)
# fills each of the quaternion's (x, y, z, w) slots.
_SHEPPERD = np.array([[0, 1, 2, 6], [1, 0, 3, 5], [2, 3, 0, 4], [6, 5, 4, 0]])


def matrix_to_quat(matrix) -> np.ndarray:
    """Shepperd's method (largest denominator first); the sign is chosen so w >= 0."""
    m = _as_float(matrix)
    batch = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    d01, s01 = m[:, 0, 1] + m[:, 1, 0], m[:, 1, 0] - m[:, 0, 1]
    d02, s02 = m[:, 0, 2] + m[:, 2, 0], m[:, 0, 2] - m[:, 2, 0]
    d12, s12 = m[:, 1, 2] + m[:, 2, 1], m[:, 2, 1] - m[:, 1, 2]
    cand = np.stack((1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22), -1)
    best = np.argmax(cand, axis=-1)
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(cand, best[:, None], -1)[:, 0], _EPS))
    # Candidate k has 4 q_k = s in slot k and the sums/differences / s in the others.
    terms = np.stack((s * s / 4, d01, d02, d12, s01, s02, s12), -1)  # (N, 7)
    q = np.take_along_axis(terms, _SHEPPERD[best], axis=1) / s[:, None]
    q = np.where(q[:, 3:4] < 0, -q, q)
    return q.reshape(*batch, 4)


def matrix_to_axis_angle(matrix) -> np.ndarray:
    """Rotation vector (axis * angle, angle in [0, pi])."""
    q = matrix_to_quat(matrix)
    xyz, w = q[..., :3], q[..., 3:4]
    sin_half = np.linalg.norm(xyz, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(sin_half, w)
    small = sin_half < 1e-7
    # angle / sin(angle / 2) -> 2 / w as the angle -> 0
    scale = np.where(small, 2.0 / np.maximum(w, _EPS), angle / np.maximum(sin_half, _EPS))
    return xyz * scale


def axis_angle_to_matrix(axis_angle) -> np.ndarray:
    """Rodrigues' formula."""
    v = _as_float(axis_angle)
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = angle / 2
    small = angle < 1e-7
    scale = np.where(small, 0.5 - angle**2 / 48, np.sin(half) / np.maximum(angle, _EPS))
    return quat_to_matrix(np.concatenate((v * scale, np.cos(half)), axis=-1))


def quat_to_rot6d(quat) -> np.ndarray:
    return matrix_to_rot6d(quat_to_matrix(quat))


def rot6d_to_axis_angle(rot6d) -> np.ndarray:
    return matrix_to_axis_angle(rot6d_to_matrix(rot6d))


def action10_to_sim7(action) -> np.ndarray:
    """``pos (3) | rot6d (6) | gripper (1)`` -> ``pos (3) | axis-angle (3) | gripper (1)``,
    the 7-d form robosuite's absolute OSC controller takes. Keeps the input dtype."""
    a = np.asarray(action)
    if a.shape[-1] != 10:
        raise ValueError(f"action must have 10 numbers in its last dimension, got shape {a.shape}")
    out_dtype = a.dtype if a.dtype in (np.float32, np.float64) else np.float64
    aa = rot6d_to_axis_angle(a[..., 3:9].astype(np.float64))
    return np.concatenate((a[..., 0:3], aa, a[..., 9:10]), axis=-1).astype(out_dtype)


def rpy_to_matrix(rpy) -> np.ndarray:
    """Fixed-axis roll (x), pitch (y), yaw (z) in radians, the convention of the
    xArm controller and SDK: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    a = _as_float(rpy)
    cr, sr = np.cos(a[..., 0]), np.sin(a[..., 0])
    cp, sp = np.cos(a[..., 1]), np.sin(a[..., 1])
    cy, sy = np.cos(a[..., 2]), np.sin(a[..., 2])
    rows = (
        cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
        sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
        -sp, cp * sr, cp * cr,
    )
    return np.stack(rows, axis=-1).reshape(*a.shape[:-1], 3, 3)


def matrix_to_rpy(matrix) -> np.ndarray:
    """Inverse of :func:`rpy_to_matrix`, pitch in [-pi/2, pi/2]. At gimbal lock
    (|pitch| = pi/2) roll is set to 0 and yaw carries the whole turn about z."""
    m = _as_float(matrix)
    sp = np.clip(-m[..., 2, 0], -1.0, 1.0)
    pitch = np.arcsin(sp)
    locked = np.abs(sp) > 1 - 1e-9
    roll = np.where(locked, 0.0, np.arctan2(m[..., 2, 1], m[..., 2, 2]))
    yaw = np.where(locked, np.arctan2(-m[..., 0, 1], m[..., 1, 1]), np.arctan2(m[..., 1, 0], m[..., 0, 0]))
    return np.stack((roll, pitch, yaw), axis=-1)


def rotation_angle(a, b) -> np.ndarray:
    """Angle (radians, in [0, pi]) of the rotation that takes matrix ``a`` to ``b``."""
    rel = np.swapaxes(_as_float(a), -1, -2) @ _as_float(b)
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def interpolate_rotation(a, b, fraction: float) -> np.ndarray:
    """The rotation ``fraction`` of the way from ``a`` to ``b`` along the shortest
    arc (geodesic): 0 gives ``a``, 1 gives ``b``."""
    a = _as_float(a)
    rel = matrix_to_axis_angle(np.swapaxes(a, -1, -2) @ _as_float(b))
    return a @ axis_angle_to_matrix(rel * float(fraction))
