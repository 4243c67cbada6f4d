import glob
import os

import h5py
import numpy as np

from clients.hashing import sha256_file
from training.data.cache import ImageCache
from training.data.synthetic import write_synthetic_file

CAMS = ("agentview", "robot0_eye_in_hand")


def _expected(path, names, cam):
    with h5py.File(path, "r") as f:
        return np.concatenate([f[f"data/{n}/obs/{cam}_image"][()] for n in names])


def test_ram_cache_matches_file(tmp_path):
    path = str(tmp_path / "d.hdf5")
    write_synthetic_file(path, n_demos=3, length=[20, 25, 30], n_valid=0)
    cache = ImageCache(path, ["demo_0", "demo_2"], CAMS)
    assert cache.offsets.tolist() == [0, 20] and cache.lengths.tolist() == [20, 30]
    for cam in CAMS:
        arr = cache.images[cam]
        assert arr.shape == (50, 84, 84, 3) and arr.dtype == np.uint8
        np.testing.assert_array_equal(arr, _expected(path, ["demo_0", "demo_2"], cam))
        with h5py.File(path, "r") as f:
            np.testing.assert_array_equal(cache.episode(cam, 1), f[f"data/demo_2/obs/{cam}_image"][()])
    assert cache.nbytes == 2 * 50 * 84 * 84 * 3


def test_memmap_cache_keyed_by_hash(tmp_path):
    path = str(tmp_path / "d.hdf5")
    cdir = str(tmp_path / "cache")
    write_synthetic_file(path, n_demos=2, length=20, n_valid=0)
    names = ["demo_0", "demo_1"]
    first = ImageCache(path, names, CAMS, cache_dir=cdir)
    h = sha256_file(path)
    assert sorted(os.listdir(cdir)) == sorted(os.path.basename(p) for p in first.cache_files.values())
    assert all(h[:32] in p for p in first.cache_files.values())
    assert not glob.glob(os.path.join(cdir, "*.tmp"))
    mtime = os.path.getmtime(first.cache_files["agentview"])

    second = ImageCache(path, names, CAMS, cache_dir=cdir)  # reused, not rebuilt
    assert isinstance(second.images["agentview"], np.memmap)
    assert os.path.getmtime(second.cache_files["agentview"]) == mtime
    np.testing.assert_array_equal(second.images["agentview"], _expected(path, names, "agentview"))

    other_split = ImageCache(path, ["demo_1"], CAMS, cache_dir=cdir)
    assert other_split.cache_files["agentview"] != first.cache_files["agentview"]
    assert other_split.images["agentview"].shape[0] == 20

    with h5py.File(path, "a") as f:  # a changed file gets a new cache
        img = f["data/demo_0/obs/agentview_image"][()]
        img[0, 0, 0] = 7
        f["data/demo_0/obs/agentview_image"][...] = img
    third = ImageCache(path, names, CAMS, cache_dir=cdir)
    assert third.cache_files["agentview"] != first.cache_files["agentview"]
    assert third.images["agentview"][0, 0, 0, 0] == 7


def test_stale_cache_file_is_rebuilt(tmp_path):
    path = str(tmp_path / "d.hdf5")
    cdir = str(tmp_path / "cache")
    write_synthetic_file(path, n_demos=1, length=20, n_valid=0)
    c = ImageCache(path, ["demo_0"], ("agentview",), cache_dir=cdir)
    target = c.cache_files["agentview"]
    del c
    np.save(target, np.zeros((3, 2), np.uint8))  # wrong shape under the right name
    c = ImageCache(path, ["demo_0"], ("agentview",), cache_dir=cdir)
    assert c.images["agentview"].shape == (20, 84, 84, 3)
    np.testing.assert_array_equal(c.images["agentview"], _expected(path, ["demo_0"], "agentview"))
