"""Real cameras for the two camera roles: Intel RealSense (pyrealsense2, by serial
number, colour stream, fixed exposure) and anything OpenCV can open (a V4L2
device number, a GStreamer pipeline, a video file).

Every frame is centre-cropped to the aspect of the model's image size and resized
to it (``fit_frame``), so the server sees exactly what it was trained on; the
intrinsics are carried through the same crop and resize. Extrinsics come from
calibration the user supplies: a fixed world-to-camera matrix for a third-person
camera, or the camera's pose in the tool frame (hand-eye calibration) for the
eye-in-hand camera (``camera_pose_in_tool``: the camera's pose in the TCP frame,
i.e. the transform taking camera coordinates to tool coordinates, as hand-eye
calibration tools report it), combined with the arm's pose at each frame.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from .backend import ArmError, ArmState, CameraFrame


def crop_box(src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> tuple[int, int, int, int]:
    """(top, left, height, width) of the largest centred crop of ``src_hw`` with the aspect of ``dst_hw``."""
    sh, sw = int(src_hw[0]), int(src_hw[1])
    dh, dw = int(dst_hw[0]), int(dst_hw[1])
    if sh * dw > sw * dh:  # source taller than wanted: crop rows
        h, w = max(1, round(sw * dh / dw)), sw
    else:
        h, w = sh, max(1, round(sh * dw / dh))
    return (sh - h) // 2, (sw - w) // 2, h, w


def fit_frame(image: np.ndarray, dst_hw: tuple[int, int]) -> np.ndarray:
    """Centre crop to the aspect of ``dst_hw``, then resize (area-averaging) to it."""
    from PIL import Image

    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ArmError(f"a camera frame must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
    top, left, h, w = crop_box(img.shape[:2], dst_hw)
    img = img[top:top + h, left:left + w]
    if (h, w) == tuple(dst_hw):
        return np.ascontiguousarray(img)
    out = Image.fromarray(img).resize((int(dst_hw[1]), int(dst_hw[0])), Image.Resampling.BOX)
    return np.asarray(out)


def fit_intrinsics(K: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """The intrinsics of :func:`fit_frame`'s output, pixel centres at integers."""
    top, left, h, w = crop_box(src_hw, dst_hw)
    sy, sx = dst_hw[0] / h, dst_hw[1] / w
    K = np.asarray(K, dtype=np.float64).copy()
    K[0, 2] -= left
    K[1, 2] -= top
    # pixel i covers [i - 0.5, i + 0.5): a scale maps centre c to (c + 0.5) s - 0.5
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 1] *= sx
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


def _pose_matrix(pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot, pos
    return T


class _Calibrated:
    """Extrinsics from a fixed world-to-camera matrix or a hand-eye calibration."""

    def __init__(self, world_to_camera: Any = None, camera_pose_in_tool: Any = None):
        if world_to_camera is not None and camera_pose_in_tool is not None:
            raise ValueError("give a fixed camera's world_to_camera or an eye-in-hand camera's camera_pose_in_tool, "
                             "not both")
        self._fixed = None if world_to_camera is None else self._matrix(world_to_camera, "world_to_camera")
        self._hand = None if camera_pose_in_tool is None else self._matrix(camera_pose_in_tool, "camera_pose_in_tool")

    @staticmethod
    def _matrix(m: Any, name: str) -> np.ndarray:
        a = np.asarray(m, dtype=np.float64)
        if a.shape != (4, 4) or not np.all(np.isfinite(a)) or not np.allclose(a[3], [0, 0, 0, 1]):
            raise ValueError(f"{name} must be a 4x4 homogeneous transform, got {a.tolist()}")
        return a

    def extrinsics(self, state: ArmState) -> np.ndarray | None:
        if self._fixed is not None:
            return self._fixed.copy()
        if self._hand is not None:  # camera pose in the base = tool pose @ camera-in-tool
            return np.linalg.inv(_pose_matrix(state.pos, state.rot) @ self._hand)
        return None


class OpenCVCamera(_Calibrated):
    """Any source ``cv2.VideoCapture`` opens: a device number, a pipeline or a file."""

    def __init__(self, source: int | str, image_hw: tuple[int, int], *, intrinsics: Any = None,
                 world_to_camera: Any = None, camera_pose_in_tool: Any = None, read_timeout_s: float = 1.0):
        super().__init__(world_to_camera, camera_pose_in_tool)
        try:
            import cv2
        except ImportError as exc:
            raise ArmError("OpenCV cameras need opencv-python (pip install opencv-python-headless)") from exc
        self._cv2 = cv2
        self.source, self.image_hw = source, tuple(int(x) for x in image_hw)
        self.cap = cv2.VideoCapture(source)
        # a live device queues frames; keep one, so that a read is the newest frame
        self.cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        if not self.cap.isOpened():
            raise ArmError(f"cannot open the OpenCV camera {source!r} (is it connected, and not in use by another "
                           "program?)")
        self.read_timeout_s = read_timeout_s
        self._K = None if intrinsics is None else np.asarray(intrinsics, dtype=np.float64)
        self._src_hw: tuple[int, int] | None = None
        self._count = 0

    def read(self) -> CameraFrame:
        deadline = time.monotonic() + self.read_timeout_s
        while True:
            ok, bgr = self.cap.read()
            stamp = time.time()
            if ok and bgr is not None:
                break
            if time.monotonic() > deadline:
                raise ArmError(f"the OpenCV camera {self.source!r} delivered no frame within {self.read_timeout_s} s")
            time.sleep(0.01)
        self._src_hw = bgr.shape[:2]
        self._count += 1
        rgb = self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB)
        return CameraFrame(image=fit_frame(rgb, self.image_hw), timestamp=stamp, frame_id=self._count)

    def intrinsics(self) -> np.ndarray | None:
        if self._K is None or self._src_hw is None:
            return None
        return fit_intrinsics(self._K, self._src_hw, self.image_hw)

    def close(self) -> None:
        self.cap.release()


class RealSenseCamera(_Calibrated):
    """An Intel RealSense colour stream, chosen by serial number, with exposure fixed
    (auto exposure changes the image statistics the policy was trained on)."""

    def __init__(self, serial: str, image_hw: tuple[int, int], *, width: int = 640, height: int = 480,
                 fps: int = 30, exposure: float | None = 150.0, world_to_camera: Any = None,
                 camera_pose_in_tool: Any = None, timeout_ms: int = 1000):
        super().__init__(world_to_camera, camera_pose_in_tool)
        try:
            import pyrealsense2 as rs
        except ImportError as exc:
            raise ArmError("RealSense cameras need pyrealsense2: pip install 'focuspool-client[xarm]'") from exc
        self._rs = rs
        self.serial, self.image_hw, self.timeout_ms = str(serial), tuple(int(x) for x in image_hw), timeout_ms
        self.pipeline = rs.pipeline()
        config = rs.config()
        config.enable_device(self.serial)
        config.enable_stream(rs.stream.color, int(width), int(height), rs.format.rgb8, int(fps))
        try:
            profile = self.pipeline.start(config)
        except RuntimeError as exc:
            raise ArmError(f"cannot start the RealSense camera with serial {self.serial}: {exc} (is it plugged "
                           "in over USB 3, and is the serial right? `rs-enumerate-devices` lists them)") from exc
        sensor = profile.get_device().first_color_sensor()
        if exposure is not None:
            sensor.set_option(rs.option.enable_auto_exposure, 0)
            sensor.set_option(rs.option.exposure, float(exposure))
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self._K = np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0.0, 0.0, 1.0]])
        self._src_hw = (int(height), int(width))

    def read(self) -> CameraFrame:
        try:
            frames = self.pipeline.wait_for_frames(self.timeout_ms)
        except RuntimeError as exc:
            raise ArmError(
                f"the RealSense camera {self.serial} delivered no frame within {self.timeout_ms} ms"
            ) from exc
        color = frames.get_color_frame()
        if not color:
            raise ArmError(f"the RealSense camera {self.serial} delivered a frame set without a colour frame")
        image = np.asanyarray(color.get_data())
        # the frame's own timestamp only where it is on the system clock (in the
        # hardware clock domain it is not Unix time, and the server would find it stale)
        domain = color.get_frame_timestamp_domain()
        on_system_clock = domain in (self._rs.timestamp_domain.global_time, self._rs.timestamp_domain.system_time)
        stamp = color.get_timestamp() / 1000.0 if on_system_clock else time.time()
        return CameraFrame(image=fit_frame(image, self.image_hw), timestamp=stamp,
                           frame_id=int(color.get_frame_number()))

    def intrinsics(self) -> np.ndarray | None:
        return fit_intrinsics(self._K, self._src_hw, self.image_hw)

    def close(self) -> None:
        self.pipeline.stop()


def camera_from_config(role: str, cfg: dict, image_hw: tuple[int, int]):
    """A camera from one entry of the cameras file (docs/xarm.md)."""
    cfg = dict(cfg)
    kind = cfg.pop("type", None)
    known = {"realsense": {"serial", "width", "height", "fps", "exposure", "world_to_camera", "camera_pose_in_tool"},
             "opencv": {"source", "intrinsics", "world_to_camera", "camera_pose_in_tool"}}
    if kind not in known:
        raise ValueError(f"cameras.{role}.type must be 'realsense' or 'opencv', got {kind!r}")
    unknown = sorted(set(cfg) - known[kind])
    if unknown:
        raise ValueError(f"cameras.{role}: unknown field(s) {', '.join(unknown)} for a {kind} camera")
    if kind == "realsense":
        if "serial" not in cfg:
            raise ValueError(f"cameras.{role}.serial is required for a RealSense camera")
        return RealSenseCamera(cfg.pop("serial"), image_hw, **cfg)
    if "source" not in cfg:
        raise ValueError(f"cameras.{role}.source is required for an OpenCV camera (a device number or a path)")
    return OpenCVCamera(cfg.pop("source"), image_hw, **cfg)
