"""The real xArm7 through xarm-python-sdk, in servo mode (mode 1).

Why servo mode 1 and not online trajectory mode 7: mode 1 exists on every xArm
firmware that ships the SDK's ``set_servo_cartesian``, takes one target per call
and executes only the latest, so there is never a queue whose latency can grow
(mode 0 queues every command). It ignores speed and acceleration arguments and
moves to each target as fast as it can, which is the known hazard with sparse
targets; the streamer (``clients.xarm.streamer``) answers it by sending targets
at the servo rate (100 Hz by default), interpolated from the 10 Hz chunk rows and
bounded in speed and acceleration by the safety layer's limits. Mode 7 would plan
the motion in the controller instead, but its behaviour and availability depend
on the firmware version, and our limits would then be advisory. Keeping the
limits in our own loop makes the simulated twin and the real arm share one code
path (the same streamer, the same limits, the same watchdog).

Units: the SDK speaks millimetres and roll/pitch/yaw (radians with
``is_radian=True``, fixed axes, ``R = Rz(yaw) Ry(pitch) Rx(roll)``); this module
converts to and from metres and rotation matrices at its boundary. Gripper: the
xArm Gripper's position runs from ``gripper_closed`` (0) to ``gripper_open`` (850);
the state reported to the policy is the opening as a fraction, 0 closed .. 1 open.

Every SDK call's return code is checked; a failure raises :class:`ArmError` with
the call, the code's meaning and, where the controller reports one, its error or
warning code with the SDK's own title for it.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable

import numpy as np

from .. import rotation
from .backend import ArmBackend, ArmError, ArmState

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
SERVO_MODE, TEACH_MODE = 1, 2


def controller_text(kind: str, code: int) -> str:
    """The SDK's own English title for a controller error or warning code."""
    try:
        from xarm.core.config import x_code

        cls = x_code.ControllerError if kind == "error" else x_code.ControllerWarn
        return str(cls(code).title["en"])
    except Exception:
        return "see the xArm controller error code table"


def default_api_factory(ip: str) -> Any:
    try:
        from xarm.wrapper import XArmAPI
    except ImportError as exc:
        raise ArmError("the real arm needs xarm-python-sdk: pip install 'focuspool-client[xarm]'") from exc
    return XArmAPI(ip, is_radian=True, do_not_open=True)


class XArmSdkBackend(ArmBackend):
    name = "xarm7-sdk"
    robot = "XArm7"
    frame = "base"
    gripper_state = "opening fraction of the xArm Gripper, 0 closed .. 1 open"

    #: the gripper's position is read over the tool's serial bus: at most this often
    GRIPPER_READ_S = 0.2

    def __init__(self, ip: str, *, servo_rate_hz: float = 100.0, gripper_open: float = 850.0,
                 gripper_closed: float = 0.0, gripper_speed: float = 3000.0, use_gripper: bool = True,
                 clear_errors: bool = False, api_factory: Callable[[str], Any] | None = None,
                 ready_timeout_s: float = 3.0):
        if not 50.0 <= servo_rate_hz <= 250.0:
            raise ValueError(f"servo_rate_hz must be within 50..250 Hz (the SDK expects about 100 Hz or more), "
                             f"got {servo_rate_hz}")
        self.ip = ip
        self.servo_rate_hz = float(servo_rate_hz)
        self.gripper_open, self.gripper_closed = float(gripper_open), float(gripper_closed)
        self.gripper_speed = float(gripper_speed)
        self.use_gripper = use_gripper
        self.clear_errors = clear_errors
        self.api_factory = api_factory
        self.ready_timeout_s = ready_timeout_s
        self.api: Any = None
        self.version: str | None = None
        self._stop_lock = threading.Lock()
        self._gripper_pos = gripper_open
        self._gripper_read_at = -1e9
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
            code, (err, warn) = self.api.get_err_warn_code()
        except Exception as exc:
            return f"reading the error/warning codes failed too ({exc})"
        if code != 0:
            return f"reading the error/warning codes failed (SDK code {code})"
        parts = []
        if err:
            parts.append(f"controller error C{err}: {controller_text('error', err)}")
        if warn:
            parts.append(f"controller warning W{warn}: {controller_text('warn', warn)}")
        return "; ".join(parts) or "no controller error or warning is set"

    # -- ArmBackend --------------------------------------------------------------------------
    def connect(self) -> None:
        try:
            self.api = (self.api_factory or default_api_factory)(self.ip)
            self.api.connect()
        except ArmError:
            raise
        except Exception as exc:
            raise ArmError(f"cannot connect to the xArm at {self.ip}: {type(exc).__name__}: {exc}. Check that the "
                           "control box is on, that this computer is on its subnet (the arm's default address is "
                           "192.168.1.xxx) and that no other program holds the connection.") from exc
        if not getattr(self.api, "connected", False):
            raise ArmError(f"cannot connect to the xArm at {self.ip}: the SDK reports no connection. Check the "
                           "network cable, the address and that the control box is on.")
        code, version = self.api.get_version()
        self._check("get_version", code)
        self.version = str(version)
        code, (err, warn) = self.api.get_err_warn_code()
        self._check("get_err_warn_code", code)
        if err or warn:
            self.reported.append(self._err_warn_text())
        self.state()  # fails here, not at the first servo tick, if the arm cannot be read

    def enable(self) -> None:
        """Enable motion and enter servo mode. A controller warning is reported and
        cleared; a controller error (a collision, a joint limit, an emergency stop) is
        cleared only with ``clear_errors`` (``--clear-errors``), after a person has
        seen it: otherwise this refuses, naming the code."""
        code, (err, warn) = self.api.get_err_warn_code()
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
        self._check("motion_enable", self.api.motion_enable(enable=True))
        self._check("set_mode(1)", self.api.set_mode(SERVO_MODE))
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
        self._wait_mode(SERVO_MODE)
        self._setup_gripper()

    def _setup_gripper(self) -> None:
        """Position mode, enabled, at its speed: after a power cycle the gripper takes no
        position command before this, and the commands are sent without auto-enable."""
        if self.use_gripper:
            self._check("set_gripper_mode(0)", self.api.set_gripper_mode(0))
            self._check("set_gripper_enable", self.api.set_gripper_enable(True))
            self._check("set_gripper_speed", self.api.set_gripper_speed(self.gripper_speed))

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
        code, pose = self.api.get_position(is_radian=True)
        self._check("get_position", code)
        code, joints = self.api.get_joint_states(is_radian=True)
        self._check("get_joint_states", code)
        pos = np.asarray(pose[:3], dtype=np.float64) / 1000.0
        rot = rotation.rpy_to_matrix(np.asarray(pose[3:6], dtype=np.float64))
        grip = self._gripper_pos
        now = time.monotonic()
        if self.use_gripper and now - self._gripper_read_at >= self.GRIPPER_READ_S:
            ret = self.api.get_gripper_position()
            if not isinstance(ret, tuple):  # the SDK answers a bare code when the gripper has a fault
                self._check("get_gripper_position", int(ret) or 11)
            code, g = ret
            self._check("get_gripper_position", code)
            if g is None:
                raise ArmError("get_gripper_position returned no position (the gripper's error code could not "
                               "be read); check the gripper's cable and its baud rate")
            grip = self._gripper_pos = float(g)
            self._gripper_read_at = now
        span = self.gripper_open - self.gripper_closed
        opening = float(np.clip((grip - self.gripper_closed) / span, 0.0, 1.0))
        return ArmState(pos=pos, rot=rot, gripper=opening, joint_pos=np.asarray(joints[0], dtype=np.float64),
                        joint_vel=np.asarray(joints[1], dtype=np.float64), timestamp=time.time(),
                        error_code=int(getattr(self.api, "error_code", 0) or 0),
                        warn_code=int(getattr(self.api, "warn_code", 0) or 0))

    def servo(self, pos: np.ndarray, rot: np.ndarray) -> None:
        mm = (np.asarray(pos, dtype=np.float64) * 1000.0).tolist()
        rpy = rotation.matrix_to_rpy(np.asarray(rot, dtype=np.float64)).tolist()
        self._check("set_servo_cartesian", self.api.set_servo_cartesian(mm + rpy, is_radian=True))

    def gripper(self, command: float) -> None:
        if not self.use_gripper:
            return
        closed = (float(np.clip(command, -1.0, 1.0)) + 1.0) / 2.0  # 0 open .. 1 closed
        target = self.gripper_open + closed * (self.gripper_closed - self.gripper_open)
        # wait_motion=False: the SDK would otherwise first wait for the arm to stand still
        self._check("set_gripper_position", self.api.set_gripper_position(target, wait=False, wait_motion=False))

    def stop(self) -> None:
        # Never raises: it runs on the way out of every failure. If the stop state
        # cannot be set, the SDK's emergency_stop retries it (for up to 3 s); neither
        # replaces the control box's emergency stop button.
        with self._stop_lock:
            if self.api is None:
                return
            try:
                if self.api.set_state(4) == 0:
                    return
            except Exception:
                pass
            try:
                self.api.emergency_stop()
            except Exception:
                pass

    def teach(self, on: bool) -> None:
        """Manual (hand-guiding) mode 2 on, or back to servo mode 1."""
        self._check("motion_enable", self.api.motion_enable(enable=True))
        mode = TEACH_MODE if on else SERVO_MODE
        self._check(f"set_mode({mode})", self.api.set_mode(mode))
        self._check("set_state(0)", self.api.set_state(0))
        self._wait_mode(mode)
        if on:  # a teach session opens and closes the gripper from the keyboard; enable() is not run
            self._setup_gripper()

    def close(self) -> None:
        if self.api is not None:
            try:
                self.api.disconnect()
            finally:
                self.api = None
