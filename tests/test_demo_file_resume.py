"""A demo file is resumed only by a run that records what its demos recorded."""

import copy

import numpy as np
import pytest

from clients.demo_file import DemoWriter, ResumeError, check_destination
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


def _episode(seed: int, steps: int = 3) -> dict:
    rng = np.random.default_rng(seed)
    return {"obs": {"agentview_image": rng.integers(0, 255, (steps, 8, 8, 3), dtype=np.uint8),
                    "robot0_eef_pos": rng.normal(size=(steps, 3))},
            "actions": rng.normal(size=(steps, 10)), "states": rng.normal(size=(steps, 5)),
            "rewards": np.zeros(steps), "dones": np.zeros(steps, dtype=np.int64), "extrinsics": {}, "seed": seed}


def test_a_finished_recording_is_extended_with_later_seeds_and_stays_whole_until_replaced(tmp_path):
    import h5py

    env_args = describe_env("lift", "Panda", image_size=8)
    out = tmp_path / "lift.hdf5"
    with pytest.raises(FileNotFoundError, match="record it first"):
        check_destination(out, resume=False, overwrite=False, extend=True)
    first = DemoWriter(out, env_args, resume=False)
    for seed in (0, 2):  # seed 1 failed
        first.append(_episode(seed))
    first.note_seed(3)
    first.finish(split_seed=0)
    with pytest.raises(FileExistsError, match="--extend"):
        check_destination(out, resume=False, overwrite=False)
    check_destination(out, resume=False, overwrite=False, extend=True)
    before = out.read_bytes()

    more = DemoWriter(out, env_args, resume=False, extend=True)
    assert more.count == 2 and more.seeds() == [0, 2] and more.next_seed == 3
    more.append(_episode(3))
    more.f.flush()
    assert out.read_bytes() == before  # the finished file is untouched while the extension runs
    more.close()  # interrupted: the extension resumes from its .partial, the added demo kept
    again = DemoWriter(out, env_args, resume=False, extend=True)
    assert again.seeds() == [0, 2, 3]
    again.finish(split_seed=0)
    with h5py.File(out, "r") as f:
        assert sorted(f["data"]) == ["demo_0", "demo_1", "demo_2"]
        assert np.array_equal(f["data/demo_1/actions"][()], _episode(2)["actions"])
        split = sorted([*f["mask/train"][()], *f["mask/valid"][()]])
        assert split == [b"demo_0", b"demo_1", b"demo_2"]
    assert not out.with_name(out.name + ".partial").exists()


def test_an_extension_made_with_other_settings_is_refused(tmp_path):
    out = tmp_path / "lift.hdf5"
    first = DemoWriter(out, describe_env("lift", "Panda", image_size=8), resume=False)
    first.append(_episode(0))
    first.finish(split_seed=0)
    with pytest.raises(ResumeError, match="image_size"):
        DemoWriter(out, describe_env("lift", "Panda", image_size=16), resume=False, extend=True)
    assert out.exists() and not out.with_name(out.name + ".partial").exists()  # nothing left to trip over
