"""Camera geometry of a MuJoCo scene in this project's convention (docs/architecture.md).

One home for the matrices the simulator reports with every frame and the reader derives
for files that carry MuJoCo states but no camera matrices (robomimic / MimicGen
layouts): both call these functions on a MuJoCo model and data, so the two agree by
construction.

``E`` maps world to camera coordinates in OpenCV axes (x right, y down, z forward);
``p = K @ (E @ [X, 1])[:3]`` gives ``(col, row) = p[:2] / p[2]`` in the upright image,
with pixel centres at integer coordinates (pixel ``i`` covers ``[i - 0.5, i + 0.5)``).
Only numpy and mujoco; no robosuite.
"""

from __future__ import annotations

import numpy as np

#: column signs turning a MuJoCo camera frame (looking down -z, y up) into an OpenCV one
GL_TO_CV = np.array([1.0, -1.0, -1.0])


def intrinsic_matrix(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """Pinhole intrinsics of a MuJoCo camera (square pixels, vertical field of view
    ``fovy_deg``) rendered at ``height`` x ``width``. robosuite's own matrix puts pixel
    centres at ``i + 0.5``; the principal point here is moved by -0.5 px to the
    project's integer centres."""
    f = 0.5 * height / np.tan(np.deg2rad(float(fovy_deg)) / 2.0)
    return np.array([[f, 0.0, width / 2.0 - 0.5], [0.0, f, height / 2.0 - 0.5], [0.0, 0.0, 1.0]])


def extrinsic_matrix(cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """World -> camera (OpenCV axes) from MuJoCo's ``data.cam_xpos[i]`` / ``data.cam_xmat[i]``."""
    rot = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3) * GL_TO_CV
    E = np.eye(4)
    E[:3, :3] = rot.T
    E[:3, 3] = -rot.T @ np.asarray(cam_xpos, dtype=np.float64)
    return E


def camera_matrices(model, data, cam_id: int, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """``(K, E)`` of camera ``cam_id`` for the kinematics currently in ``data``."""
    return (intrinsic_matrix(model.cam_fovy[cam_id], height, width),
            extrinsic_matrix(data.cam_xpos[cam_id], data.cam_xmat[cam_id]))
