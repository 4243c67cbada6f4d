"""The xArm safety layer, rate limiter and servo streamer on their own (the real
backend against a stand-in for the SDK is in test_xarm_sdk.py)."""

import threading
import time

import numpy as np
import pytest

from clients import rotation
from clients.xarm.backend import ArmState
from clients.xarm.cli import load_limits
from clients.xarm.safety import RateLimiter, SafetyError, SafetyLayer, SafetyLimits, Target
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
    assert lim.workspace_min == (0.20, -0.30, 0.03)  # the real arm's base-frame default box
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
    accel = np.diff(steps / dt) / dt
    assert np.abs(accel).max() <= LIMITS.max_accel * (1 + 1e-6)
    # Ruckig's jerk limit: the acceleration ramps, it does not jump (a rate limiter without
    # it would go from 0 to max_accel in one servo tick, a jerk of 100 m/s^3 here)
    assert np.abs(np.diff(accel)).max() / dt <= LIMITS.max_jerk * 1.05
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


@pytest.mark.slow  # over a second: out of the fast subset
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
    t0 = time.monotonic()  # about 0.1 s at 100 Hz; longer on a loaded machine, never forever
    while sum(c[0] == "servo" for c in list(st.stats.commands)) < 10 and time.monotonic() - t0 < 5.0:
        st.chunk_arrived()
        st.set_target(Target(START.pos + [0.01, 0, 0], START.rot, 1.0))
        time.sleep(0.02)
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
@pytest.mark.parametrize("accel", [1.0, 2.5])
def test_commands_never_leave_the_box_when_the_target_slides_along_a_wall(accel):
    """Toward the x wall at full speed, then along it: the command brakes before the
    wall instead of carrying on through it (and likewise on the floor), within the
    acceleration limit: not by hitting the box's last-line clip."""
    for axis, side in ((0, 1), (2, -1)):
        lim = SafetyLimits(max_accel=accel)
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
        toward = np.diff(path[:, axis]) * side / 0.01  # the speed toward the wall, per servo tick
        assert toward.max() > 0.5 * lim.max_speed  # it did come at speed (5 cm out: no room for full speed)
        assert np.abs(np.diff(toward)).max() / 0.01 <= accel * 1.05  # and braked, not stopped dead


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


# --------------------------------------------------------------------------- waypoints
@pytest.mark.parametrize("point, words", [
    ({"offset": [0, 0, 0], "rpy": [180, 0, 0]}, "is radians within \\+-pi; for degrees as Studio shows them"),
    ({"pos": [300, 0, 200]}, "is metres in the arm's base frame"),
    ({"offset": [0, 0, 0], "rpy": [3.1, 0, 0], "rpy_deg": [180, 0, 0]}, "has both rpy and rpy_deg"),
    ({"offset": [0, 0, 0], "gripper": 2}, "gripper must be within -1..1"),
])
def test_waypoints_in_the_wrong_units_are_refused_naming_the_point(point, words):
    from clients.xarm.record import load_waypoints

    with pytest.raises(ValueError, match=words):
        load_waypoints({"waypoints": [{"offset": [0, 0, 0]}, point]}, START)


def test_waypoint_degrees_are_turned_into_the_same_rotation_as_radians():
    from clients.xarm.record import load_waypoints

    (deg, rad), _ = load_waypoints({"waypoints": [{"offset": [0, 0, 0], "rpy_deg": [180, 0, 90]},
                                                  {"offset": [0, 0, 0], "rpy": [np.pi, 0, np.pi / 2]}]}, START)
    np.testing.assert_allclose(deg.rot, rad.rot, atol=1e-12)


# ----------------------------------------------------------------------- orientation
def test_a_target_tilted_out_of_the_cone_is_turned_back_onto_it_keeping_its_yaw():
    s = layer()
    lim = s.limits
    yaw = rotation.rpy_to_matrix([np.pi, 0.0, 0.05])
    tilted = rotation.axis_angle_to_matrix([lim.max_tilt_rad + 0.1, 0.0, 0.0]) @ yaw  # 0.1 rad past the cone
    s.last = Target(START.pos, tilted, -1.0)  # (the step limit is not what is tested here)
    safe, reasons = s.filter(action(START.pos, tilted))
    assert reasons == ["orientation"] and s.tilt(safe.rot) == pytest.approx(lim.max_tilt_rad, abs=1e-9)
    assert rotation.rotation_angle(safe.rot, tilted) == pytest.approx(0.1, abs=1e-9)  # the smallest turn back
    # inside the cone nothing changes
    inside = rotation.axis_angle_to_matrix([lim.max_tilt_rad - 0.05, 0.0, 0.0]) @ yaw
    s.last = Target(START.pos, inside, -1.0)
    assert s.filter(action(START.pos, inside))[1] == []


def test_the_arm_must_start_inside_the_orientation_cone():
    s = SafetyLayer(LIMITS)
    up = rotation.rpy_to_matrix([0.0, 0.0, 0.0])  # the tool axis pointing up, away from the table
    with pytest.raises(SafetyError, match="tool axis 180.0 deg from cone_axis"):
        s.reset(Target(START.pos, up, -1.0))


@pytest.mark.parametrize("field, value, words", [
    ("cone_axis", (0, 0, 0), "cone_axis must be a direction"),
    ("tool_axis", (0, 1), "tool_axis must be three finite numbers"),
    ("max_tilt_rad", 4.0, "max_tilt_rad must be at most pi"),
    ("max_jerk", 0, "max_jerk must be a positive number"),
    ("joint_margin_rad", -0.1, "joint_margin_rad must be a positive number"),
])
def test_a_bad_motion_limit_fails_at_start_naming_the_field(field, value, words):
    with pytest.raises(ValueError, match=words):
        SafetyLimits(**{field: value})


# ------------------------------------------------------------------------------ model fit
def _spec(**kw):
    from clients.policy import PolicySpec

    return PolicySpec("m", (), {}, {}, (), 16, 8, **kw)


def test_the_control_rate_is_the_models_own_and_another_one_is_refused():
    from clients.xarm.guards import GuardError, control_rate

    assert control_rate(_spec(rate_hz=20.0), None) == 20.0
    assert control_rate(_spec(rate_hz=20.0), 20.0) == 20.0
    assert control_rate(_spec(), None) == 10.0 and control_rate(_spec(), 15.0) == 15.0  # an older bundle: as asked
    with pytest.raises(GuardError, match="--rate 10 Hz differs from the model's control rate"):
        control_rate(_spec(rate_hz=20.0), 10.0)


def test_arm_settings_fail_at_start_naming_the_field(tmp_path):
    from clients.xarm.arm_settings import ArmSettings

    for data, words in (({"gripper": "vacuum"}, "gripper must be one of"),
                        ({"tcp_offset": [0, 0, 172]}, "unknown arm setting\\(s\\) tcp_offset"),
                        ({"start_pose": [0.3, 0, 0.2, 180, 0]}, "start_pose must be 6 finite numbers"),
                        ({"start_pose": [0.3, 0, 0.2, 3.14, 0, 720]}, "degrees within \\+-360"),
                        ({"start_speed": 0.5}, "start_speed must be at most 0.25"),
                        ({"collision_sensitivity": 7}, "collision_sensitivity must be an integer 0..5")):
        with pytest.raises(ValueError, match=words):
            ArmSettings.from_dict(data)
    f = tmp_path / "arm.json"
    f.write_text('{"gripper": "g2", "tcp_offset_mm": [0, 0, 180], "payload_kg": 0.9}')
    s = ArmSettings.load(str(f), servo_rate_hz=150.0)
    assert s.expected_tool() == ((0.0, 0.0, 180.0), 0.9) and s.servo_rate_hz == 150.0


def test_the_servo_stream_refuses_to_start_outside_the_box():
    r = RateLimiter(LIMITS, 0.01)
    with pytest.raises(SafetyError, match="would start outside the workspace box"):
        r.reset(np.array([0.45, 0.0, 0.45]), START.rot)


def test_the_documented_defaults_are_the_ones_in_force():
    """docs/xarm.md's parameter table against SafetyLimits(): a default changed in one
    place and not the other (say max_speed doubled) fails here."""
    import re
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "xarm.md").read_text()
    table = doc[doc.index("| parameter | default | what it bounds |"):]
    lim = SafetyLimits()
    checked = 0
    for line in table.splitlines()[2:]:
        if not line.startswith("| `"):
            break
        names = re.findall(r"`(\w+)`", line.split("|")[1])
        values = line.split("|")[2]
        if names[0].startswith("workspace"):
            want = [float(x) for x in re.search(r"sim `\[([^\]]+)\]`", values).group(1).split(",")]
            assert list(getattr(lim, names[0])) == want, names[0]
            checked += 1
            continue
        if "`[" in values:  # vector defaults, one per name
            vecs = [[float(x) for x in v.split(",")] for v in re.findall(r"`\[([^\]]+)\]`", values)]
            for name, vec in zip(names, vecs):
                assert list(getattr(lim, name)) == vec, name
                checked += 1
            continue
        nums = [float(x) for x in re.findall(r"(-?\d+(?:\.\d+)?)", values.split("(")[0])]
        for name, num in zip(names, nums):
            assert getattr(lim, name) == pytest.approx(num), name
            checked += 1
    from dataclasses import fields

    assert checked == len(fields(SafetyLimits))  # every limit is in the table


@pytest.mark.parametrize("accel", [1.0, 2.5])
def test_a_target_that_turns_along_the_wall_does_not_carry_the_command_into_it(accel):
    """Coming at the upper x face, the target turns to run along it: the per-axis limits
    that keep the path straight leave little braking toward the face, so the box brake
    must slow the command there within max_accel, not the last-line clip stop it dead."""
    lim = SafetyLimits(max_accel=accel)
    lo, hi = np.array(lim.workspace_min), np.array(lim.workspace_max)
    start = (lo + hi) / 2
    start[0] = hi[0] - 0.06
    r = RateLimiter(lim, 0.01)
    r.reset(start, START.rot)
    wall = start.copy()
    wall[0] = hi[0]
    path = [r.step(wall, START.rot)[0] for _ in range(18)]
    side = wall + [0.0, 0.25, 0.0]
    path = np.array(path + [r.step(side, START.rot)[0] for _ in range(150)])
    toward = np.diff(path[:, 0]) / 0.01
    assert toward.max() > 0.2 and path[:, 0].max() <= hi[0]
    assert np.abs(np.diff(toward)).max() / 0.01 <= accel * 1.05
    assert r.limited["workspace_brake"] > 0


# --------------------------------------------------------------------------- monitor
def test_the_tracking_watchdog_fires_only_after_the_error_has_lasted():
    from clients.xarm.safety import MotionMonitor

    lim = SafetyLimits(max_tracking_error_m=0.02, tracking_error_s=0.5)
    m = MotionMonitor(lim, None)
    cmd, q = np.zeros(3), np.zeros(7)
    m.check(np.array([0.019, 0, 0]), cmd, q, 0.0)  # within: nothing
    m.check(np.array([0.03, 0, 0]), cmd, q, 1.0)  # over, from t = 1.0
    m.check(np.array([0.03, 0, 0]), cmd, q, 1.49)  # over for 0.49 s: still running
    m.check(np.array([0.0, 0, 0]), cmd, q, 1.6)  # back within: the clock starts afresh
    m.check(np.array([0.0, 0.03, 0]), cmd, q, 2.0)
    m.check(np.array([0.0, 0.03, 0]), cmd, q, 2.4)
    with pytest.raises(SafetyError, match=r"tracking error: the tool is 30 mm from the command.*for 0.50 s"):
        m.check(np.array([0.0, 0.03, 0]), cmd, q, 2.5)
    assert m.summary()["max_tracking_error_m"] == pytest.approx(0.03)
    m.check(np.array([5.0, 0, 0]), None, q, 9.0)  # nothing commanded yet (or a dry run): not compared


def test_the_joint_margin_check_names_the_joint_and_keeps_the_smallest_margin():
    from clients.xarm.safety import MotionMonitor

    lo, hi = np.full(7, -1.0), np.full(7, 1.0)
    m = MotionMonitor(SafetyLimits(joint_margin_rad=0.1), (lo, hi))
    m.check(np.zeros(3), None, np.array([0, 0.5, 0, 0, 0, 0, 0.85]), 0.0)
    assert m.summary()["min_joint_margin_rad"] == pytest.approx(0.15)
    m.check(np.zeros(3), None, np.array([0, 0, 0, 0, 0, -0.899, 0]), 0.1)  # 0.101 from the lower limit: fine
    with pytest.raises(SafetyError, match=r"joint 3 at -0.950 rad is 0.050 rad from its limit \[-1.000, 1.000\]"):
        m.check(np.zeros(3), None, np.array([0, 0, -0.95, 0, 0, 0, 0]), 0.2)
    assert MotionMonitor(SafetyLimits(), None).summary() == {"max_tracking_error_m": 0.0,
                                                             "min_joint_margin_rad": None}


def test_limits_are_immutable_once_checked():
    import dataclasses

    with pytest.raises(dataclasses.FrozenInstanceError):
        SafetyLimits().max_speed = 2.0


# ------------------------------------------------- edges the mutation run found unpinned
@pytest.mark.parametrize("kw,words", [
    ({"workspace_min": (0.1, 0.2)}, "three finite numbers"),  # two numbers, both finite
    ({"workspace_min": (0.2, -0.3, -0.1), "workspace_max": (0.2, 0.3, 0.4)}, "below"),  # lo == hi
    ({"gripper_min": 0.5, "gripper_max": 0.5}, "min < max"),
    ({"gripper_max": 1.5}, "<= 1"),
])
def test_limit_edges_are_refused(kw, words):
    with pytest.raises(ValueError, match=words):
        SafetyLimits(**kw)


def test_limit_edges_that_are_allowed():
    assert SafetyLimits(max_tilt_rad=np.pi).max_tilt_rad == np.pi  # pi: no orientation limit
    assert SafetyLimits(tool_axis=(1e-6, 0.0, 0.0)).tool_axis == (1e-6, 0.0, 0.0)  # short, but a direction


@pytest.mark.parametrize("bad,words", [(np.zeros(9), "10-d"), (np.r_[np.zeros(9), np.nan], "non-finite")])
def test_a_misshapen_or_non_finite_action_is_named_as_such(bad, words):
    with pytest.raises(SafetyError, match=words):
        Target.from_action10(bad)


def test_a_step_of_exactly_max_step_passes_unclipped_and_every_tick_is_counted():
    lim = SafetyLimits(workspace_min=(0.0, -0.5, -0.5), workspace_max=(1.0, 0.5, 0.5), max_step_m=0.0625)
    s = SafetyLayer(lim)
    s.reset(Target(np.array([0.5, 0.0, 0.0]), START.rot, -1.0))
    safe, why = s.filter(action([0.5625, 0.0, 0.0]))  # exactly 2^-4: representable, no rounding
    assert why == [] and safe.pos[0] == 0.5625
    s.filter(action([0.6, 0.0, 0.0]))
    assert s.stats.ticks == 2 and SafetyLayer(lim).stats.summary() == {"ticks": 0, "clipped": {}}


def test_a_target_pointing_straight_away_from_the_cone_is_turned_back_onto_it():
    import dataclasses

    s = SafetyLayer(dataclasses.replace(LIMITS, max_rot_step_rad=4.0))  # the whole turn in one step
    s.reset(START)
    up = rotation.rpy_to_matrix([0.0, 0.0, 0.3])  # tool axis +z: exactly opposite the cone (down)
    safe, why = s.filter(action(START.pos, up))
    assert why == ["orientation"]
    assert s.tilt(safe.rot) == pytest.approx(LIMITS.max_tilt_rad, abs=1e-6)
    assert np.allclose(safe.rot.T @ safe.rot, np.eye(3), atol=1e-9) and np.linalg.det(safe.rot) == pytest.approx(1.0)


def test_the_arm_may_start_on_the_boxs_faces_and_on_the_cones_edge():
    s = SafetyLayer(LIMITS)
    s.reset(Target(np.array(LIMITS.workspace_min), START.rot, -1.0))  # on the faces: inside
    s.reset(Target(np.array(LIMITS.workspace_max), START.rot, -1.0))
    edge = rotation.axis_angle_to_matrix([LIMITS.max_tilt_rad, 0.0, 0.0]) @ START.rot
    assert s.tilt(edge) == pytest.approx(LIMITS.max_tilt_rad)
    s.reset(Target(START.pos, edge, -1.0))  # on the cone's edge: inside
    r = RateLimiter(LIMITS, 0.01)
    r.reset(np.array(LIMITS.workspace_min), START.rot)
    r.reset(np.array(LIMITS.workspace_max), START.rot)


@pytest.mark.parametrize("scale,cap", [(0.25, 0.25), (5.0, 1.0), (0.0, 1e-3)])
def test_the_speed_scale_is_clamped_to_its_range(scale, cap):
    dt = 0.01
    r = RateLimiter(LIMITS, dt)
    r.reset(START.pos, START.rot)
    r.speed_scale = scale
    path = [r.step(START.pos + [0.25, 0.0, 0.0], START.rot)[0] for _ in range(300)]
    speed = np.linalg.norm(np.diff(np.vstack([START.pos, *path]), axis=0), axis=1) / dt
    assert speed.max() <= LIMITS.max_speed * cap * (1 + 1e-6)
    assert speed.max() == pytest.approx(LIMITS.max_speed * cap, rel=1e-3)  # and reaches it
    assert RateLimiter(LIMITS, dt).speed_scale == 1.0  # a fresh stream runs at the full limit


def test_a_target_at_the_current_position_brakes_within_the_limits():
    """Moving at full speed, the target jumps to where the command is now: Ruckig has
    no direction to the target, and the arm must still brake within max_accel."""
    dt = 0.01
    r = RateLimiter(LIMITS, dt)
    r.reset(START.pos, START.rot)
    for _ in range(60):
        r.step(START.pos + [0.0, 0.25, 0.0], START.rot)
    assert np.linalg.norm(r.vel) == pytest.approx(LIMITS.max_speed, rel=1e-3)
    here, speeds = r.pos.copy(), [float(np.linalg.norm(r.vel))]
    for _ in range(100):
        r.step(here, START.rot)
        speeds.append(float(np.linalg.norm(r.vel)))
    assert np.abs(np.diff(speeds)).max() <= LIMITS.max_accel * dt * (1 + 1e-6)
    assert speeds[-1] < 1e-6  # stopped
    assert r.limited["speed"] > 0  # the cruise above ran at the limit and was counted


def test_the_rotation_counters_say_which_limit_acted():
    dt = 0.01
    r = RateLimiter(LIMITS, dt)
    r.reset(START.pos, START.rot)
    r.step(START.pos, rotation.rpy_to_matrix([np.pi, 0.0, 0.0003]))  # a tiny turn: within both limits
    assert r.limited["angular_speed"] == 0 and r.limited["angular_accel"] == 0
    for _ in range(100):
        r.step(START.pos, rotation.rpy_to_matrix([np.pi, 0.0, 2.0]))
    assert r.limited["angular_accel"] > 0 and r.limited["angular_speed"] > 0


def test_the_monitor_keeps_the_extremes_it_saw_rounded_to_a_tenth_of_a_millimetre():
    from clients.xarm.safety import MotionMonitor

    m = MotionMonitor(LIMITS, joint_limits=(np.full(7, -2.0), np.full(7, 2.0)))
    m.check(np.array([0.4, 0.0, 0.1]), np.array([0.4, 0.0, 0.10004]), np.zeros(7), 0.0)
    m.check(np.array([0.4, 0.0, 0.1]), np.array([0.4, 0.0, 0.1]), np.full(7, 1.50004), 0.1)
    assert m.summary() == {"max_tracking_error_m": 0.0, "min_joint_margin_rad": 0.5}
    m.check(np.array([0.4, 0.0, 0.1]), np.array([0.4, 0.0, 0.1 + LIMITS.max_tracking_error_m]), np.zeros(7), 0.2)
    m.check(np.array([0.4, 0.0, 0.1]), np.array([0.4, 0.0, 0.1]), np.zeros(7), 5.0)  # at the limit: not over
    edge = np.zeros(7)
    edge[3] = 2.0 - LIMITS.joint_margin_rad  # exactly the margin: allowed
    m.check(np.array([0.4, 0.0, 0.1]), None, edge, 5.1)


def test_a_velocity_a_rounding_error_above_its_axis_limit_still_plans():
    """Recorded from a twin run that stopped: cruising at max_speed, the direction turned
    slightly, and the z velocity sat 3e-15 m/s above this tick's per-axis limit. Ruckig
    then refused to plan ("error in step 2") and the exception stopped the arm."""
    limits = SafetyLimits()  # the defaults the twin ran with
    r = RateLimiter(limits, 0.05)
    down = np.diag([-1.0, 1.0, -1.0])
    r.reset(np.array([0.5208007253106849, -0.01564809174254838, 0.08732886369413241]), down)
    r.vel = np.array([0.0753130599454277, -0.02440157226912095, -0.2371339416288842])
    target = np.array([0.5354188101389492, -0.02038437856493461, 0.0413017327170703])
    pos, _ = r.step(target, down)
    assert r.limited["trajectory_error"] == 0  # Ruckig planned it
    assert np.linalg.norm(r.vel) <= limits.max_speed * (1 + 1e-6)
    assert np.linalg.norm(pos - [0.5208007253106849, -0.01564809174254838, 0.08732886369413241]) > 0.005


def test_a_planning_step_that_raises_brakes_instead_of_stopping_the_stream():
    """Ruckig's binding raises RuntimeError when a planning step fails; the limiter then
    brakes within max_accel, counted, rather than letting the servo thread die."""
    dt = 0.01
    r = RateLimiter(LIMITS, dt)
    r.reset(START.pos, START.rot)
    for _ in range(60):
        r.step(START.pos + [0.0, 0.25, 0.0], START.rot)
    before = float(np.linalg.norm(r.vel))

    class FailingPlanner:
        def update(self, inp, out):
            raise RuntimeError("[ruckig] error in step 2 in dof: 1")

    r._otg = FailingPlanner()
    r.step(START.pos + [0.0, 0.25, 0.0], START.rot)
    assert r.limited["trajectory_error"] == 1
    assert before - float(np.linalg.norm(r.vel)) == pytest.approx(LIMITS.max_accel * dt, rel=1e-6)


# --------------------------------------------------------- the mutation run's survivors (docs/mutation.md)
@pytest.mark.parametrize("field,value", [("workspace_max", (0.5, float("nan"), 0.3)),
                                         ("workspace_min", (0.1, float("-inf"), 0.0)),
                                         ("cone_axis", ("0", 0.0, -1.0))])
def test_a_limit_vector_with_a_non_number_in_it_is_refused_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"{field} must be three finite numbers"):
        SafetyLimits(**{field: value})


@pytest.mark.parametrize("edge", [{"gripper_max": 1.5}, {"gripper_min": -1.5}])
def test_the_gripper_range_cannot_go_past_fully_open_or_closed(edge):
    with pytest.raises(ValueError, match="gripper_min/gripper_max"):
        SafetyLimits(**edge)


# a direction whose unit vector's dot products round past +-1 (arccos of them would be NaN)
ROUNDING = np.array([1.304, 0.947, -0.704])


def test_the_tilt_is_exact_where_the_dot_product_rounds_past_one():
    away = SafetyLayer(SafetyLimits(tool_axis=tuple(ROUNDING), cone_axis=tuple(-ROUNDING)))
    assert away.tilt(np.eye(3)) == pytest.approx(np.pi)  # pointing straight away, not NaN
    along = SafetyLayer(SafetyLimits(tool_axis=tuple(ROUNDING), cone_axis=tuple(ROUNDING)))
    assert along.tilt(np.eye(3)) == 0.0


def test_axes_given_at_any_length_act_as_their_directions():
    long = SafetyLayer(SafetyLimits(tool_axis=(0.0, 0.0, 2.0), cone_axis=(0.0, 0.0, -3.0)))
    tilted = rotation.axis_angle_to_matrix([0.4, 0.0, 0.0]) @ START.rot
    assert long.tilt(tilted) == pytest.approx(SafetyLayer(SafetyLimits()).tilt(tilted)) == pytest.approx(0.4)


def test_a_target_pointing_straight_away_from_a_slanted_cone_is_turned_onto_its_edge():
    import dataclasses

    # no basis vector is perpendicular to this tool axis: the fallback turn must be normalised
    lim = dataclasses.replace(LIMITS, tool_axis=tuple(ROUNDING), cone_axis=tuple(-ROUNDING), max_rot_step_rad=4.0)
    s = SafetyLayer(lim)
    across = np.cross(ROUNDING, [1.0, 0.0, 0.0])
    s.reset(Target(START.pos, rotation.axis_angle_to_matrix(across / np.linalg.norm(across) * np.pi), -1.0))
    away = np.eye(3)  # the tool axis along ROUNDING: straight away from the cone
    assert s.tilt(away) == pytest.approx(np.pi)
    safe, why = s.filter(action(START.pos, away))
    assert "orientation" in why and s.tilt(safe.rot) == pytest.approx(lim.max_tilt_rad, abs=1e-6)


def test_the_arm_may_not_start_just_outside_the_cone():
    just_out = rotation.axis_angle_to_matrix([LIMITS.max_tilt_rad + 0.01, 0.0, 0.0]) @ START.rot
    with pytest.raises(SafetyError, match="max_tilt_rad"):
        SafetyLayer(LIMITS).reset(Target(START.pos, just_out, -1.0))


def test_every_servo_counter_moves_by_one_a_tick_at_most_and_only_when_its_limit_acts():
    r = RateLimiter(LIMITS, 0.01)
    r.reset(START.pos, START.rot)

    def run(pos, rot, ticks):
        for _ in range(ticks):
            before = dict(r.limited)
            r.step(pos, rot)
            for key in set(before) | set(r.limited):
                assert 0 <= r.limited[key] - before.get(key, 0) <= 1, key

    run(START.pos, START.rot, 20)  # at rest on its target: nothing limits
    assert sum(r.limited.values()) == 0
    run(START.pos + [0.2, 0.0, 0.0], START.rot, 150)  # a long move, well inside the box
    assert r.limited["speed"] > 0 and r.limited["accel"] > 0 and r.limited["workspace_brake"] == 0
    run(START.pos + [0.2, 0.0, 0.0], rotation.rpy_to_matrix([np.pi, 0.0, 2.0]), 200)
    assert r.limited["angular_speed"] > 0 and r.limited["angular_accel"] > 0
    run(np.array([0.9, 0.0, 0.1]), START.rot, 100)  # toward a target past the x face
    assert r.limited["workspace_brake"] > 0 and r.pos[0] <= LIMITS.workspace_max[0]


def test_the_speed_and_accel_counters_count_the_ticks_at_their_limits():
    dt = 0.01
    r = RateLimiter(LIMITS, dt)
    r.reset(START.pos, START.rot)
    at_speed = at_accel = 0
    for _ in range(150):
        r.step(START.pos + [0.2, 0.0, 0.0], START.rot)
        at_speed += float(np.linalg.norm(r.vel)) >= LIMITS.max_speed * (1 - 1e-6)
        at_accel += float(np.linalg.norm(r.acc)) >= LIMITS.max_accel * (1 - 1e-6)
    assert r.limited["speed"] == at_speed > 10 and r.limited["accel"] == at_accel > 0


def test_at_the_wall_from_the_first_tick_the_command_stays_on_it_and_the_next_plan_starts_from_it():
    dt = 0.01
    r = RateLimiter(LIMITS, dt)
    face = np.array([LIMITS.workspace_max[0], 0.0, 0.1])
    r.reset(face, START.rot)
    pos, _ = r.step(face + [0.1, 0.0, 0.0], START.rot)  # the target is outside: no motion into the wall
    assert pos[0] == LIMITS.workspace_max[0] and np.all(r.vel == 0.0)
    # sliding along the wall: each tick the brake changes Ruckig's velocity, the next plan
    # starts from the acceleration that was commanded, not from the one Ruckig wanted
    for _ in range(40):
        before, vel = r.limited["workspace_brake"], r.vel.copy()
        r.step(face + [0.1, 0.2, 0.0], START.rot)
        if r.limited["workspace_brake"] > before:
            np.testing.assert_allclose(r.acc, (r.vel - vel) / dt, atol=1e-12)
    assert r.limited["workspace_brake"] > 0 and r.pos[0] == LIMITS.workspace_max[0]


def test_with_no_direction_to_the_target_the_axis_limits_split_the_cartesian_ones_evenly():
    r = RateLimiter(LIMITS, 0.01)
    r.reset(START.pos, START.rot)
    r.step(START.pos, START.rot)  # the target is where the command is
    for name, limit in (("max_acceleration", LIMITS.max_accel), ("max_jerk", LIMITS.max_jerk)):
        axes = np.array(getattr(r._in, name))
        assert axes.shape == (3,) and np.linalg.norm(axes) == pytest.approx(limit), name


def test_a_diagonal_move_keeps_the_cartesian_limits_and_ramps_into_its_cruise():
    """On a diagonal each axis gets its share of the limits, so Ruckig itself plans within
    max_speed; a planner allowed more per axis would be cut at max_speed, an acceleration
    dropping to zero in one tick (a jerk of max_accel / dt)."""
    dt = 0.01
    r = RateLimiter(LIMITS, dt)
    r.reset(START.pos, START.rot)
    goal = START.pos + [0.15, 0.15, 0.15]
    path = np.array([START.pos, *[r.step(goal, START.rot)[0] for _ in range(250)]])
    vel = np.diff(path, axis=0) / dt
    acc = np.diff(vel, axis=0) / dt
    assert np.linalg.norm(vel, axis=1).max() <= LIMITS.max_speed * (1 + 1e-6)
    assert np.linalg.norm(acc, axis=1).max() <= LIMITS.max_accel * (1 + 1e-6)
    assert np.linalg.norm(np.diff(acc, axis=0), axis=1).max() / dt <= LIMITS.max_jerk * 1.05
    np.testing.assert_allclose(path[-1], goal, atol=1e-4)


def test_a_failed_plan_brakes_at_max_accel_and_counts_it_as_such():
    dt = 0.01
    r = RateLimiter(LIMITS, dt)
    r.reset(START.pos, START.rot)
    for _ in range(60):
        r.step(START.pos + [0.0, 0.25, 0.0], START.rot)

    class FailingPlanner:
        def update(self, inp, out):
            raise RuntimeError("[ruckig] error in step 2 in dof: 1")

    r._otg, accel, vel = FailingPlanner(), r.limited["accel"], r.vel.copy()
    r.step(START.pos + [0.0, 0.25, 0.0], START.rot)
    assert r.limited["accel"] == accel + 1
    np.testing.assert_allclose(r.acc, (r.vel - vel) / dt, atol=1e-12)  # no stale plan carried over


def test_a_tracking_error_of_exactly_the_limit_is_allowed_however_long_it_lasts():
    from clients.xarm.safety import MotionMonitor

    m = MotionMonitor(LIMITS, joint_limits=None)
    commanded = np.array([0.0, 0.0, LIMITS.max_tracking_error_m])
    assert np.linalg.norm(commanded) == LIMITS.max_tracking_error_m  # exactly, in floating point
    for t in np.arange(0.0, 3.0, 0.1):
        m.check(np.zeros(3), commanded, np.zeros(7), float(t))


def test_a_joint_exactly_its_margin_from_a_limit_is_allowed_and_closer_is_not():
    from clients.xarm.safety import MotionMonitor

    m = MotionMonitor(LIMITS, joint_limits=(np.zeros(7), np.full(7, 3.0)))
    q = np.full(7, 1.5)
    q[2] = LIMITS.joint_margin_rad  # margin q - 0 is exactly joint_margin_rad
    m.check(np.zeros(3), None, q, 0.0)
    q[2] = np.nextafter(LIMITS.joint_margin_rad, 0.0)
    with pytest.raises(SafetyError, match="joint 3"):
        m.check(np.zeros(3), None, q, 0.1)
