"""Rotation conversions used by the policy's 10-d action and state.

The 6D representation is the first two rows of the rotation matrix, flattened
row-major (6 numbers). Quaternions are (x, y, z, w), robosuite's convention.
All functions take a trailing-dimension tensor and work on any leading batch shape.
"""

from __future__ import annotations

import torch


def matrix_to_rot6d(matrix: torch.Tensor) -> torch.Tensor:
    return matrix[..., :2, :].reshape(*matrix.shape[:-2], 6)


def rot6d_to_matrix(rot6d: torch.Tensor) -> torch.Tensor:
    """Gram-Schmidt on the two stored rows; the third row is their cross product."""
    a1, a2 = rot6d[..., 0:3], rot6d[..., 3:6]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-2)


def quat_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    q = torch.nn.functional.normalize(quat, dim=-1)
    x, y, z, w = q.unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    )
    return torch.stack(rows, dim=-1).reshape(*quat.shape[:-1], 3, 3)


def matrix_to_quat(matrix: torch.Tensor) -> torch.Tensor:
    """Shepperd's method: pick the largest of the four candidate denominators so
    the division is well conditioned for every rotation."""
    m = matrix
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    candidates = torch.stack(
        (1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22), dim=-1
    )
    best = candidates.argmax(-1)
    s = torch.sqrt(candidates.gather(-1, best.unsqueeze(-1)).squeeze(-1).clamp_min(1e-12)) * 2
    qx = torch.stack(
        (s / 4, (m[..., 0, 1] + m[..., 1, 0]) / s, (m[..., 0, 2] + m[..., 2, 0]) / s, (m[..., 2, 1] - m[..., 1, 2]) / s), -1
    )
    qy = torch.stack(
        ((m[..., 0, 1] + m[..., 1, 0]) / s, s / 4, (m[..., 1, 2] + m[..., 2, 1]) / s, (m[..., 0, 2] - m[..., 2, 0]) / s), -1
    )
    qz = torch.stack(
        ((m[..., 0, 2] + m[..., 2, 0]) / s, (m[..., 1, 2] + m[..., 2, 1]) / s, s / 4, (m[..., 1, 0] - m[..., 0, 1]) / s), -1
    )
    qw = torch.stack(
        ((m[..., 2, 1] - m[..., 1, 2]) / s, (m[..., 0, 2] - m[..., 2, 0]) / s, (m[..., 1, 0] - m[..., 0, 1]) / s, s / 4), -1
    )
    quat = torch.stack((qx, qy, qz, qw), dim=-2)
    quat = quat.gather(-2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    # One sign per rotation (w >= 0) so the result is unique.
    return torch.where(quat[..., 3:4] < 0, -quat, quat)


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    angle = axis_angle.norm(dim=-1, keepdim=True)
    half = angle / 2
    # sin(half)/angle -> 1/2 as angle -> 0; the series keeps small angles exact.
    small = angle < 1e-6
    scale = torch.where(small, 0.5 - angle**2 / 48, torch.sin(half) / angle.clamp_min(1e-12))
    quat = torch.cat((axis_angle * scale, torch.cos(half)), dim=-1)
    return quat_to_matrix(quat)


def matrix_to_axis_angle(matrix: torch.Tensor) -> torch.Tensor:
    quat = matrix_to_quat(matrix)
    xyz, w = quat[..., :3], quat[..., 3:4]
    sin_half = xyz.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(sin_half, w)
    small = sin_half < 1e-6
    scale = torch.where(small, 2 / w.clamp_min(1e-12), angle / sin_half.clamp_min(1e-12))
    return xyz * scale


def quat_to_rot6d(quat: torch.Tensor) -> torch.Tensor:
    return matrix_to_rot6d(quat_to_matrix(quat))


def rot6d_to_axis_angle(rot6d: torch.Tensor) -> torch.Tensor:
    return matrix_to_axis_angle(rot6d_to_matrix(rot6d))
