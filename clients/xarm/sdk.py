"""The real xArm7 through xarm-python-sdk, in servo mode (mode 1).

Why servo mode 1 and not online trajectory mode 7: mode 1 exists on every xArm
firmware that ships the SDK's ``set_servo_cartesian``, takes one target per call
and executes only the latest, so there is never a queue whose latency can grow
(mode 0 queues every command). It ignores speed and acceleration arguments and
moves to each target as fast as it can, which is the known hazard with sparse
targets; the streamer (``clients.xarm.streamer``) answers it by sending targets
at the servo rate (100 Hz by default), interpolated from the 10 Hz chunk rows and
bounded by the safety layer's limits. Keeping the limits in our own loop makes the
simulated twin and the real arm share one code path; the controller's own reduced
mode, TCP boundary and collision sensitivity are set from the same limits as a
second layer (``controller_limits``), and restored at exit.

Three connections, because the SDK serialises every command of one connection
under one lock, held until the controller answers (``UxbusCmd.lock``):

- ``api``: the servo stream, and the pose and joint report at 100 Hz
  (``report_type='real'``, port 30003), read without a command round trip;
- ``aux``: the 5 Hz rich report (error and warning codes, TCP offset, payload,
  axis count) and the gripper's commands and reads, which are round trips over the
  tool's serial bus that must not take the servo stream's lock;
- ``stop_api``: nothing but the stop, so it never waits behind a blocked servo call
  or a gripper round trip. The controller takes several connections at once (UFACTORY
  Studio and an SDK program run side by side).

Start and end: :meth:`enable` checks the controller (pending errors; TCP offset,
payload and axis count against ``ArmSettings``, at :meth:`connect`), sets the
controller limits, moves to ``start_pose`` in position mode at ``start_speed`` and
then enters servo mode; :meth:`close` stops, restores the controller limits and
leaves the arm in mode 0 / state 0, as UFACTORY's own examples do.

Units: the SDK speaks millimetres and roll/pitch/yaw (radians with
``is_radian=True``, fixed axes, ``R = Rz(yaw) Ry(pitch) Rx(roll)``); this module
converts to and from metres and rotation matrices at its boundary. Gripper state
reported to the policy: the opening as a fraction, 0 closed .. 1 open
(``clients.xarm.grippers``).

Every SDK call's return code is checked; a failure raises :class:`ArmError` with
the call, the code's meaning and, where the controller reports one, its error or
warning code with the SDK's own title for it.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any, Callable

import numpy as np

from .. import rotation
from .arm_settings import ArmSettings
from .backend import ArmBackend, ArmError, ArmState
from .grippers import Gripper, make_gripper
from .guards import GuardError
from .safety import SafetyLimits

#: SDK return codes (xarm.x3.code.APIState) and what they mean
API_CODES: dict[int, str] = {
    -1: "not connected", -2: "not ready (motion not enabled or state not set)", -3: "API exception (bad argument?)",
    -4: "command does not exist", -6: "Cartesian limit", -7: "joint limit", -8: "out of range",
    -9: "emergency stop", 1: "the controller has an uncleared error", 2: "the controller has an uncleared warning",
    3: "reply timed out", 4: "bad reply length", 5: "bad reply sequence number", 6: "bad protocol flag",
    7: "reply does not match the command", 8: "send failed", 9: "not ready to move", 10: "invalid result",
    11: "other error", 12: "parameter error", 21: "modbus baud rate not supported",
    22: "end-effector modbus baud rate not correct", 23: "modbus reply length error", 51: "wrong mode",
    102: "the gripper (end effector) has a fault", 103: "the gripper (end effector) is not enabled",
}
#: the arm's states (get_state)
STATES = {1: "moving", 2: "sleeping (ready)", 3: "paused", 4: "stopped", 5: "changing mode"}
POSITION_MODE, SERVO_MODE, TEACH_MODE = 0, 1, 2
#: the controller's own limits sit this far outside ours, so that they catch a failure
#: of our layer without faulting the arm in normal running
CONTROLLER_BOUNDARY_MARGIN_MM = 20.0
CONTROLLER_SPEED_MARGIN = 1.25


def controller_text(kind: str, code: int) -> str:
    """The SDK's own English title for a controller error or warning code."""
    try:
        from xarm.core.config import x_code

        cls = x_code.ControllerError if kind == "error" else x_code.ControllerWarn
        return str(cls(code).title["en"])
    except Exception:
        return "see the xArm controller error code table"


def default_api_factory(ip: str, **kwargs) -> Any:
    try:
        from xarm.wrapper import XArmAPI
    except ImportError as exc:
        raise ArmError("the real arm needs xarm-python-sdk: pip install 'focuspool-client[xarm]'") from exc
    return XArmAPI(ip, is_radian=True, do_not_open=True, **kwargs)


def err_warn(api: Any) -> tuple[int, int, int]:
    """``(code, error, warning)`` from ``get_err_warn_code``, which answers ``(code, [err,
    warn])`` but ``(-1, "xArm is not connect")`` once the link has dropped."""
    ret = api.get_err_warn_code()
    code = int(ret[0])
    codes = ret[1] if len(ret) > 1 else None
    if code != 0 or not isinstance(codes, (list, tuple)) or len(codes) < 2:
        return (code if code != 0 else 10), 0, 0
    return code, int(codes[0] or 0), int(codes[1] or 0)


class XArmSdkBackend(ArmBackend):
    name = "xarm7-sdk"
    robot = "XArm7"
    frame = "base"

    #: the gripper's position is read over the tool's serial bus: at most this often
    GRIPPER_READ_S = 0.2
    #: how long connect() waits for the first reports
    FIRST_REPORT_S = 2.0

    def __init__(self, ip: str, settings: ArmSettings | None = None, *, limits: SafetyLimits | None = None,
                 clear_errors: bool = False, api_factory: Callable[..., Any] | None = None,
                 ready_timeout_s: float = 3.0):
        self.ip = ip
        self.settings = settings or ArmSettings()
        self.limits = limits or SafetyLimits()
        self.servo_rate_hz = float(self.settings.servo_rate_hz)
        self.gripper_driver: Gripper | None = (None if self.settings.gripper == "none" else
                                               make_gripper(self.settings.gripper, **self.settings.gripper_settings))
        self.gripper_state = ("opening fraction, 0 closed .. 1 open, of the "
                              f"{self.settings.gripper} gripper" if self.gripper_driver else "none (no gripper)")
        self.clear_errors = clear_errors
        self.api_factory = api_factory or default_api_factory
        self.ready_timeout_s = ready_timeout_s
        self.api: Any = None
        self.aux: Any = None
        self.stop_api: Any = None
        self.version: str | None = None
        #: what the controller reported at connect (firmware, serial number, axes, TCP, payload)
        self.controller: dict = {}
        self._stop_lock = threading.Lock()
        self._report_lock = threading.Lock()
        self._report: tuple[float, list, list] | None = None  # (monotonic time, pose, joints)
        self._prev_joints: tuple[float, np.ndarray] | None = None
        self._first_report = threading.Event()
        self._first_rich = threading.Event()
        self._gripper_opening = 1.0
        self._gripper_read_at = -1e9
        self._saved_limits: dict | None = None
        self._enabled = False
        self.reported: list[str] = []  # every controller error/warning seen, as text

    # -- helpers -----------------------------------------------------------------------------
    def _check(self, what: str, code: int) -> None:
        if code == 0:
            return
        msg = f"{what} failed with SDK code {code} ({API_CODES.get(code, 'unknown code')})"
        if code in (1, 2, 9):
            msg += "; " + self._err_warn_text()
        raise ArmError(msg)

    def _err_warn_text(self) -> str:
        try:
            code, err, warn = err_warn(self.aux or self.api)
        except Exception as exc:
            return f"reading the error/warning codes failed too ({exc})"
        if code != 0:
            return f"reading the error/warning codes failed (SDK code {code}: {API_CODES.get(code, '?')})"
        parts = []
        if err:
            parts.append(f"controller error C{err}: {controller_text('error', err)}")
        if warn:
            parts.append(f"controller warning W{warn}: {controller_text('warn', warn)}")
        return "; ".join(parts) or "no controller error or warning is set"

    def _open(self, role: str, **kwargs) -> Any:
        try:
            api = self.api_factory(self.ip, **kwargs)
            api.connect()
        except ArmError:
            raise
        except Exception as exc:
            raise ArmError(f"cannot connect to the xArm at {self.ip} ({role} connection): {type(exc).__name__}: "
                           f"{exc}. Check that the control box is on, that this computer is on its subnet (the "
                           "arm's default address is 192.168.1.xxx) and that no other program holds the "
                           "connection.") from exc
        if not getattr(api, "connected", False):
            raise ArmError(f"cannot connect to the xArm at {self.ip} ({role} connection): the SDK reports no "
                           "connection. Check the network cable, the address and that the control box is on.")
        return api

    def _on_report(self, data: dict) -> None:
        pose, joints = data.get("cartesian"), data.get("joints")
        if pose is None or joints is None:
            return
        with self._report_lock:
            self._report = (time.monotonic(), list(pose), list(joints))
        self._first_report.set()

    # -- ArmBackend --------------------------------------------------------------------------
    def connect(self) -> None:
        self.api = self._open("servo", report_type="real")
        self.aux = self._open("monitor", report_type="rich")
        self.stop_api = self._open("stop", enable_report=False)
        self.api.register_report_location_callback(self._on_report, report_cartesian=True, report_joints=True)
        self.aux.register_report_callback(lambda data: self._first_rich.set(), report_cartesian=False,
                                          report_joints=False)
        code, version = self.aux.get_version()
        self._check("get_version", code)
        self.version = str(version)
        code, sn = self.aux.get_robot_sn()
        self._check("get_robot_sn", code)
        for event, what in ((self._first_report, "pose report (port 30003)"),
                            (self._first_rich, "state report (port 30002)")):
            if not event.wait(self.FIRST_REPORT_S):
                raise ArmError(f"no {what} from the xArm at {self.ip} within {self.FIRST_REPORT_S:g} s; check that "
                               "the firewall lets the report ports through")
        load = self.aux.tcp_load or [0.0, [0.0, 0.0, 0.0]]
        self.controller = {"firmware": self.version, "serial_number": str(sn), "axes": int(self.aux.axis),
                           "tcp_offset_mm": [round(float(v), 3) for v in list(self.aux.tcp_offset)[:3]],
                           "tcp_rpy_deg": [round(math.degrees(float(v)), 3) for v in list(self.aux.tcp_offset)[3:6]],
                           "payload_kg": float(load[0]), "payload_cog_mm": [float(v) for v in load[1]]}
        code, err, warn = err_warn(self.aux)
        self._check("get_err_warn_code", code)
        if err or warn:
            self.reported.append(self._err_warn_text())
        self.check_controller()
        self.state()  # fails here, not at the first servo tick, if the arm cannot be read

    def check_controller(self) -> None:
        """The controller's axis count, TCP offset and payload against the settings
        (``GuardError`` naming the setting); call after :meth:`connect`."""
        c, st = self.controller, self.settings
        if c["axes"] != 7:
            raise GuardError(f"the controller at {self.ip} reports {c['axes']} axes; this client drives the xArm7")
        offset, payload = st.expected_tool()
        off = np.subtract(c["tcp_offset_mm"], offset)
        rpy = np.subtract(c["tcp_rpy_deg"], st.tcp_rpy_deg)
        rpy = (rpy + 180.0) % 360.0 - 180.0
        if np.abs(off).max() > st.tcp_tolerance_mm or np.abs(rpy).max() > st.tcp_tolerance_deg:
            raise GuardError(
                f"the controller's TCP offset is {c['tcp_offset_mm']} mm, rpy {c['tcp_rpy_deg']} deg, but the "
                f"{st.gripper!r} tool needs {list(offset)} mm, rpy {list(st.tcp_rpy_deg)} deg (tcp_offset_mm, "
                f"tcp_rpy_deg; tolerance {st.tcp_tolerance_mm:g} mm, {st.tcp_tolerance_deg:g} deg). Every pose "
                "would be the wrong point's: set the TCP in UFACTORY Studio (Settings > TCP) or fix the arm settings")
        if abs(c["payload_kg"] - payload) > st.payload_tolerance_kg:
            raise GuardError(f"the controller's TCP payload is {c['payload_kg']:g} kg, but the {st.gripper!r} tool "
                             f"weighs {payload:g} kg (payload_kg, tolerance {st.payload_tolerance_kg:g} kg); a wrong "
                             "payload skews the collision detection. Set it in UFACTORY Studio or fix the settings")

    def joint_limits(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The arm's joint ranges as the SDK's tables give them for this controller's
        device type, or None where the SDK has none for it."""
        try:
            from xarm.core.config.x_config import XCONF

            tables = XCONF.Robot.JOINT_LIMITS.get(int(self.aux.axis), {})
            sn = str(self.controller.get("serial_number") or "")
            # the SDK's own rule: arms numbered 1305..8499 have the "<axis>1305" ranges
            later = sn[2:6].isdigit() and 1305 <= int(sn[2:6]) < 8500
            table = tables.get(int(f"{int(self.aux.axis)}1305") if later else int(self.aux.device_type))
        except Exception:
            return None
        if not table:
            return None
        ranges = np.array(table, dtype=np.float64)
        return ranges[:, 0], ranges[:, 1]

    def reachable(self, pos: np.ndarray, rot: np.ndarray) -> str | None:
        """Why a pose cannot be reached (None when it can): beyond ``reach_m`` of the
        shoulder, or the controller's own inverse kinematics fails or lands on a joint limit."""
        st = self.settings
        dist = float(np.linalg.norm(np.asarray(pos) - [0.0, 0.0, st.shoulder_height_m]))
        if dist > st.reach_m:
            return f"{dist:.3f} m from the shoulder, beyond reach_m {st.reach_m:g} m"
        pose = list(np.asarray(pos) * 1000.0) + list(rotation.matrix_to_rpy(rot))
        code, joints = self.aux.get_inverse_kinematics(pose, input_is_radian=True, return_is_radian=True)
        if code != 0:
            return f"the controller's inverse kinematics failed (SDK code {code}: {API_CODES.get(code, '?')})"
        code, limit = self.aux.is_joint_limit(joints, is_radian=True)
        if code == 0 and limit:
            return "the controller's inverse kinematics puts a joint at its limit"
        return None

    def enable(self) -> None:
        """Enable motion, set the controller limits (once), go to the start pose in
        position mode and enter servo mode. A controller warning is reported and
        cleared; a controller error (a collision, a joint limit, an emergency stop) is
        cleared only with ``clear_errors`` (``--clear-errors``), after a person has
        seen it: otherwise this refuses, naming the code."""
        self._clear_or_refuse()
        if self.settings.controller_limits and self._saved_limits is None:
            self._set_controller_limits()
        self._check("motion_enable", self.api.motion_enable(enable=True))
        self._set_mode(POSITION_MODE)
        self._move_to_start()
        self._set_mode(SERVO_MODE)
        self._enabled = True
        self._setup_gripper()

    def _clear_or_refuse(self) -> None:
        code, err, warn = err_warn(self.aux)
        self._check("get_err_warn_code", code)
        if err and not self.clear_errors:
            raise ArmError(f"the controller reports {self._err_warn_text()}. Find and remove the cause, then run "
                           "again with --clear-errors to clear it.")
        if err or warn:
            self.reported.append("cleared at enable: " + self._err_warn_text())
            if err:
                self._check("clean_error", self.api.clean_error())
            if warn:
                self._check("clean_warn", self.api.clean_warn())

    def _set_mode(self, mode: int) -> None:
        self._check(f"set_mode({mode})", self.api.set_mode(mode))
        self._check("set_state(0)", self.api.set_state(0))
        deadline = time.monotonic() + self.ready_timeout_s
        while True:
            code, state = self.api.get_state()
            self._check("get_state", code)
            if state in (1, 2):
                break
            if time.monotonic() > deadline:
                raise ArmError(f"the arm did not become ready within {self.ready_timeout_s} s (state {state}: "
                               f"{STATES.get(state, '?')}); {self._err_warn_text()}")
            time.sleep(0.05)
        self._wait_mode(mode)

    def _move_to_start(self) -> None:
        pose = self.settings.start_pose
        if pose is None:
            return
        pos, rot = np.asarray(pose[:3]), rotation.rpy_to_matrix(np.radians(pose[3:]))
        lo, hi = np.array(self.limits.workspace_min), np.array(self.limits.workspace_max)
        if np.any(pos < lo) or np.any(pos > hi):
            raise GuardError(f"start_pose {list(pose[:3])} m is outside the workspace box {list(lo)}..{list(hi)}")
        why = self.reachable(pos, rot)
        if why:
            raise GuardError(f"start_pose {list(pose)} cannot be reached: {why}")
        mm = list(pos * 1000.0)
        rpy = list(np.radians(pose[3:]))
        self._check("set_position (to start_pose)", self.api.set_position(
            *mm, *rpy, speed=self.settings.start_speed * 1000.0, mvacc=500.0, is_radian=True, wait=True))
        deadline = time.monotonic() + 1.0  # the report is at most 10 ms behind the move's end
        while float(np.linalg.norm((now := self.state()).pos - pos)) > 0.005:
            if time.monotonic() > deadline:
                raise ArmError(f"the arm did not reach start_pose: it stands at {np.round(now.pos, 4).tolist()} m; "
                               f"{self._err_warn_text()}")
            time.sleep(0.01)

    def _set_controller_limits(self) -> None:
        """The controller's reduced mode from our box and speed, with a margin, plus the
        fence and collision sensitivity; what was set before is kept to restore."""
        lim, m = self.limits, CONTROLLER_BOUNDARY_MARGIN_MM
        code, mode = self.aux.get_reduced_mode()
        self._check("get_reduced_mode", code)
        code, states = self.aux.get_reduced_states()
        self._check("get_reduced_states", code)
        self._saved_limits = {"reduced_mode": int(mode), "states": list(states),
                              "collision_sensitivity": int(self.aux.collision_sensitivity)}
        lo, hi = np.array(lim.workspace_min) * 1000.0, np.array(lim.workspace_max) * 1000.0
        boundary = [hi[0] + m, lo[0] - m, hi[1] + m, lo[1] - m, hi[2] + m, lo[2] - m]
        # set_collision_sensitivity puts the arm in state 0 itself: before motion is enabled
        self._check("set_collision_sensitivity",
                    self.api.set_collision_sensitivity(int(self.settings.collision_sensitivity)))
        self._check("set_reduced_tcp_boundary", self.api.set_reduced_tcp_boundary([int(round(v)) for v in boundary]))
        self._check("set_reduced_max_tcp_speed",
                    self.api.set_reduced_max_tcp_speed(lim.max_speed * 1000.0 * CONTROLLER_SPEED_MARGIN))
        self._check("set_fence_mode", _code(self.api.set_fence_mode(True)))
        self._check("set_reduced_mode", self.api.set_reduced_mode(True))

    def _restore_controller_limits(self) -> None:
        saved, self._saved_limits = self._saved_limits, None
        if saved is None:
            return
        states = saved["states"]
        if len(states) >= 3:
            self._check("set_reduced_tcp_boundary", self.api.set_reduced_tcp_boundary(list(states[1])))
            self._check("set_reduced_max_tcp_speed", self.api.set_reduced_max_tcp_speed(states[2]))
        if len(states) >= 6:
            self._check("set_fence_mode", _code(self.api.set_fence_mode(bool(states[5]))))
        self._check("set_reduced_mode", self.api.set_reduced_mode(bool(saved["reduced_mode"])))
        self._check("set_collision_sensitivity", self.api.set_collision_sensitivity(saved["collision_sensitivity"]))

    def _setup_gripper(self) -> None:
        """After a power cycle a gripper takes no position command before this."""
        if self.gripper_driver is not None:
            self.gripper_driver.setup(self.aux, self._check)

    def _wait_mode(self, mode: int) -> None:
        """set_mode can be refused silently (the SDK still answers 0 to servo commands
        in the wrong mode): wait until the controller reports the mode asked for."""
        deadline = time.monotonic() + self.ready_timeout_s
        while getattr(self.api, "mode", mode) != mode:
            if time.monotonic() > deadline:
                raise ArmError(f"the arm did not enter mode {mode} within {self.ready_timeout_s} s (it reports "
                               f"mode {getattr(self.api, 'mode', '?')}); {self._err_warn_text()}")
            time.sleep(0.05)

    def state(self) -> ArmState:
        """From the 100 Hz report (no command round trip); the error and warning codes
        from the 5 Hz one. A report older than ``report_timeout_s`` is refused."""
        with self._report_lock:
            report = self._report
        now = time.monotonic()
        if report is None or now - report[0] > self.settings.report_timeout_s:
            age = "none yet" if report is None else f"the last {now - report[0]:.2f} s ago"
            raise ArmError(f"the arm's pose report stopped ({age}; report_timeout_s "
                           f"{self.settings.report_timeout_s:g}): the link is down or the controller stalled")
        t, pose, joints = report
        q = np.asarray(joints[:7], dtype=np.float64)
        prev = self._prev_joints
        vel = np.zeros(7) if prev is None or t <= prev[0] else (q - prev[1]) / (t - prev[0])
        if prev is None or t > prev[0]:
            self._prev_joints = (t, q)
        return ArmState(pos=np.asarray(pose[:3], dtype=np.float64) / 1000.0,
                        rot=rotation.rpy_to_matrix(np.asarray(pose[3:6], dtype=np.float64)),
                        gripper=self._gripper_reading(now), joint_pos=q, joint_vel=vel, timestamp=time.time(),
                        error_code=int(getattr(self.aux, "error_code", 0) or 0),
                        warn_code=int(getattr(self.aux, "warn_code", 0) or 0))

    def _gripper_reading(self, now: float) -> float:
        if self.gripper_driver is not None and now - self._gripper_read_at >= self.GRIPPER_READ_S:
            self._gripper_opening = self.gripper_driver.opening(self.gripper_driver.position(self.aux, self._check))
            self._gripper_read_at = now
        return self._gripper_opening

    def servo(self, pos: np.ndarray, rot: np.ndarray) -> None:
        mm = (np.asarray(pos, dtype=np.float64) * 1000.0).tolist()
        rpy = rotation.matrix_to_rpy(np.asarray(rot, dtype=np.float64)).tolist()
        self._check("set_servo_cartesian", self.api.set_servo_cartesian(mm + rpy, is_radian=True))

    def gripper(self, command: float) -> None:
        if self.gripper_driver is not None:
            self.gripper_driver.command(self.aux, command, self._check)

    def stop(self) -> None:
        # Never raises: it runs on the way out of every failure, over the connection that
        # carries nothing else. If the stop state cannot be set, the SDK's emergency_stop
        # retries it (for up to 3 s); neither replaces the control box's emergency stop.
        with self._stop_lock:
            for api in (self.stop_api, self.api):
                if api is None:
                    continue
                try:
                    if api.set_state(4) == 0:
                        return
                except Exception:
                    pass
                try:
                    api.emergency_stop()
                    return
                except Exception:
                    pass

    def teach(self, on: bool) -> None:
        """Manual (hand-guiding) mode 2 on, or back to servo mode 1; a pending
        controller error refuses it as :meth:`enable` does."""
        self._clear_or_refuse()
        self._check("motion_enable", self.api.motion_enable(enable=True))
        mode = TEACH_MODE if on else SERVO_MODE
        self._check(f"set_mode({mode})", self.api.set_mode(mode))
        self._check("set_state(0)", self.api.set_state(0))
        self._wait_mode(mode)
        self._enabled = True
        if on:  # a teach session opens and closes the gripper from the keyboard; enable() is not run
            self._setup_gripper()

    def park(self) -> None:
        """The end of a session: a controlled stop, the controller limits as they were,
        then position mode 0 / state 0. Safe to call when nothing was enabled."""
        if self.api is None or not self._enabled:
            return
        self.stop()
        try:
            self._restore_controller_limits()
        finally:
            self._check("set_mode(0)", self.api.set_mode(POSITION_MODE))
            self._check("set_state(0)", self.api.set_state(0))
            self._enabled = False

    def close(self) -> None:
        try:
            self.park()
        finally:
            for name in ("api", "aux", "stop_api"):
                api = getattr(self, name)
                setattr(self, name, None)
                if api is not None:
                    try:
                        api.disconnect()
                    except Exception:
                        pass


def _code(ret) -> int:
    """``set_fence_mode`` answers the raw reply list, not a code: its first item is the code."""
    return int(ret[0] if isinstance(ret, (list, tuple)) else ret)
