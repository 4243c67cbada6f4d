import numpy as np

from training.data.keyframes import keyframe_reasons, keyframes, next_keyframe

MOVING = 1.0


def _vel(T, still=()):
    v = np.full((T, 7), MOVING)
    v[list(still)] = 0.0
    return v


def test_gripper_changes_stop_and_last():
    cmd = np.array([-1] * 5 + [1] * 4 + [-1] * 3, float)  # close at 5, open at 9
    vel = _vel(12, still=(2, 3))  # stopped at 2 and 3; 3 is inside the buffer
    reasons = keyframe_reasons(cmd, vel)
    assert reasons == [(2, {"stop"}), (5, {"close"}), (9, {"open"}), (11, {"last"})]
    assert keyframes(cmd, vel, release_rules=False).tolist() == [2, 5, 9, 11]
    # the release drops the first keyframe whose only reason is the opening
    assert keyframes(cmd, vel).tolist() == [2, 5, 11]


def test_stop_buffer_and_frame_zero():
    # Always at rest: frame 0 starts the buffer (not a keyframe), frames 1-4 are blocked,
    # then a stop every 5 frames; the last two frames (12, 13) can never be stops.
    cmd = -np.ones(14)
    vel = np.zeros((14, 7))
    assert keyframes(cmd, vel, release_rules=False).tolist() == [5, 10, 13]
    # a threshold below |vel| means no stop at all
    assert keyframes(cmd, np.full((14, 7), 0.05), stop_threshold=0.025).tolist() == [13]
    assert keyframes(cmd, np.full((14, 7), 0.1)).tolist() == [5, 10, 13]  # |v| <= threshold counts


def test_gripper_must_be_stable_around_a_stop():
    cmd = np.array([-1] * 6 + [1] * 6, float)  # close at 6
    vel = np.zeros((12, 7))
    # 5, 6 and 7 have a gripper change within i-2 .. i+1; 8 is the first stable stop
    assert keyframe_reasons(cmd, vel) == [(6, {"close"}), (8, {"stop"}), (11, {"last"})]


def test_release_drops_adjacent_second_to_last():
    cmd = np.array([-1] * 8 + [1] * 2, float)
    vel = _vel(10)
    assert keyframes(cmd, vel, release_rules=False).tolist() == [8, 9]
    assert keyframes(cmd, vel).tolist() == [9]
    # an opening that is also the last frame is not "only an opening"
    cmd = np.array([1] * 9 + [-1], float)
    assert keyframe_reasons(cmd, vel) == [(9, {"open", "last"})]
    assert keyframes(cmd, vel).tolist() == [9]


def test_next_keyframe_mapping():
    nk = next_keyframe(np.array([2, 5, 11]), 12)
    assert nk.tolist() == [2, 2, 5, 5, 5, 11, 11, 11, 11, 11, 11, 11]
    assert next_keyframe(np.array([], np.int64), 1).tolist() == [0]
