import numpy as np
import pytest

from training.data.sampler import SequenceSampler


def test_hand_written_windows():
    # Two episodes of 10 and 8 frames, To=2, horizon=16, n_action_steps=8:
    # pad_before=1, pad_after=7, starts -1 .. L-9 -> 3 and 1 windows.
    s = SequenceSampler([10, 8], n_obs_steps=2, horizon=16, n_action_steps=8)
    assert (s.pad_before, s.pad_after) == (1, 7)
    assert len(s) == 4
    np.testing.assert_array_equal(s.episode, [0, 0, 0, 1])
    np.testing.assert_array_equal(s.start, [-1, 0, 1, -1])
    np.testing.assert_array_equal(s.offsets, [0, 10])

    obs, act = s.local_frames(0)  # t = 0: first frame repeated before the start
    np.testing.assert_array_equal(obs, [0, 0])
    np.testing.assert_array_equal(act, [0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 9, 9, 9])
    assert s.current_frame(0) == 0

    obs, act = s.local_frames(2)  # t = 2 = L - n_action_steps: last window of episode 0
    np.testing.assert_array_equal(obs, [1, 2])
    np.testing.assert_array_equal(act, [1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 9, 9, 9, 9, 9])
    # the n_action_steps actions executed from t on are all real frames
    assert act[1 : 1 + 8].tolist() == list(range(2, 10))

    obs, act = s.frames(3)  # second episode, rows of the concatenated arrays
    np.testing.assert_array_equal(obs, [10, 10])
    np.testing.assert_array_equal(act, [10, 10, 11, 12, 13, 14, 15, 16, 17, 17, 17, 17, 17, 17, 17, 17])


def test_count_and_short_episodes():
    s = SequenceSampler([40, 7, 8], n_obs_steps=2, horizon=16, n_action_steps=8)
    # L - 7 windows each; 7 frames are too short for any
    assert np.bincount(s.episode, minlength=3).tolist() == [33, 0, 1]
    t = [s.current_frame(i) for i in range(33)]
    assert t == list(range(0, 33))  # t = 0 .. L - n_action_steps


def test_other_timings_and_validation():
    s = SequenceSampler([5], n_obs_steps=1, horizon=4, n_action_steps=2)
    assert (s.pad_before, s.pad_after) == (0, 1)
    assert s.start.tolist() == [0, 1, 2]
    np.testing.assert_array_equal(s.local_frames(2)[1], [2, 3, 4, 4])
    with pytest.raises(ValueError):
        SequenceSampler([10], n_obs_steps=2, horizon=16, n_action_steps=16)
