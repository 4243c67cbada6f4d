import h5py
import numpy as np

from training.data.reader import read_episodes
from training.data.stats import compute_stats, minmax_stats, stats_to_lists
from training.data.synthetic import write_synthetic_file


def test_stats_cover_training_split_only(tmp_path):
    path = str(tmp_path / "d.hdf5")
    write_synthetic_file(path, n_demos=4, length=20, n_valid=1)
    with h5py.File(path, "a") as f:  # an outlier in the validation demo must not count
        pos = f["data/demo_3/obs/robot0_eef_pos"][()]
        pos[5, 0] = 5.0
        f["data/demo_3/obs/robot0_eef_pos"][...] = pos
    train = read_episodes(path, split="train")
    stats = compute_stats(train)
    state = np.concatenate([e.state for e in train])
    action = np.concatenate([e.action for e in train])
    np.testing.assert_array_equal(stats["state"]["min"][:3], state.min(0)[:3])
    np.testing.assert_array_equal(stats["state"]["max"][[0, 1, 2, 9]], state.max(0)[[0, 1, 2, 9]])
    np.testing.assert_array_equal(stats["action"]["min"][9], -1.0)
    np.testing.assert_array_equal(stats["action"]["max"][:3], action.max(0)[:3])
    assert stats["state"]["max"][0] < 1.0
    everything = compute_stats(read_episodes(path, split=None))
    assert everything["state"]["max"][0] == 5.0
    for key in ("state", "action"):
        assert stats[key]["identity"].tolist() == [False] * 3 + [True] * 6 + [False]
        assert stats[key]["min"].dtype == np.float32 and stats[key]["min"].shape == (10,)
    plain = stats_to_lists(stats)
    assert isinstance(plain["state"]["min"], list) and plain["action"]["identity"][3] is True


def test_zero_range_is_widened():
    x = np.array([[1.0, 2.0], [1.0, 4.0], [1.0, 3.0]])
    s = minmax_stats(x, np.zeros(2, bool))
    np.testing.assert_allclose(s["min"], [0.0, 2.0])
    np.testing.assert_allclose(s["max"], [2.0, 4.0])
    assert np.all(s["max"] - s["min"] > 0)
