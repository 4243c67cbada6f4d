"""A stand-in for xarm-python-sdk's ``XArmAPI`` (no arm is here), shared by the xArm tests
and benchmarks/xarm_timing.py.

One :class:`FakeController` holds what the arm's controller would: its pose, mode and
state, error and warning codes, TCP offset and payload, the reduced-mode settings.
Each :class:`FakeXArmAPI` is one connection to it, as the SDK's is: every command
takes that connection's one lock for as long as its reply takes (``delays``, seconds
by method name; ``default_delay`` for the rest), like ``UxbusCmd.lock``, and every
call is logged with its time and connection. Connections with a report stream call
their callbacks from a thread of their own: ``real`` at 100 Hz (pose and joints),
``rich`` at 5 Hz. The arm follows each servo target at once (``follow=False``: it
stays where it is, for a blocked arm).
"""

from __future__ import annotations

import threading
import time

import numpy as np

REPORT_PERIODS = {"real": 0.01, "rich": 0.2, "normal": 0.2}


class FakeController:
    def __init__(self, *, error_code: int = 0, warn_code: int = 0, tcp_offset=(0.0, 0.0, 172.0, 0.0, 0.0, 0.0),
                 payload_kg: float = 0.82, axis: int = 7, pose=(300.0, 0.0, 200.0, np.pi, 0.0, 0.0),
                 default_delay: float = 0.0, delays: dict | None = None, follow: bool = True):
        self.lock = threading.Lock()  # guards the fields below, not a connection's command lock
        self.calls: list[tuple] = []  # (monotonic time, connection role, name, args, kwargs)
        self.error_code, self.warn_code = error_code, warn_code
        self.tcp_offset = list(tcp_offset)
        self.tcp_load = [payload_kg, [0.0, 0.0, 48.0]]
        self.axis = axis
        self.device_type = 7  # an xArm7 X4 in the SDK's tables (joint 4: -0.19..3.93 rad)
        self.pose = list(pose)
        self.joints = [0.0, -0.3, 0.0, 1.2, 0.0, 1.5, 0.0]
        self.mode, self.state = 0, 4
        self.reduced = {"mode": 0, "boundary": [999, -999, 999, -999, 999, -999], "tcp_speed": 1000.0,
                        "fence": 0, "collision_sensitivity": 3}
        self.default_delay = default_delay
        self.delays = dict(delays or {})
        self.follow = follow
        self.servo_result = 0
        self.ik_code = 0
        self.stopped_at: float | None = None

    def delay(self, name: str) -> float:
        return float(self.delays.get(name, self.default_delay))

    def log(self, role, name, args, kwargs) -> None:
        with self.lock:
            self.calls.append((time.monotonic(), role, name, args, kwargs))

    def names(self, role: str | None = None) -> list[str]:
        with self.lock:
            return [c[2] for c in self.calls if role is None or c[1] == role]

    def of(self, name: str) -> list[tuple]:
        with self.lock:
            return [c for c in self.calls if c[2] == name]


class FakeXArmAPI:
    """One connection; construct through :func:`factory`."""

    def __init__(self, controller: FakeController, ip: str, role: str, report_type: str | None):
        self.c, self.ip, self.role, self.report_type = controller, ip, role, report_type
        self.connected = False
        self._cmd_lock = threading.Lock()
        self._callbacks: list = []
        self._closed = threading.Event()

    # -- plumbing ------------------------------------------------------------------------
    def _call(self, name, *args, **kwargs):
        """Log the call and hold this connection's lock for its reply time."""
        with self._cmd_lock:
            self.c.log(self.role, name, args, kwargs)
            d = self.c.delay(name)
            if d > 0:
                time.sleep(d)

    def _report_loop(self) -> None:
        period = REPORT_PERIODS[self.report_type]
        while not self._closed.wait(period):
            with self.c.lock:
                data = {"cartesian": list(self.c.pose), "joints": list(self.c.joints),
                        "error_code": self.c.error_code, "warn_code": self.c.warn_code, "state": self.c.state}
            for cb in list(self._callbacks):
                cb(data)

    # -- connection ----------------------------------------------------------------------
    def connect(self):
        self._call("connect")
        self.connected = True
        if self.report_type is not None:
            threading.Thread(target=self._report_loop, daemon=True, name=f"fake-report-{self.role}").start()

    def disconnect(self):
        self._call("disconnect")
        self.connected = False
        self._closed.set()

    def register_report_location_callback(self, callback=None, report_cartesian=True, report_joints=True):
        self._callbacks.append(callback)
        return True

    def register_report_callback(self, callback=None, report_cartesian=True, report_joints=True, report_state=True,
                                 report_error_code=True, report_warn_code=True, report_mtable=True,
                                 report_mtbrake=True, report_cmd_num=True):
        self._callbacks.append(callback)
        return True

    # -- report properties ---------------------------------------------------------------
    @property
    def error_code(self):
        return self.c.error_code

    @property
    def warn_code(self):
        return self.c.warn_code

    @property
    def mode(self):
        return self.c.mode

    @property
    def axis(self):
        return self.c.axis

    @property
    def device_type(self):
        return self.c.device_type

    @property
    def tcp_offset(self):
        return list(self.c.tcp_offset)

    @property
    def tcp_load(self):
        return [self.c.tcp_load[0], list(self.c.tcp_load[1])]

    @property
    def collision_sensitivity(self):
        return self.c.reduced["collision_sensitivity"]

    # -- commands ------------------------------------------------------------------------
    def get_version(self):
        self._call("get_version")
        return 0, "v2.3.0"

    def get_robot_sn(self):
        self._call("get_robot_sn")
        return 0, "XI1304C2201A01"

    def get_err_warn_code(self, show=False, lang="en"):
        self._call("get_err_warn_code")
        if not self.connected:
            return -1, "xArm is not connect"
        return 0, [self.c.error_code, self.c.warn_code]

    def clean_error(self):
        self._call("clean_error")
        self.c.error_code = 0
        return 0

    def clean_warn(self):
        self._call("clean_warn")
        self.c.warn_code = 0
        return 0

    def motion_enable(self, enable=True, servo_id=None):
        self._call("motion_enable", enable=enable)
        return 0

    def set_mode(self, mode=0, detection_param=0):
        self._call("set_mode", mode)
        self.c.mode = mode
        return 0

    def set_state(self, state=0):
        self._call("set_state", state)
        self.c.state = 2 if state == 0 else state
        if state == 4 and self.c.stopped_at is None:
            self.c.stopped_at = time.monotonic()
        return 0

    def get_state(self):
        self._call("get_state")
        return 0, self.c.state

    def set_position(self, x=None, y=None, z=None, roll=None, pitch=None, yaw=None, radius=None, speed=None,
                     mvacc=None, mvtime=None, relative=False, is_radian=None, wait=False, timeout=None, **kwargs):
        self._call("set_position", x, y, z, roll, pitch, yaw, speed=speed, mvacc=mvacc, is_radian=is_radian,
                   wait=wait)
        if self.c.mode != 0:
            return 51  # wrong mode
        with self.c.lock:
            self.c.pose = [x, y, z, roll, pitch, yaw]
        return 0

    def set_servo_cartesian(self, mvpose, speed=None, mvacc=None, mvtime=0, is_radian=None, is_tool_coord=False,
                            **kwargs):
        self._call("set_servo_cartesian", list(mvpose), is_radian=is_radian)
        if self.c.servo_result:
            self.c.error_code = 24
            return self.c.servo_result
        if self.c.state == 4 or self.c.mode != 1:
            return 9  # not ready to move
        if self.c.follow:
            with self.c.lock:
                self.c.pose = list(mvpose)
        return 0

    def emergency_stop(self):
        self._call("emergency_stop")
        self.c.state = 4

    def get_inverse_kinematics(self, pose, input_is_radian=None, return_is_radian=None, limited=True,
                               ref_angles=None):
        self._call("get_inverse_kinematics", list(pose))
        return (self.c.ik_code, [0.0, -0.3, 0.0, 1.2, 0.0, 1.5, 0.0]) if not self.c.ik_code else (self.c.ik_code, [])

    def is_joint_limit(self, joint, is_radian=None):
        self._call("is_joint_limit", list(joint))
        return 0, False

    # -- controller limits ---------------------------------------------------------------
    def get_reduced_mode(self):
        self._call("get_reduced_mode")
        return 0, self.c.reduced["mode"]

    def get_reduced_states(self, is_radian=None):
        self._call("get_reduced_states")
        r = self.c.reduced
        return 0, [r["mode"], list(r["boundary"]), r["tcp_speed"], 180.0, [0.0] * 14, r["fence"], 0]

    def set_reduced_mode(self, on):
        self._call("set_reduced_mode", on)
        self.c.reduced["mode"] = int(bool(on))
        return 0

    def set_reduced_max_tcp_speed(self, speed):
        self._call("set_reduced_max_tcp_speed", speed)
        self.c.reduced["tcp_speed"] = float(speed)
        return 0

    def set_reduced_tcp_boundary(self, boundary):
        self._call("set_reduced_tcp_boundary", list(boundary))
        self.c.reduced["boundary"] = list(boundary)
        return 0

    def set_fence_mode(self, on):
        self._call("set_fence_mode", on)
        self.c.reduced["fence"] = int(bool(on))
        return [0]  # the SDK answers the raw reply list here

    def set_collision_sensitivity(self, value, wait=True):
        self._call("set_collision_sensitivity", value)
        self.c.reduced["collision_sensitivity"] = int(value)
        self.c.state = 2  # the SDK sets state 0 itself
        return 0

    # -- the xArm Gripper ----------------------------------------------------------------
    def set_gripper_mode(self, mode, **kwargs):
        self._call("set_gripper_mode", mode)
        return 0

    def set_gripper_enable(self, enable, **kwargs):
        self._call("set_gripper_enable", enable)
        return 0

    def set_gripper_speed(self, speed, **kwargs):
        self._call("set_gripper_speed", speed)
        return 0

    def set_gripper_position(self, pos, wait=False, speed=None, auto_enable=False, timeout=None, **kwargs):
        self._call("set_gripper_position", pos, wait=wait, **kwargs)
        return 0

    def get_gripper_position(self, **kwargs):
        self._call("get_gripper_position")
        return 0, 850.0


class FakeXArmAPIWithRobotiq(FakeXArmAPI):
    """The same connection with a Robotiq 2F on the tool bus."""

    robotiq_status = {"gPO": 0}

    def robotiq_reset(self, **kwargs):
        self._call("robotiq_reset")
        return 0, []

    def robotiq_set_activate(self, wait=True, timeout=3, **kwargs):
        self._call("robotiq_set_activate", wait=wait)
        return 0, []

    def robotiq_set_position(self, pos, speed=0xFF, force=0xFF, wait=True, timeout=5, **kwargs):
        self._call("robotiq_set_position", pos, wait=wait)
        self.robotiq_status = {"gPO": int(pos)}
        return 0, []

    def robotiq_get_status(self, number_of_registers=3, **kwargs):
        self._call("robotiq_get_status")
        return 0, []


def factory(controller: FakeController, made: list | None = None, api_class=FakeXArmAPI):
    """``api_factory`` for ``XArmSdkBackend``: one :class:`FakeXArmAPI` per connection,
    named by its report type (``real`` servo, ``rich`` monitor, ``none`` stop)."""
    roles = {"real": "servo", "rich": "monitor", None: "stop"}

    def make(ip, report_type=None, enable_report=True, **kwargs):
        rt = report_type if enable_report else None
        api = api_class(controller, ip, roles.get(rt, str(rt)), rt)
        if made is not None:
            made.append(api)
        return api

    return make


class StillCamera:
    """A camera stand-in (no RealSense here): the same black frame, stamped now."""

    def __init__(self, hw=(84, 84)):
        self.hw, self.frame_id = tuple(hw), 0

    def read(self):
        from clients.xarm.backend import CameraFrame

        self.frame_id += 1
        return CameraFrame(np.zeros((*self.hw, 3), np.uint8), time.time(), self.frame_id)

    def intrinsics(self):
        return None

    def extrinsics(self, state):
        return None

    def close(self):
        pass
