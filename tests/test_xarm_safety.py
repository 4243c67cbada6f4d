"""The xArm safety layer, rate limiter and servo streamer on their own, and the real
backend's SDK call sequence against a recording stand-in for the SDK object (no arm
is here). The stand-in's methods are checked against the real XArmAPI class."""

import inspect
import threading
import time

import numpy as np
import pytest

from clients import rotation
from clients.xarm.backend import ArmError, ArmState
from clients.xarm.cli import load_limits
from clients.xarm.safety import RateLimiter, SafetyError, SafetyLayer, SafetyLimits, Target
from clients.xarm.sdk import XArmSdkBackend
from clients.xarm.streamer import ServoStreamer

LIMITS = SafetyLimits(workspace_min=(0.15, -0.3, -0.1), workspace_max=(0.75, 0.3, 0.4), max_step_m=0.03,
                      max_rot_step_rad=0.1, max_speed=0.2, max_accel=1.0, max_ang_speed=1.0,
                      gripper_min=-1.0, gripper_max=0.5)
START = Target(np.array([0.45, 0.0, 0.1]), rotation.rpy_to_matrix([np.pi, 0.0, 0.0]), -1.0)


def action(pos, rot=START.rot, gripper=-1.0):
    return np.concatenate([pos, rotation.matrix_to_rot6d(rot), [gripper]])


def layer():
    s = SafetyLayer(LIMITS)
    s.reset(START)
    return s


# ----------------------------------------------------------------------------- layer
def test_out_of_box_target_is_clipped_into_the_workspace():
    s = layer()
    s.last = Target(np.array([0.74, 0.0, -0.09]), START.rot, -1.0)
    safe, reasons = s.filter(action([0.76, 0.0, -0.11]))  # 1.4 cm outside on two axes: within one step
    assert reasons == ["workspace"]
    np.testing.assert_allclose(safe.pos, [0.75, 0.0, -0.1])
    assert s.stats.clipped["workspace"] == 1


def test_a_too_large_step_is_shortened_to_max_step_along_the_same_direction():
    s = layer()
    safe, reasons = s.filter(action([0.55, 0.0, 0.1]))
    assert reasons == ["step"]
    np.testing.assert_allclose(safe.pos, [0.48, 0.0, 0.1])
    # the next tick starts from the safe target, not from the policy's wish
    safe, _ = s.filter(action([0.55, 0.0, 0.1]))
    np.testing.assert_allclose(safe.pos, [0.51, 0.0, 0.1])


def test_a_too_large_rotation_is_turned_part_way_and_the_gripper_is_clipped():
    s = layer()
    want = rotation.rpy_to_matrix([np.pi, 0.0, 0.5])
    safe, reasons = s.filter(action(START.pos, want, gripper=1.0))
    assert set(reasons) == {"rotation_step", "gripper"}
    assert rotation.rotation_angle(START.rot, safe.rot) == pytest.approx(0.1, abs=1e-9)
    assert rotation.rotation_angle(safe.rot, want) == pytest.approx(0.4, abs=1e-9)  # on the way to it
    assert safe.gripper == 0.5


def test_a_target_within_every_limit_passes_unchanged():
    s = layer()
    a = action([0.46, -0.01, 0.11], rotation.rpy_to_matrix([np.pi, 0.0, 0.05]), 0.2)
    safe, reasons = s.filter(a)
    assert reasons == []
    np.testing.assert_allclose(safe.action10(), a, atol=1e-12)


@pytest.mark.parametrize("bad", [np.full(10, np.nan), np.r_[0, 0, 1, np.zeros(6), 0], np.zeros(7)])
def test_non_finite_degenerate_or_misshapen_actions_are_refused(bad):
    with pytest.raises(SafetyError):
        layer().filter(bad)


@pytest.mark.parametrize("field,value,words", [
    ("max_speed", 0, "max_speed must be a positive number"),
    ("workspace_min", (0.7, 0, 0), "must be below workspace_max"),
    ("gripper_max", 2.0, "gripper_min/gripper_max"),
    ("max_sped", 1.0, "unknown safety setting(s) max_sped"),
])
def test_a_bad_limit_fails_at_start_naming_the_field(field, value, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace(")", r"\)")):
        SafetyLimits.from_dict({field: value})


def test_limits_from_file_and_set_override_the_backend_defaults(tmp_path):
    f = tmp_path / "limits.json"
    f.write_text('{"max_speed": 0.1, "chunk_deadline_s": 0.5}')
    lim = load_limits("real", str(f), ["max_speed=0.05", "workspace_max=[0.6, 0.3, 0.4]"])
    assert lim.max_speed == 0.05 and lim.chunk_deadline_s == 0.5 and lim.workspace_max == (0.6, 0.3, 0.4)
    assert lim.workspace_min == (0.20, -0.35, 0.03)  # the real arm's base-frame default box
    assert load_limits("sim", None, []) == SafetyLimits()


# ------------------------------------------------------------------------- rate limit
def test_a_too_fast_move_is_slowed_to_max_speed_and_max_accel_and_does_not_overshoot():
    dt = 0.01
    r = RateLimiter(LIMITS, dt)
    r.reset(START.pos, START.rot)
    goal = START.pos + [0.1, 0.0, 0.0]
    path = [r.step(goal, START.rot)[0] for _ in range(200)]
    end = START.pos[0] + 0.1
    steps = np.linalg.norm(np.diff(np.vstack([START.pos, *path]), axis=0), axis=1)
    assert steps.max() <= LIMITS.max_speed * dt + 1e-12
    accel = np.abs(np.diff(steps / dt)) / dt
    assert accel.max() <= LIMITS.max_accel * (1 + 1e-9)
    xs = np.array(path)[:, 0]
    assert xs.max() <= end + 1e-6 and xs[-1] == pytest.approx(end, abs=1e-4)  # Ruckig lands within a micron
    assert r.limited["speed"] > 0 and r.limited["accel"] > 0
    # 0.1 m at 0.2 m/s with 1 m/s^2 ramps takes about 0.7 s, not one servo tick
    assert 0.6 <= dt * int(np.argmax(np.isclose(xs, end, atol=1e-4))) <= 1.0


@pytest.mark.parametrize("turn", [1.0, 0.3, 2.5])
def test_rotation_speed_and_its_change_are_limited_per_servo_tick(turn):
    dt, lim = 0.01, SafetyLimits(max_ang_speed=0.8, max_ang_accel=4.0)
    r = RateLimiter(lim, dt)
    r.reset(START.pos, START.rot)
    goal = rotation.rpy_to_matrix([np.pi, 0.0, turn])
    rots = [START.rot] + [r.step(START.pos, goal)[1] for _ in range(500)]
    speed = np.array([rotation.rotation_angle(a, b) for a, b in zip(rots, rots[1:])]) / dt
    assert speed.max() <= lim.max_ang_speed * (1 + 1e-9)
    assert np.abs(np.diff(speed)).max() <= lim.max_ang_accel * dt * (1 + 1e-6)
    assert speed[0] == pytest.approx(lim.max_ang_accel * dt)  # from rest: accelerating, not at full speed
    assert rotation.rotation_angle(rots[-1], goal) < 1e-4  # arrived, and stayed
    # full speed reached only on a turn long enough for it (v^2 / a = 0.16 rad here)
    assert (speed.max() == pytest.approx(lim.max_ang_speed)) == (turn > 0.2)
    # the time it took: the turn at full speed, plus the ramps, minus nothing
    took = dt * int(np.argmax([rotation.rotation_angle(x, goal) < 1e-3 for x in rots]))
    assert took >= turn / lim.max_ang_speed


# ---------------------------------------------------------------------------- streamer
class RecordingArm:
    """A stand-in backend that records every call with its time."""

    name, frame, gripper_state = "recording", "world", "test"

    def __init__(self, servo_rate_hz=100.0):
        self.servo_rate_hz = servo_rate_hz
        self.calls: list[tuple] = []
        self.lock = threading.Lock()

    def _rec(self, *call):
        with self.lock:
            self.calls.append((time.monotonic(), *call))

    def state(self):
        return ArmState(START.pos.copy(), START.rot.copy(), 1.0, np.zeros(7), np.zeros(7))

    def servo(self, pos, rot):
        self._rec("servo", np.array(pos), np.array(rot))

    def gripper(self, command):
        self._rec("gripper", command)

    def stop(self):
        self._rec("stop")

    def of(self, kind):
        with self.lock:
            return [c for c in self.calls if c[1] == kind]


def test_streamer_interpolates_targets_at_the_servo_rate_within_the_limits():
    arm = RecordingArm(100.0)
    lim = SafetyLimits(max_speed=0.2, max_accel=2.0, chunk_deadline_s=5, target_deadline_s=5)
    st = ServoStreamer(arm, lim, control_rate_hz=10.0)
    st.start(START)
    try:
        for k in range(10):  # 10 ticks of 1 cm each toward +x: 0.1 m/s asked
            st.set_target(Target(START.pos + [0.01 * (k + 1), 0, 0], START.rot, -1.0))
            time.sleep(0.1)
    finally:
        st.stop("test over")
    servo = arm.of("servo")
    times = np.array([c[0] for c in servo])
    assert 40 <= len(servo) <= 105  # about 100 Hz for about 1 s (late ticks are skipped, never bunched)
    assert np.median(np.diff(times)) == pytest.approx(0.01, abs=0.004)
    pos = np.array([c[2] for c in servo])
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert steps.max() <= 0.2 * 0.01 + 1e-9
    # dense: each 1 cm control step is spread over many servo commands
    assert np.count_nonzero(steps > 1e-6) > 50
    assert arm.of("gripper") and arm.calls[-1][1] == "stop"


def test_watchdog_stops_the_arm_when_no_fresh_chunk_or_no_target_arrives():
    for which, lim in (("chunk", SafetyLimits(chunk_deadline_s=0.3, target_deadline_s=5)),
                       ("target", SafetyLimits(chunk_deadline_s=5, target_deadline_s=0.2))):
        arm = RecordingArm(100.0)
        st = ServoStreamer(arm, lim, control_rate_hz=10.0)
        st.start(START)
        t0 = time.monotonic()
        st.set_target(START)
        deadline = 0.3 if which == "chunk" else 0.2
        while which == "chunk" and time.monotonic() - t0 < 1.0 and st.stopped is None:
            st.set_target(START)  # the loop lives, but no chunk comes
            time.sleep(0.05)
        while st.stopped is None and time.monotonic() - t0 < 2.0:
            time.sleep(0.01)
        assert st.stopped and f"no {'fresh chunk' if which == 'chunk' else 'target'}" in st.stopped
        stop_t = arm.of("stop")[0][0]
        # + 0.4 s: a thread's wake-up is late on a loaded machine; a watchdog that did not fire
        # would run to the end of the loop (1 or 2 s)
        assert deadline <= stop_t - t0 <= deadline + 0.4
        assert not [c for c in arm.calls if c[1] == "servo" and c[0] > stop_t]
        st._thread.join(1.0)
        assert not st.running


def test_dry_run_sends_nothing_and_records_the_commands_it_would_send():
    arm = RecordingArm(100.0)
    lines = []
    st = ServoStreamer(arm, SafetyLimits(), control_rate_hz=10.0, dry_run=True, log=lines.append)
    st.start(START)
    st.set_target(Target(START.pos + [0.01, 0, 0], START.rot, 1.0))
    time.sleep(0.15)
    st.stop("done")
    assert arm.calls == []  # not even the stop: nothing reaches the arm
    kinds = [c[0] for c in st.stats.commands]
    assert kinds.count("servo") >= 10 and kinds.count("gripper") == 1
    assert any(line.startswith("dry run: servo") for line in lines) and "dry run: gripper +1.000" in lines
    # --quiet silences the per-command lines only: why the arm stopped still reaches the operator
    lines, warned = [], []
    st = ServoStreamer(arm, SafetyLimits(), control_rate_hz=10.0, dry_run=True, log=lines.append, warn=warned.append)
    st.start(START)
    st.stop("watchdog")
    assert warned == ["stopping the arm: watchdog"] and not any("stopping" in line for line in lines)


# ------------------------------------------------------------------- the SDK backend
class RecordingXArmAPI:
    """Records every SDK call with its arguments; answers like an idle, healthy arm
    (with one uncleared controller error C24 until clean_error)."""

    def __init__(self, ip):
        self.ip = ip
        self.calls: list[tuple] = []
        self.connected = False
        self.error_code, self.warn_code = 24, 0
        self.pose = [300.0, 0.0, 200.0, np.pi, 0.0, 0.0]
        self.servo_result = 0
        self.mode = 0

    def _rec(self, name, *args, **kwargs):
        self.calls.append((time.monotonic(), name, args, kwargs))

    def connect(self):
        self._rec("connect")
        self.connected = True

    def get_version(self):
        self._rec("get_version")
        return 0, "v2.3.0"

    def get_err_warn_code(self, show=False, lang="en"):
        self._rec("get_err_warn_code")
        return 0, [self.error_code, self.warn_code]

    def clean_error(self):
        self._rec("clean_error")
        self.error_code = 0
        return 0

    def clean_warn(self):
        self._rec("clean_warn")
        return 0

    def motion_enable(self, enable=True, servo_id=None):
        self._rec("motion_enable", enable=enable)
        return 0

    def set_mode(self, mode=0, detection_param=0):
        self._rec("set_mode", mode)
        self.mode = mode
        return 0

    def set_state(self, state=0):
        self._rec("set_state", state)
        return 0

    def get_state(self):
        self._rec("get_state")
        return 0, 2

    def set_gripper_mode(self, mode, **kwargs):
        self._rec("set_gripper_mode", mode)
        return 0

    def set_gripper_enable(self, enable, **kwargs):
        self._rec("set_gripper_enable", enable)
        return 0

    def set_gripper_speed(self, speed, **kwargs):
        self._rec("set_gripper_speed", speed)
        return 0

    def get_position(self, is_radian=None):
        return 0, list(self.pose)

    def get_joint_states(self, is_radian=None, num=3):
        return 0, [[0.0] * 7, [0.0] * 7, [0.0] * 7]

    def get_gripper_position(self, **kwargs):
        return 0, 850.0

    def set_servo_cartesian(self, mvpose, speed=None, mvacc=None, mvtime=0, is_radian=None, is_tool_coord=False,
                            **kwargs):
        self._rec("set_servo_cartesian", list(mvpose), is_radian=is_radian)
        if self.servo_result:
            self.error_code = 24
        return self.servo_result

    def set_gripper_position(self, pos, wait=False, speed=None, auto_enable=False, timeout=None, **kwargs):
        self._rec("set_gripper_position", pos, wait=wait, **kwargs)
        return 0

    def emergency_stop(self):
        self._rec("emergency_stop")

    def disconnect(self):
        self._rec("disconnect")

    def names(self):
        return [c[1] for c in self.calls]


def test_the_stand_in_matches_the_real_sdk_class():
    from xarm.wrapper import XArmAPI

    for name, fn in inspect.getmembers(RecordingXArmAPI, inspect.isfunction):
        if name.startswith("_") or name == "names":
            continue
        assert hasattr(XArmAPI, name), name
        real = inspect.signature(getattr(XArmAPI, name)).parameters
        for p in inspect.signature(fn).parameters:
            assert p in real or p in ("self", "kwargs"), f"{name}({p})"


def sdk_backend(clear_errors=True):
    apis = []

    def factory(ip):
        apis.append(RecordingXArmAPI(ip))
        return apis[-1]

    return XArmSdkBackend("192.168.1.185", servo_rate_hz=100, api_factory=factory, clear_errors=clear_errors), apis


def test_a_pending_controller_error_is_not_cleared_without_being_asked():
    backend, apis = sdk_backend(clear_errors=False)
    backend.connect()
    with pytest.raises(ArmError, match="C24: Speed Exceeds Limit.*--clear-errors"):
        backend.enable()
    assert "clean_error" not in apis[0].names() and "motion_enable" not in apis[0].names()


def test_real_backend_connects_clears_and_reports_errors_by_code_and_enters_servo_mode():
    backend, apis = sdk_backend()
    backend.connect()
    api = apis[0]
    assert api.names()[:2] == ["connect", "get_version"]
    assert backend.reported and "C24" in backend.reported[0] and "Speed Exceeds Limit" in backend.reported[0]
    backend.enable()
    names = api.names()
    i = names.index("clean_error")
    assert names[i:i + 5] == ["clean_error", "motion_enable", "set_mode", "set_state", "get_state"]
    assert [c[2] for c in api.calls if c[1] == "set_mode"] == [(1,)]
    assert [c[2] for c in api.calls if c[1] == "set_state"] == [(0,)]
    assert "cleared at enable" in backend.reported[-1]
    state = backend.state()
    np.testing.assert_allclose(state.pos, [0.3, 0.0, 0.2])  # mm -> m
    np.testing.assert_allclose(state.rot, rotation.rpy_to_matrix([np.pi, 0, 0]))
    assert state.gripper == 1.0  # 850 = fully open


def test_teach_mode_sets_the_gripper_up_before_the_keyboard_can_move_it():
    # the teach path never runs enable(), which is where the gripper used to be set up
    backend, apis = sdk_backend()
    backend.connect()
    backend.teach(True)
    names = apis[0].names()
    assert names.index("set_mode") < names.index("set_gripper_mode") < names.index("set_gripper_enable")
    assert [c[2] for c in apis[0].calls if c[1] == "set_mode"] == [(2,)]
    backend.gripper(1.0)
    assert names.index("set_gripper_enable") < apis[0].names().index("set_gripper_position")


def test_real_backend_streams_servo_targets_at_the_servo_rate_within_limits_and_stops_on_watchdog():
    backend, apis = sdk_backend()
    backend.connect()
    backend.enable()
    api = apis[0]
    lim = SafetyLimits(workspace_min=(0.1, -0.3, 0.05), workspace_max=(0.6, 0.3, 0.5), max_speed=0.1,
                       max_accel=1.0, chunk_deadline_s=0.5, target_deadline_s=5.0)
    st = ServoStreamer(backend, lim, control_rate_hz=10.0)
    start = Target(backend.state().pos, backend.state().rot, -1.0)
    st.start(start)
    t0 = time.monotonic()
    while st.stopped is None and time.monotonic() - t0 < 3.0:
        st.set_target(Target(start.pos + [0.05, 0, 0], start.rot, 1.0))  # 5 cm away: far too fast in one tick
        time.sleep(0.1)
    servo = [c for c in api.calls if c[1] == "set_servo_cartesian"]
    assert st.stopped and "no fresh chunk" in st.stopped  # only the first target counted as a chunk
    times = np.array([c[0] for c in servo])
    assert np.median(np.diff(times)) == pytest.approx(0.01, abs=0.004)
    mm = np.array([c[2][0][:3] for c in servo])
    assert np.all(np.linalg.norm(np.diff(mm, axis=0), axis=1) <= 0.1 * 0.01 * 1000 + 1e-6)
    assert all(c[3]["is_radian"] is True for c in servo)
    # the stop (set_state 4) comes about chunk_deadline_s in, and no servo target after it
    stops = [c for c in api.calls if c[1] == "set_state" and c[2] == (4,)]
    assert len(stops) == 1 and times[-1] <= stops[0][0]
    assert 0.5 <= stops[0][0] - t0 <= 0.5 + 0.4  # late wake-ups allowed; no watchdog would run to 3 s
    grips = [c for c in api.calls if c[1] == "set_gripper_position"]
    # closed, and sent without waiting for motion to end (from the gripper thread)
    assert len(grips) == 1 and grips[0][2] == (0.0,) and grips[0][3] == {"wait": False, "wait_motion": False}


def test_a_servo_fault_stops_the_arm_and_reports_the_controller_code():
    backend, apis = sdk_backend()
    backend.connect()
    backend.enable()
    apis[0].servo_result = 1  # the controller faults (C24) at the first servo target
    st = ServoStreamer(backend, SafetyLimits(workspace_min=(0.1, -0.3, 0.05), workspace_max=(0.6, 0.3, 0.5)),
                       control_rate_hz=10.0)
    st.start(Target(backend.state().pos, backend.state().rot, -1.0))
    st.set_target(Target(backend.state().pos, backend.state().rot, -1.0))
    t0 = time.monotonic()
    while st.stopped is None and time.monotonic() - t0 < 2.0:
        time.sleep(0.01)
    assert "set_servo_cartesian failed with SDK code 1" in st.stopped and "C24: Speed Exceeds Limit" in st.stopped
    names = apis[0].names()
    assert names.count("set_servo_cartesian") == 1 and names[-1] == "set_state"


def test_unreachable_arm_is_a_clear_error():
    def refuse(ip):
        class Api(RecordingXArmAPI):
            def connect(self):
                raise ConnectionRefusedError(111, "Connection refused")
        return Api(ip)

    with pytest.raises(ArmError, match="cannot connect to the xArm at 10.0.0.9.*subnet"):
        XArmSdkBackend("10.0.0.9", api_factory=refuse).connect()
    with pytest.raises(ValueError, match="servo_rate_hz"):
        XArmSdkBackend("10.0.0.9", servo_rate_hz=10)


def test_commands_never_leave_the_box_when_the_target_slides_along_a_wall():
    """Toward the x wall at full speed, then along it: the command brakes before the
    wall instead of carrying on through it (and likewise on the floor)."""
    for axis, side in ((0, 1), (2, -1)):
        lim = SafetyLimits()
        lo, hi = np.array(lim.workspace_min), np.array(lim.workspace_max)
        start = (lo + hi) / 2
        start[axis] = (hi if side > 0 else lo)[axis] - side * 0.05
        layer, lim_rate = SafetyLayer(lim), RateLimiter(lim, 0.01)
        layer.reset(Target(start, START.rot, -1.0))
        lim_rate.reset(start, START.rot)
        other = 1 if axis != 1 else 0
        path = []
        for k in range(40):
            want = start.copy()
            want[axis] += side * 0.03 * (k + 1)  # into the wall
            if k >= 6:
                want[other] += 0.03 * (k - 5)  # then along it
            t, _ = layer.filter(action(want))
            for _ in range(10):
                path.append(lim_rate.step(t.pos, t.rot)[0])
        path = np.array(path)
        assert np.all(path >= lo - 1e-12) and np.all(path <= hi + 1e-12)
        assert abs(path[-1, axis] - (hi if side > 0 else lo)[axis]) < 1e-3  # it did reach the wall
        steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
        assert steps.max() <= lim.max_speed * 0.01 + 1e-12


def test_the_layer_refuses_to_start_outside_the_box():
    s = SafetyLayer(LIMITS)
    with pytest.raises(SafetyError, match=r"outside the workspace box \(z = -0.300 m not in \[-0.100, 0.400\]\)"):
        s.reset(Target(np.array([0.45, 0.0, -0.3]), START.rot, -1.0))


def test_a_late_servo_tick_never_sends_a_longer_step():
    r = RateLimiter(SafetyLimits(max_speed=0.2, max_accel=100.0), 0.01)
    r.reset(START.pos, START.rot)
    p1, _ = r.step(START.pos + [1.0, 0, 0], START.rot, 0.01)
    p2, _ = r.step(START.pos + [1.0, 0, 0], START.rot, 0.05)  # 50 ms late: still one period's worth
    assert np.linalg.norm(p2 - p1) <= 0.2 * 0.01 + 1e-12
