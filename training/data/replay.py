"""What a demo file's MuJoCo states say about the scene, recovered without robosuite.

robomimic and MimicGen files carry, per demo, the flattened MuJoCo state of every frame
(``states``: time | qpos | qvel) and the scene's model XML (``attrs["model_file"]``),
but no camera matrices, and (robosuite <= 1.5) report the hand *body's* orientation
where the controller tracks the grip *site*. Replaying the states through MuJoCo's
kinematics recovers both exactly: the cameras' intrinsics and per-frame extrinsics (in
the convention of :mod:`clients.sim.geometry`, the one the simulator reports), and the
grip site's pose.
"""

from __future__ import annotations

import hashlib
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import lru_cache

import mujoco
import numpy as np

from clients.sim.geometry import camera_matrices

#: the grip site of the first gripper, as robosuite names it (1.5: ``gripper0_right_grip_site``;
#: up to 1.4: ``gripper0_grip_site``)
GRIP_SITE_PATTERN = re.compile(r"^gripper0_(right_)?grip_site$")


class ReplayError(ValueError):
    """The states or the model XML cannot be replayed."""


def _local_robosuite_assets(xml: str) -> str:
    """Point mesh and texture files that do not exist here at this machine's robosuite
    install: a model XML saved elsewhere names the collecting machine's absolute paths.
    A missing path is re-rooted after one of its ``robosuite`` components, the last one
    whose re-rooted file exists (MimicGen keeps assets under ``mimicgen/models/robosuite``,
    whose tail then matches nothing and the path is left for MuJoCo to report)."""
    try:
        import robosuite
    except ImportError:  # without robosuite the paths are used as they are
        return xml
    root_dir = os.path.dirname(robosuite.__file__)
    tree = ET.fromstring(xml)
    asset = tree.find("asset")
    if asset is None:
        return xml
    for elem in [*asset.findall("mesh"), *asset.findall("texture")]:
        path = elem.get("file")
        if not path:
            continue
        if os.path.exists(path):
            continue
        parts = path.replace("\\", "/").split("/")
        for i in reversed([i for i, p in enumerate(parts) if p == "robosuite"]):
            candidate = "/".join([root_dir, *parts[i + 1:]])
            if os.path.exists(candidate):
                elem.set("file", candidate)
                break
    return ET.tostring(tree, encoding="unicode")


@lru_cache(maxsize=8)
def _compiled(xml_digest: str, xml: str) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_string(_local_robosuite_assets(xml))
    except Exception as exc:  # mujoco raises ValueError with the compiler's message
        raise ReplayError(f"the model XML does not compile: {exc}") from exc


def compile_model(xml: str) -> mujoco.MjModel:
    """The MuJoCo model of an XML string (the demos of one file usually share one)."""
    return _compiled(hashlib.sha256(xml.encode()).hexdigest(), xml)


@dataclass
class Replay:
    intrinsics: dict[str, np.ndarray] = field(default_factory=dict)  # cam -> (3, 3)
    extrinsics: dict[str, np.ndarray] = field(default_factory=dict)  # cam -> (T, 4, 4)
    site_pos: np.ndarray | None = None  # (T, 3) grip-site position, world frame
    site_rot: np.ndarray | None = None  # (T, 3, 3) grip-site orientation, world frame
    site_name: str | None = None


def replay_states(xml: str, states: np.ndarray, cameras: dict[str, tuple[int, int]]) -> Replay:
    """Replay ``states`` (T, 1 + nq + nv) through the model's kinematics.

    ``cameras`` maps camera names to the (height, width) their images were rendered at.
    Raises :class:`ReplayError` when a camera or the grip site is not in the model or the
    states do not fit it."""
    model = compile_model(xml)
    states = np.asarray(states, dtype=np.float64)
    want = 1 + model.nq + model.nv
    if states.ndim != 2 or states.shape[1] < want:
        raise ReplayError(f"states have shape {states.shape}; the model needs (T, {want}) = time | qpos({model.nq}) | "
                          f"qvel({model.nv})")
    cam_ids = {}
    for cam in cameras:
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam)
        if cid < 0:
            raise ReplayError(f"camera {cam!r} is not in the model XML")
        cam_ids[cam] = cid
    sites = [model.site(i).name for i in range(model.nsite) if GRIP_SITE_PATTERN.match(model.site(i).name)]
    site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, sites[0]) if sites else -1

    data = mujoco.MjData(model)
    T = states.shape[0]
    out = Replay(site_name=sites[0] if sites else None)
    ext = {cam: np.empty((T, 4, 4)) for cam in cameras}
    pos, rot = np.empty((T, 3)), np.empty((T, 3, 3))
    for t in range(T):
        data.time = states[t, 0]
        data.qpos[:] = states[t, 1:1 + model.nq]
        data.qvel[:] = states[t, 1 + model.nq:1 + model.nq + model.nv]
        # frames from qpos alone: kinematics, the centres of mass (cameras that track them), cameras
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_camlight(model, data)
        for cam, cid in cam_ids.items():
            K, ext[cam][t] = camera_matrices(model, data, cid, *cameras[cam])
            out.intrinsics[cam] = K
        if site_id >= 0:
            pos[t] = data.site_xpos[site_id]
            rot[t] = data.site_xmat[site_id].reshape(3, 3)
    out.extrinsics = ext
    if site_id >= 0:
        out.site_pos, out.site_rot = pos, rot
    return out
