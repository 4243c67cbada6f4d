"""The real xArm backend against a stand-in for xarm-python-sdk (no arm is here): the
start-up guards, the controller-side limits, the start and end sequence, the three
connections, the report stream and the grippers. The stand-in keeps the SDK's one
command lock per connection and is checked against the real XArmAPI class."""

import inspect
import time

import numpy as np
import pytest
from helpers.policies import PosePolicy
from helpers.xarm_api import FakeController, FakeXArmAPI, FakeXArmAPIWithRobotiq, StillCamera, factory

from clients import rotation
from clients.executor import ExecutorConfig
from clients.xarm.arm_settings import ArmSettings
from clients.xarm.backend import ArmError
from clients.xarm.grippers import GRIPPERS, make_gripper
from clients.xarm.guards import GuardError
from clients.xarm.robot import XArmRobot
from clients.xarm.run import run_policy
from clients.xarm.safety import SafetyLayer, SafetyLimits, Target
from clients.xarm.sdk import XArmSdkBackend, err_warn
from clients.xarm.streamer import ServoStreamer

BOX = SafetyLimits(workspace_min=(0.1, -0.3, 0.05), workspace_max=(0.6, 0.3, 0.5), max_speed=0.1,
                   chunk_deadline_s=0.5, target_deadline_s=5.0)


def backend(controller=None, settings=None, limits=BOX, clear_errors=True, connect=True, api_class=FakeXArmAPI):
    c = controller or FakeController()
    b = XArmSdkBackend("192.168.1.185", settings or ArmSettings(), limits=limits, clear_errors=clear_errors,
                       api_factory=factory(c, api_class=api_class))
    if connect:
        b.connect()
    return b, c


def test_the_stand_in_matches_the_real_sdk_class():
    from xarm.wrapper import XArmAPI

    for name, fn in inspect.getmembers(FakeXArmAPI):
        if name.startswith("_"):
            continue
        assert hasattr(XArmAPI, name), name
        if inspect.isfunction(fn):
            real = inspect.signature(getattr(XArmAPI, name)).parameters
            for p in inspect.signature(fn).parameters:
                assert p in real or p in ("self", "kwargs"), f"{name}({p})"
    for gripper in GRIPPERS.values():  # every SDK call the gripper drivers make exists
        src = inspect.getsource(gripper)
        for call in {w.split("(")[0] for w in src.split("api.")[1:]}:
            assert hasattr(XArmAPI, call), f"{gripper.__name__}: {call}"


def test_connect_reads_the_controller_over_three_connections_and_keeps_what_it_read():
    b, c = backend()
    roles = {call[1] for call in c.calls if call[2] == "connect"}
    assert roles == {"servo", "monitor", "stop"}
    assert b.controller == {"firmware": "v2.3.0", "serial_number": "XI1304C2201A01", "axes": 7,
                            "tcp_offset_mm": [0.0, 0.0, 172.0], "tcp_rpy_deg": [0.0, 0.0, 0.0],
                            "payload_kg": 0.82, "payload_cog_mm": [0.0, 0.0, 48.0]}
    # the state comes from the 100 Hz report: no pose or joint polling over any connection
    state = b.state()
    np.testing.assert_allclose(state.pos, [0.3, 0.0, 0.2])
    np.testing.assert_allclose(state.rot, rotation.rpy_to_matrix([np.pi, 0, 0]))
    assert not {"get_position", "get_joint_states"} & set(c.names())
    assert state.gripper == 1.0 and "get_gripper_position" in c.names("monitor")  # 850 = open, off the servo link


@pytest.mark.parametrize("change, words", [
    ({"tcp_offset": (0, 0, 0, 0, 0, 0)}, "TCP offset is [0.0, 0.0, 0.0] mm, rpy [0.0, 0.0, 0.0] deg, but the 'xarm' "
     "tool needs [0.0, 0.0, 172.0] mm"),
    ({"tcp_offset": (0, 0, 172, 0, 0, np.pi / 2)}, "rpy [0.0, 0.0, 90.0] deg"),
    ({"payload_kg": 0.0}, "TCP payload is 0 kg, but the 'xarm' tool weighs 0.82 kg (payload_kg"),
    ({"axis": 6}, "reports 6 axes; this client drives the xArm7"),
])
def test_a_controller_set_up_for_another_tool_or_arm_is_refused_at_connect(change, words):
    with pytest.raises(GuardError, match=words.replace("(", r"\(").replace("[", r"\[").replace(")", r"\)")
                       .replace("]", r"\]")):
        backend(FakeController(**change))


def test_a_tool_without_published_figures_must_state_them_and_is_then_checked():
    with pytest.raises(ValueError, match="gripper 'robotiq' has no published TCP offset.*tcp_offset_mm and payload_kg"):
        ArmSettings(gripper="robotiq")
    settings = ArmSettings(gripper="robotiq", tcp_offset_mm=(0, 0, 176), payload_kg=0.93)
    with pytest.raises(GuardError, match="needs \\[0.0, 0.0, 176.0\\] mm"):
        backend(settings=settings)  # the stand-in's controller still has the xArm Gripper's 172 mm
    b, c = backend(FakeController(tcp_offset=(0, 0, 176.5, 0, 0, 0), payload_kg=0.9), settings=settings,
                   api_class=FakeXArmAPIWithRobotiq)  # within tolerance
    b.enable()
    assert c.names("monitor")[-2:] == ["robotiq_reset", "robotiq_set_activate"]  # set up before any command
    b.gripper(1.0)
    time.sleep(b.GRIPPER_READ_S)  # the opening is read back at most this often
    assert c.of("robotiq_set_position")[-1][3] == (255,) and b.state().gripper == 0.0  # closed


def test_a_pending_controller_error_is_not_cleared_without_being_asked():
    b, c = backend(FakeController(error_code=24), clear_errors=False)
    assert b.reported and "C24: Speed Exceeds Limit" in b.reported[0]
    with pytest.raises(ArmError, match="C24: Speed Exceeds Limit.*--clear-errors"):
        b.enable()
    assert "clean_error" not in c.names() and "motion_enable" not in c.names()
    with pytest.raises(ArmError, match="C24"):  # hand guiding too: the recording path checked nothing before
        b.teach(True)
    assert "set_mode" not in c.names()


def test_enable_sets_the_controller_limits_moves_to_the_start_pose_slowly_then_enters_servo_mode():
    settings = ArmSettings(start_pose=(0.35, 0.05, 0.25, 180.0, 0.0, 0.0), start_speed=0.04,
                           collision_sensitivity=4)
    b, c = backend(FakeController(error_code=24), settings=settings)
    b.enable()
    names = c.names("servo")
    first = names.index
    assert first("clean_error") < first("set_collision_sensitivity") < first("set_reduced_mode") \
        < first("motion_enable") < first("set_position") < names.index("set_mode", first("set_position"))
    assert [call[3] for call in c.of("set_mode")] == [(0,), (1,)]
    (move,) = c.of("set_position")
    assert move[3][:3] == pytest.approx((350.0, 50.0, 250.0)) and move[4]["speed"] == pytest.approx(40.0)
    assert move[4]["wait"] is True and move[4]["is_radian"] is True
    assert move[3][3] == pytest.approx(np.pi)
    # the second layer, from our box (mm, 20 mm outside it) and speed (x 1.25)
    assert c.reduced["boundary"] == [620, 80, 320, -320, 520, 30]
    assert c.reduced["tcp_speed"] == pytest.approx(125.0) and c.reduced["mode"] == 1 and c.reduced["fence"] == 1
    assert c.reduced["collision_sensitivity"] == 4 and c.mode == 1
    b.close()
    # the end: stopped over the stop connection, the controller as it was, position mode, state 0
    assert c.of("set_state")[-2][1] == "stop" and c.of("set_state")[-2][3] == (4,)
    assert c.reduced == {"mode": 0, "boundary": [999, -999, 999, -999, 999, -999], "tcp_speed": 1000.0,
                         "fence": 0, "collision_sensitivity": 3}
    assert c.mode == 0 and c.of("set_state")[-1][3] == (0,) and c.names()[-3:] == ["disconnect"] * 3


@pytest.mark.parametrize("pose, words", [
    ((0.35, 0.0, 0.6, 180, 0, 0), r"start_pose \[0.35, 0.0, 0.6\] m is outside the workspace box"),
    ((0.55, 0.3, 0.05, 180, 0, 0), "out of reach|cannot be reached"),
])
def test_a_start_pose_outside_the_box_or_out_of_reach_is_refused_before_any_move(pose, words):
    c = FakeController()
    if pose[0] == 0.55:
        c.ik_code = -8  # the controller's IK fails (out of range)
    b, _ = backend(c, settings=ArmSettings(start_pose=pose))
    with pytest.raises(GuardError, match=words):
        b.enable()
    assert "set_position" not in c.names()


def test_the_error_codes_of_a_dropped_link_are_read_without_a_crash():
    b, c = backend()
    b.aux.connected = False  # the SDK answers (-1, 'xArm is not connect') then
    assert err_warn(b.aux) == (-1, 0, 0)
    with pytest.raises(ArmError, match=r"get_err_warn_code failed with SDK code -1 \(not connected\)"):
        b.enable()


def test_a_stalled_report_stream_is_an_error_not_a_stale_pose():
    b, c = backend()
    b.api._closed.set()  # the report thread stops, the link looks up
    time.sleep(b.settings.report_timeout_s + 0.1)
    with pytest.raises(ArmError, match="pose report stopped"):
        b.state()


def _stream(b, limits, seconds, target, grip=lambda k: -1.0):
    st = ServoStreamer(b, limits, control_rate_hz=10.0)
    start = Target(b.state().pos, b.state().rot, -1.0)
    st.start(start)
    t0, k = time.monotonic(), 0
    while st.stopped is None and time.monotonic() - t0 < seconds:
        st.set_target(Target(target(start), start.rot, grip(k)))
        k += 1
        time.sleep(0.1)
    return st, t0


def test_servo_targets_stream_at_the_servo_rate_within_the_limits_and_the_watchdog_stops_the_arm():
    b, c = backend()
    b.enable()
    st, t0 = _stream(b, BOX, 3.0, lambda s: s.pos + [0.05, 0, 0], grip=lambda k: 1.0)
    st.stop("test over")
    servo = c.of("set_servo_cartesian")
    assert st.stopped and "no fresh chunk" in st.stopped  # only the first target counted as a chunk
    times = np.array([call[0] for call in servo])
    assert np.median(np.diff(times)) == pytest.approx(0.01, abs=0.004)
    mm = np.array([call[3][0][:3] for call in servo])
    assert np.all(np.linalg.norm(np.diff(mm, axis=0), axis=1) <= 0.1 * 0.01 * 1000 + 1e-6)
    stops = [call for call in c.of("set_state") if call[3] == (4,)]
    assert stops[0][1] == "stop" and times[-1] <= stops[0][0]
    assert 0.5 <= stops[0][0] - t0 <= 0.5 + 0.4  # late wake-ups allowed; no watchdog would run to 3 s
    (grip,) = c.of("set_gripper_position")  # closed once, from the monitor connection, not waiting for motion
    assert grip[1] == "monitor" and grip[3] == (0.0,) and grip[4] == {"wait": False, "wait_motion": False}


def test_the_stop_does_not_wait_behind_a_blocked_servo_call():
    """Each servo call blocks 0.8 s (a controller that does not answer): the watchdog,
    on its own thread, stops the arm over the stop connection at the chunk deadline."""
    b, c = backend()
    b.enable()
    c.delays["set_servo_cartesian"] = 0.8
    limits = SafetyLimits(**{**BOX.as_dict(), "chunk_deadline_s": 0.3})
    st, t0 = _stream(b, limits, 2.0, lambda s: s.pos + [0.01, 0, 0])
    stop = next(call for call in c.of("set_state") if call[3] == (4,))
    first_servo = c.of("set_servo_cartesian")[0][0]
    assert stop[1] == "stop"
    assert stop[0] < first_servo + 0.8  # the servo call still blocked when the stop went out
    assert stop[0] - t0 <= 0.3 + 0.01 + 0.25  # the deadline, one servo period, and a loaded machine's margin


@pytest.mark.slow  # over 1.5 s: a real server or a long real-time loop
def test_gripper_commands_are_binarised_with_hysteresis_and_rate_limited():
    b, c = backend()
    b.enable()
    # wobbling around zero inside the hysteresis, then a flip every tick for a second
    wobble = [-1.0, -0.2, 0.2, -0.25, 0.25, 0.9, 0.1, -0.1, 0.2] + [1.0, -1.0] * 5
    st, t0 = _stream(b, SafetyLimits(**{**BOX.as_dict(), "chunk_deadline_s": 5.0}), 2.1,
                     lambda s: s.pos, grip=lambda k: wobble[min(k, len(wobble) - 1)])
    st.stop("test over")
    sent = c.of("set_gripper_position")
    assert [call[3][0] for call in sent[:2]] == [850.0, 0.0]  # open, then closed at 0.9 only
    gaps = np.diff([call[0] for call in sent])
    assert gaps.min() >= 0.25 - 0.01  # at most one per 0.25 s, where the policy flipped every 0.1 s
    assert 4 <= len(sent) <= 8 and sent[-1][3][0] == 850.0  # the latest command (open) went out last
    assert all(call[1] == "monitor" for call in sent)


@pytest.mark.parametrize("kind, calls", [
    ("xarm", {"set_gripper_position"}), ("g2", {"set_gripper_g2_position"}),
    ("bio_g2", {"set_bio_gripper_g2_position"}), ("robotiq", {"robotiq_set_position"}),
])
def test_each_gripper_type_maps_the_command_to_its_own_units(kind, calls):
    g = make_gripper(kind)
    sent = []

    class Api:
        def __getattr__(self, name):
            return lambda *a, **k: sent.append((name, a, k)) or 0

    g.command(Api(), 1.0, lambda name, code: None)
    g.command(Api(), -1.0, lambda name, code: None)
    assert {s[0] for s in sent} == calls
    closed, opened = sent[0][1][0], sent[1][1][0]
    assert (closed, opened) == (g.closed, g.open) and g.opening(opened) == 1.0 and g.opening(closed) == 0.0
    assert all(s[2].get("wait") is False for s in sent)
    with pytest.raises(ValueError, match="gripper type 'vacuum' is not one of"):
        make_gripper("vacuum")


def test_the_arm_not_following_its_commands_stops_the_loop_on_tracking_error():
    c = FakeController(follow=False)  # the arm stays where it is: blocked, or the controller ignores the stream
    b, _ = backend(c, limits=SafetyLimits(**{**BOX.as_dict(), "max_speed": 0.25, "chunk_deadline_s": 5.0,
                                            "max_tracking_error_m": 0.02, "tracking_error_s": 0.3}))
    b.enable()
    start = b.state()
    policy = PosePolicy(lambda k: (start.pos + [0.1, 0.0, 0.0], start.rot, -1.0))
    robot = XArmRobot(b, {"agentview": StillCamera()}, SafetyLayer(b.limits), ServoStreamer(b, b.limits, 10.0))
    result = run_policy(policy, robot, ExecutorConfig(rate_hz=10, low_water=3, clock="wall"), duration_s=5.0)
    assert not result.completed and "tracking error" in result.reason and "max_tracking_error_m 0.02" in result.reason
    assert result.seconds < 3.0 and result.safety["max_tracking_error_m"] > 0.02
    assert c.stopped_at is not None


def test_a_joint_near_its_limit_stops_the_loop():
    c = FakeController()
    c.joints[3] = -0.19198 + 0.05  # joint 4, 0.05 rad from its lower limit (xArm7 X4)
    b, _ = backend(c, limits=SafetyLimits(**{**BOX.as_dict(), "chunk_deadline_s": 5.0}))
    b.enable()
    start = b.state()
    policy = PosePolicy(lambda k: (start.pos, start.rot, -1.0))
    robot = XArmRobot(b, {"agentview": StillCamera()}, SafetyLayer(b.limits), ServoStreamer(b, b.limits, 10.0))
    result = run_policy(policy, robot, ExecutorConfig(rate_hz=10, low_water=3, clock="wall"), duration_s=3.0)
    assert not result.completed and "joint 4 at -0.142 rad is 0.050 rad from its limit" in result.reason


def test_a_servo_fault_stops_the_arm_and_reports_the_controller_code():
    b, c = backend()
    b.enable()
    c.servo_result = 1  # the controller faults (C24) at the first servo target
    st = ServoStreamer(b, BOX, control_rate_hz=10.0)
    st.start(Target(b.state().pos, b.state().rot, -1.0))
    st.set_target(Target(b.state().pos, b.state().rot, -1.0))
    t0 = time.monotonic()
    while st.stopped is None and time.monotonic() - t0 < 2.0:
        time.sleep(0.01)
    assert "set_servo_cartesian failed with SDK code 1" in st.stopped and "C24: Speed Exceeds Limit" in st.stopped
    assert c.names("servo").count("set_servo_cartesian") == 1 and c.names("stop")[-1] == "set_state"


def test_unreachable_arm_is_a_clear_error():
    class Refusing(FakeXArmAPI):
        def connect(self):
            raise ConnectionRefusedError(111, "Connection refused")

    with pytest.raises(ArmError, match="cannot connect to the xArm at 10.0.0.9.*subnet"):
        XArmSdkBackend("10.0.0.9", api_factory=lambda ip, **kw: Refusing(FakeController(), ip, "servo", None)).connect()
    with pytest.raises(ValueError, match="servo_rate_hz"):
        ArmSettings(servo_rate_hz=10)


@pytest.mark.slow  # over 1.5 s: a real server or a long real-time loop
def test_through_the_whole_loop_the_tool_stays_in_its_cone_and_turns_within_the_angular_limits():
    """A policy that asks for the tool turned 1.2 rad away from pointing down, and back
    and forth about its axis: every servo command stays within max_tilt_rad of down, and
    turns no faster than max_ang_speed, its angular speed changing by at most max_ang_accel."""
    limits = SafetyLimits(**{**BOX.as_dict(), "chunk_deadline_s": 5.0, "max_tilt_rad": 0.5,
                             "max_ang_speed": 0.8, "max_ang_accel": 4.0})
    b, c = backend(limits=limits)
    b.enable()
    start = b.state()
    tilted = rotation.axis_angle_to_matrix([1.2, 0.0, 0.0]) @ start.rot

    def pose(k):
        yaw = rotation.axis_angle_to_matrix([0.0, 0.0, 0.6 if k % 2 else -0.6])
        return start.pos, (tilted if k < 3 else yaw @ start.rot), -1.0

    robot = XArmRobot(b, {"agentview": StillCamera()}, SafetyLayer(limits), ServoStreamer(b, limits, 10.0))
    result = run_policy(PosePolicy(pose, n_steps=4), robot, ExecutorConfig(rate_hz=10, low_water=1, clock="wall"),
                        duration_s=3.0)
    assert result.completed and result.safety["clipped"].get("orientation", 0) > 0
    rots = [rotation.rpy_to_matrix(np.asarray(call[3][0][3:6])) for call in c.of("set_servo_cartesian")]
    down = np.array([0.0, 0.0, -1.0])
    tilt = np.degrees([np.arccos(np.clip(r[:, 2] @ down, -1, 1)) for r in rots])
    assert tilt.max() <= np.degrees(0.5) + 1e-6 and tilt.max() > np.degrees(0.4)  # it went to the cone, not past
    dt = 1.0 / b.servo_rate_hz
    speed = np.array([rotation.rotation_angle(p, q) for p, q in zip(rots, rots[1:])]) / dt
    assert speed.max() <= 0.8 * (1 + 1e-6) and speed.max() > 0.5
    assert np.abs(np.diff(speed)).max() <= 4.0 * dt * (1 + 1e-3) + 1e-9
    assert result.streamer["rate_limited"].get("angular_speed", 0) > 0
