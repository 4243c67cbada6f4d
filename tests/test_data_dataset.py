import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from training.data.dataset import DemoDataset
from training.data.keyframes import keyframes, next_keyframe
from training.data.reader import read_episodes
from training.data.stats import compute_stats
from training.data.synthetic import write_synthetic_file

CAMS = ("agentview", "robot0_eye_in_hand")


@pytest.fixture(scope="module")
def coords_file(tmp_path_factory):
    # pixels encode (row, column, frame): a crop's offset and frame can be read back
    path = str(tmp_path_factory.mktemp("ds") / "coords.hdf5")
    write_synthetic_file(path, n_demos=4, length=[30, 24, 40, 26], n_valid=1, image_mode="coords", seed=1)
    return path


def _decode(img):
    """(To, 3, c, c) float image -> per frame (top, left, frame) from its top-left pixel."""
    px = np.rint(img[:, :, 0, 0].numpy() * 255).astype(int)
    return px[:, 0], px[:, 1], px[:, 2]


def test_sample_layout_and_values(coords_file):
    ds = DemoDataset(coords_file, random_crop=False)
    assert ds.names == ["demo_0", "demo_1", "demo_2"]
    assert len(ds) == (30 - 7) + (24 - 7) + (40 - 7)
    s = ds[0]
    for cam in CAMS:
        img = s["obs"]["images"][cam]
        assert img.shape == (2, 3, 76, 76) and img.dtype == torch.float32
        assert 0.0 <= float(img.min()) and float(img.max()) <= 1.0
        assert s["attn_target"][cam].shape == (2, 10, 10) and s["attn_target"][cam].dtype == torch.float32
        assert s["attn_valid"][cam].shape == (2,) and s["attn_valid"][cam].dtype == torch.float32
    assert s["obs"]["state"].shape == (2, 10) and s["action"].shape == (16, 10)

    eps = read_episodes(coords_file, split="train")
    with h5py.File(coords_file, "r") as f:
        acts = f["data/demo_1/actions"][()]
    # sample 23 is the first window of demo_1: t = 0, obs frames (0, 0), actions 0, 0, 1, ... 14
    s = ds[23]
    np.testing.assert_allclose(s["obs"]["state"].numpy(), eps[1].state[[0, 0]])
    np.testing.assert_allclose(s["action"].numpy(), acts[[0] + list(range(15))], atol=1e-6)
    # last window of demo_1: t = 24 - 8 = 16, actions 15 .. 23 then the last one repeated
    s = ds[23 + 16]
    np.testing.assert_allclose(s["obs"]["state"].numpy(), eps[1].state[[15, 16]])
    np.testing.assert_allclose(s["action"].numpy(), acts[list(range(15, 24)) + [23] * 7], atol=1e-6)
    for cam in CAMS:
        top, left, frame = _decode(s["obs"]["images"][cam])
        assert top.tolist() == [4, 4] and left.tolist() == [4, 4]  # centre crop of 84 -> 76
        expected = np.array([15, 16]) if cam == "agentview" else 255 - np.array([15, 16])
        assert frame.tolist() == expected.tolist()
    # the whole crop, not just its corner
    with h5py.File(coords_file, "r") as f:
        raw = f["data/demo_1/obs/agentview_image"][15, 4:80, 4:80]
    np.testing.assert_array_equal(np.rint(s["obs"]["images"]["agentview"][0].numpy() * 255).transpose(1, 2, 0), raw)


def test_random_crop_shared_across_frames_and_targets_follow_it(coords_file):
    ds = DemoDataset(coords_file, grid_hw=(19, 19), seed=5)
    eps = read_episodes(coords_file, split="train")
    offsets, n_valid = set(), 0
    for i in range(0, len(ds), 3):
        s = ds[i]
        e = int(ds.sampler.episode[i])
        obs_local, _ = ds.sampler.local_frames(i)
        ep = eps[e]
        nk = next_keyframe(keyframes(ep.gripper_cmd, ep.joint_vel), ep.length)
        for cam in CAMS:
            top, left, _ = _decode(s["obs"]["images"][cam])
            assert top[0] == top[1] and left[0] == left[1]  # one offset for the To frames
            assert 0 <= top[0] <= 8 and 0 <= left[0] <= 8
            offsets.add((cam, int(top[0]), int(left[0])))
            for k, t in enumerate(obs_local):
                # independent projection of the next keyframe's eef position with frame t's camera
                X = np.r_[ep.eef_pos[nk[t]], 1.0]
                p = ep.intrinsics[cam] @ (ep.extrinsics[cam][t] @ X)[:3]
                col, row = p[0] / p[2], p[1] / p[2]
                in_crop = p[2] > 0 and -0.5 <= col - left[0] < 75.5 and -0.5 <= row - top[0] < 75.5
                assert bool(s["attn_valid"][cam][k]) == in_crop
                heat = s["attn_target"][cam][k].numpy()
                if in_crop:
                    n_valid += 1
                    assert heat.sum() == pytest.approx(1.0, abs=1e-5)
                    gx = (col - left[0] + 0.5) * 19 / 76 - 0.5
                    gy = (row - top[0] + 0.5) * 19 / 76 - 0.5
                    r, c = np.unravel_index(heat.argmax(), heat.shape)
                    assert abs(r - np.clip(gy, 0, 18)) <= 0.5 + 1e-6 and abs(c - np.clip(gx, 0, 18)) <= 0.5 + 1e-6
                    # the same point in the crop's [-1, 1] coordinates (where the crop baseline cuts)
                    expect = [(col - left[0] + 0.5) * 2 / 76 - 1, (row - top[0] + 0.5) * 2 / 76 - 1]
                    np.testing.assert_allclose(s["attn_point"][cam][k].numpy(), expect, atol=1e-5)
                else:
                    assert heat.sum() == 0 and not s["attn_point"][cam][k].any()
    assert len(offsets) > 10 and n_valid > 20


def test_seeding_is_reproducible(coords_file):
    def offsets(seed):
        ds = DemoDataset(coords_file, seed=seed)
        return [_decode(ds[i]["obs"]["images"]["agentview"])[0][0] for i in range(20)]

    assert offsets(3) == offsets(3)
    assert offsets(3) != offsets(4)


@pytest.mark.parametrize("workers", [0, 2])
def test_dataloader_default_collate(coords_file, workers):
    ds = DemoDataset(coords_file, seed=0)
    torch.manual_seed(0)
    loader = DataLoader(ds, batch_size=8, shuffle=False, num_workers=workers)
    batches = list(loader)
    assert sum(b["action"].shape[0] for b in batches) == len(ds)
    b = batches[0]
    assert b["obs"]["images"]["agentview"].shape == (8, 2, 3, 76, 76)
    assert b["obs"]["state"].shape == (8, 2, 10) and b["action"].shape == (8, 16, 10)
    assert b["attn_target"]["robot0_eye_in_hand"].shape == (8, 2, 10, 10)
    assert b["attn_valid"]["agentview"].shape == (8, 2)
    if workers == 2:
        # batches 0 and 1 come from different workers: their crops must not repeat each other
        tops = [np.rint(bb["obs"]["images"]["agentview"][:, 0, 0, 0, 0].numpy() * 255) for bb in batches[:2]]
        assert not np.array_equal(tops[0], tops[1])


def test_valid_split_uses_training_stats(coords_file):
    valid = DemoDataset(coords_file, split="valid")
    assert valid.names == ["demo_3"] and len(valid) == 26 - 7
    expected = compute_stats(read_episodes(coords_file, split="train"))
    for key in ("state", "action"):
        for field in ("min", "max", "identity"):
            np.testing.assert_array_equal(valid.stats[key][field], expected[key][field])


@pytest.mark.slow  # over a second: out of the fast subset
def test_robomimic_delta_file_has_no_targets(tmp_path):
    ours, mimic = str(tmp_path / "ours.hdf5"), str(tmp_path / "mimic.hdf5")
    write_synthetic_file(ours, n_demos=2, length=24, n_valid=0, seed=2)
    write_synthetic_file(mimic, n_demos=2, length=24, n_valid=0, seed=2, robomimic=True, masks=False)
    with pytest.raises(ValueError, match="mask/train"):
        DemoDataset(mimic)
    ds = DemoDataset(mimic, split=None, action_mode="delta", random_crop=False)
    ref = DemoDataset(ours, split=None, random_crop=False)
    assert not ds.has_attention_targets and ref.has_attention_targets
    for i in (0, 5, len(ds) - 1):
        s, r = ds[i], ref[i]
        np.testing.assert_allclose(s["action"].numpy(), r["action"].numpy(), atol=1e-5)
        for cam in CAMS:
            assert s["attn_valid"][cam].sum() == 0 and s["attn_target"][cam].sum() == 0
            torch.testing.assert_close(s["obs"]["images"][cam], r["obs"]["images"][cam])


def test_hash_and_cache_dir(coords_file, tmp_path):
    # the cache's speed is benchmarks/train_throughput.py's business; here, that it is used
    # and serves what the file holds
    import hashlib

    ds = DemoDataset(coords_file, cache_dir=str(tmp_path / "c"))
    with open(coords_file, "rb") as f:
        assert ds.dataset_sha256 == hashlib.sha256(f.read()).hexdigest()
    assert isinstance(ds.cache.images["agentview"], np.memmap)
    plain = DemoDataset(coords_file)
    for i in (0, len(ds) // 2, len(ds) - 1):
        for cam in CAMS:
            torch.testing.assert_close(ds[i]["obs"]["images"][cam], plain[i]["obs"]["images"][cam])


def test_image_errors_name_the_key(tmp_path):
    path = str(tmp_path / "bad.hdf5")
    write_synthetic_file(path, n_demos=2, length=20, n_valid=0)
    with pytest.raises(ValueError, match="smaller than the crop 90"):
        DemoDataset(path, crop=90)
    with h5py.File(path, "a") as f:
        img = f["data/demo_1/obs/agentview_image"][()]
        del f["data/demo_1/obs/agentview_image"]
        f["data/demo_1/obs/agentview_image"] = img.astype(np.float32)
    with pytest.raises(ValueError, match="'/data/demo_1/obs/agentview_image' has dtype float32, expected uint8"):
        DemoDataset(path)
    with h5py.File(path, "a") as f:
        del f["data/demo_1/obs/agentview_image"]
    with pytest.raises(ValueError, match="missing key '/data/demo_1/obs/agentview_image'"):
        DemoDataset(path)
    # one camera at another size than the other: the checkpoint and the bundle carry one size
    write_synthetic_file(path, n_demos=2, length=20, n_valid=0)
    with h5py.File(path, "a") as f:
        for name in ("demo_0", "demo_1"):
            img = f[f"data/{name}/obs/robot0_eye_in_hand_image"][()]
            del f[f"data/{name}/obs/robot0_eye_in_hand_image"]
            f[f"data/{name}/obs/robot0_eye_in_hand_image"] = np.pad(img, ((0, 0), (0, 8), (0, 8), (0, 0)))
    with pytest.raises(ValueError, match="the cameras' images differ in size"):
        DemoDataset(path)
