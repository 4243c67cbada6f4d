"""A demo file is resumed only by a run that records what its demos recorded."""

import copy

import pytest

from clients.demo_file import DemoWriter, ResumeError
from clients.sim.env import describe_env


def test_a_recording_made_with_another_wrist_camera_mount_is_not_resumed(tmp_path):
    """The XArm7 twin's wrist camera moved (clients.sim.env.XARM7_WRIST_CAMERA): a file
    begun with the old mount would mix two views of the hand if a run carried it on."""
    now = describe_env("lift", "XArm7", image_size=84)
    assert now["focuspool"]["wrist_camera"]["look_at"] == [0.0, 0.0, 0.3]
    before = copy.deepcopy(now)
    del before["focuspool"]["wrist_camera"]  # recorded with robosuite's own mount
    out = tmp_path / "lift_xarm7.hdf5"
    DemoWriter(out, before, resume=False).f.close()  # interrupted: the .partial stays
    with pytest.raises(ResumeError, match="wrist_camera"):
        DemoWriter(out, now, resume=True)
    again = DemoWriter(out, before, resume=True)  # the same mount resumes
    again.f.close()
