"""clients.layout: the one home of the policy's layouts, the state builder and the history rule."""

from collections import deque

import numpy as np

from clients import layout
from clients.rotation import axis_angle_to_matrix, rot6d_to_matrix


def test_layouts_and_dims():
    assert layout.STATE_DIM == 10 and layout.ACTION_DIM == 10
    assert [k for k, _ in layout.STATE_LAYOUT] == ["eef_pos", "eef_rot6d", "gripper"]
    assert layout.manifest_layout(layout.ACTION_LAYOUT)[1] == {"key": "rot6d", "dim": 6}
    assert layout.CAMERAS == ("agentview", "robot0_eye_in_hand")


def test_state_parts_and_the_flat_vector_agree_batched_or_not():
    rot = axis_angle_to_matrix(np.array([[0.1, -0.2, 0.3], [0.0, 0.0, 1.0]]))
    parts = layout.state_parts(np.array([[0.1, 0.2, 0.9], [0, 0, 1.0]]), rot, np.array([[0.04], [0.0]]))
    assert all(v.dtype == np.float32 for v in parts.values())
    flat = layout.flat_state(parts)
    assert flat.shape == (2, 10)
    np.testing.assert_allclose(rot6d_to_matrix(flat[:, 3:9].astype(np.float64)), rot, atol=1e-6)
    one = layout.flat_state(layout.state_parts([0.1, 0.2, 0.9], rot[0], [0.04]))
    np.testing.assert_array_equal(one, flat[0])


def test_history_repeats_the_first_frame_then_slides():
    h = deque(maxlen=2)
    layout.observe(h, "a", 2)
    assert list(h) == ["a", "a"]
    layout.observe(h, "b", 2)
    layout.observe(h, "c", 2)
    assert list(h) == ["b", "c"]
    assert layout.action_start(2) == 1  # the newest observed frame's row
