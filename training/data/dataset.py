"""The torch Dataset the training loop reads: windows of images, state, actions
and attention-prior targets, everything precomputed at construction so that
``__getitem__`` is numpy slicing only (no HDF5, no projection maths per frame
beyond the crop mapping and two small Gaussians)."""

from __future__ import annotations

from typing import Sequence

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset, get_worker_info

from clients.hashing import sha256_file

from .cache import ImageCache
from .keyframes import SIM_STOP_THRESHOLD, keyframes, next_keyframe
from .reader import (
    DEFAULT_CAMERAS,
    DemoFileError,
    check_images,
    demo_names,
    read_episode,
)
from .sampler import SequenceSampler
from .stats import compute_stats
from .targets import SIGMA_CELLS, attention_targets, crop_normalised, episode_target_pixels


class DemoDataset(Dataset):
    """Diffusion Policy windows over one demo file.

    Each sample is a dict::

        {"obs": {"images": {cam: float32 (To, 3, crop, crop) in [0, 1]},
                 "state": float32 (To, 10)},
         "action": float32 (horizon, 10),
         "attn_target": {cam: float32 (To, gh, gw)},   # sums to 1 where valid, else 0
         "attn_valid": {cam: float32 (To,)},           # 1.0 / 0.0
         "attn_point": {cam: float32 (To, 2)}}         # the target's (x, y) in the crop's [-1, 1], else 0

    State and action are raw (not normalised); ``stats`` holds the min / max /
    identity statistics of the training split (of the demos read, with
    ``own_stats``) for the model's Normalizer.
    With ``random_crop`` one crop offset is drawn per view per sample and shared
    by its To frames; otherwise the centre crop is used. Images are not
    ImageNet-normalised here (the encoder does that).
    """

    def __init__(
        self,
        path: str,
        split: str | None = "train",
        n_obs_steps: int = 2,
        horizon: int = 16,
        n_action_steps: int = 8,
        crop: int = 76,
        random_crop: bool = True,
        grid_hw: tuple[int, int] = (10, 10),
        cameras: Sequence[str] = DEFAULT_CAMERAS,
        action_mode: str = "absolute",
        seed: int = 0,
        *,
        cache_dir: str | None = None,
        stop_threshold: float = SIM_STOP_THRESHOLD,
        release_rules: bool = True,
        sigma: float = SIGMA_CELLS,
        pos_scale: float | None = None,  # delta actions: None reads the file's (reader.delta_scales)
        rot_scale: float | None = None,
        own_stats: bool = False,
        delta_frame: str = "auto",  # delta actions: the frame they were commanded in (reader.delta_ref_frame)
    ):
        self.path = str(path)
        self.split = split
        self.n_obs_steps = n_obs_steps
        self.horizon = horizon
        self.n_action_steps = n_action_steps
        self.crop = int(crop)
        self.random_crop = random_crop
        self.grid_hw = (int(grid_hw[0]), int(grid_hw[1]))
        self.cameras = tuple(cameras)
        self.action_mode = action_mode
        self.seed = seed
        self.sigma = sigma
        self.dataset_sha256 = sha256_file(self.path)

        with h5py.File(self.path, "r") as f:
            self.names = demo_names(f, split)
            if not self.names:
                raise ValueError(f"{self.path}: split {split!r} has no demos")
            self.episodes = [read_episode(f, n, action_mode, self.cameras, pos_scale, rot_scale, cache_dir=cache_dir,
                                          delta_frame=delta_frame)
                             for n in self.names]
            self.image_hw = {cam: check_images(f, self.names, cam, self.crop) for cam in self.cameras}
            if len(set(self.image_hw.values())) > 1:  # the checkpoint and the bundle carry one size
                raise DemoFileError(f"{self.path}: the cameras' images differ in size ({self.image_hw}); training "
                                    "takes one size for every camera: resize them to one")
            # Normaliser statistics come from the training split (all demos if the file has no masks),
            # so that a validation split is normalised as training saw it; own_stats (training on
            # another split, or on every demo) takes them from the demos read here.
            stats_split = "train" if "mask/train" in f else None
            if own_stats or stats_split == split or (stats_split is None and split in (None, "all")):
                stats_eps = self.episodes
            else:
                stats_eps = [
                    read_episode(f, n, action_mode, self.cameras, pos_scale, rot_scale, cache_dir=cache_dir,
                                 delta_frame=delta_frame)
                    for n in demo_names(f, stats_split)
                ]
        self.stats = compute_stats(stats_eps)

        self.sampler = SequenceSampler([e.length for e in self.episodes], n_obs_steps, horizon, n_action_steps)
        self.state = np.concatenate([e.state for e in self.episodes])
        self.action = np.concatenate([e.action for e in self.episodes])

        self.keyframes: dict[str, np.ndarray] = {}
        next_kf = []
        for e in self.episodes:
            kf = keyframes(e.gripper_cmd, e.joint_vel, stop_threshold, release_rules=release_rules)
            self.keyframes[e.name] = kf
            next_kf.append(next_keyframe(kf, e.length))
        self.next_keyframe = np.concatenate(next_kf)  # episode-local frame indices

        # Projected next-keyframe pixel and in-image validity of every frame, per view.
        self.target_pix: dict[str, np.ndarray] = {}
        self.target_valid: dict[str, np.ndarray] = {}
        for cam in self.cameras:
            pix_parts, valid_parts = [], []
            for e, nk in zip(self.episodes, next_kf):
                if e.has_geometry(cam):
                    pix, valid = episode_target_pixels(e.eef_pos, nk, e.intrinsics[cam], e.extrinsics[cam], self.image_hw[cam])
                else:
                    pix, valid = np.zeros((e.length, 2)), np.zeros(e.length, bool)
                pix_parts.append(pix)
                valid_parts.append(valid)
            self.target_pix[cam] = np.concatenate(pix_parts)
            self.target_valid[cam] = np.concatenate(valid_parts)

        self.cache = ImageCache(self.path, self.names, self.cameras, cache_dir, self.dataset_sha256, self.crop)
        self._rng = np.random.default_rng(seed)
        self._rng_worker_seed: int | None = None

    def __len__(self) -> int:
        return len(self.sampler)

    @property
    def has_attention_targets(self) -> bool:
        """False when no frame of any view has an attention target (no demo has camera
        geometry, or the next keyframe never projects into the image)."""
        return any(bool(v.any()) for v in self.target_valid.values())

    def target_report(self) -> dict:
        """Which attention targets exist, per view: frames with a target, demos with
        camera matrices, where those came from (and why not, where they did not); where
        the end-effector orientation came from; and what the actions were converted from."""
        views = {}
        for cam in self.cameras:
            sources: dict[str, int] = {}
            for e in self.episodes:
                src = e.geometry_source if e.has_geometry(cam) or e.geometry_source.startswith("none") else \
                    "none: no matrices for this camera"
                sources[src] = sources.get(src, 0) + 1
            views[cam] = {"frames": int(self.target_valid[cam].size), "target_frames": int(self.target_valid[cam].sum()),
                          "demos": len(self.episodes), "demos_with_geometry": sum(e.has_geometry(cam) for e in self.episodes),
                          "sources": sources}
        orientation: dict[str, int] = {}
        for e in self.episodes:
            orientation[e.orientation_source] = orientation.get(e.orientation_source, 0) + 1
        actions: dict[str, int] = {}
        for e in self.episodes:
            actions[e.action_source] = actions.get(e.action_source, 0) + 1
        return {"views": views, "orientation": orientation, "actions": actions}


    def _generator(self) -> np.random.Generator:
        # A forked DataLoader worker inherits this object's generator; re-seed it from
        # the worker's seed (different per worker and per epoch) and ours.
        info = get_worker_info()
        if info is not None and self._rng_worker_seed != info.seed:
            self._rng = np.random.default_rng([self.seed, info.seed])
            self._rng_worker_seed = info.seed
        return self._rng

    def crop_offsets(self) -> dict[str, tuple[int, int]]:
        """(top, left) per view for the next sample: random, or the centre crop."""
        out = {}
        for cam in self.cameras:
            h, w = self.image_hw[cam]
            if self.random_crop:
                rng = self._generator()
                out[cam] = (int(rng.integers(0, h - self.crop + 1)), int(rng.integers(0, w - self.crop + 1)))
            else:
                out[cam] = ((h - self.crop) // 2, (w - self.crop) // 2)
        return out

    def get_item(self, index: int, offsets: dict[str, tuple[int, int]] | None = None) -> dict:
        """Sample ``index`` with the given per-view crop offsets (drawn as in training if None)."""
        if offsets is None:
            offsets = self.crop_offsets()
        obs_idx, act_idx = self.sampler.frames(index)
        c = self.crop
        images, targets, valids, points = {}, {}, {}, {}
        for cam in self.cameras:
            top, left = offsets[cam]
            src = self.cache.images[cam]
            patch = np.stack([src[i, top : top + c, left : left + c] for i in obs_idx])
            # numpy, not torch, for the uint8 -> float conversion: torch's per-op overhead
            # on small tensors (its intra-op thread pool) costs ~100x more here.
            img = np.empty((len(obs_idx), 3, c, c), dtype=np.float32)
            np.divide(patch.transpose(0, 3, 1, 2), np.float32(255.0), out=img)
            images[cam] = torch.from_numpy(img)
            heat, valid = attention_targets(
                self.target_pix[cam][obs_idx], self.target_valid[cam][obs_idx], (top, left), c, self.grid_hw, self.sigma
            )
            targets[cam] = torch.from_numpy(heat)
            valids[cam] = torch.from_numpy(valid.astype(np.float32))
            point = crop_normalised(self.target_pix[cam][obs_idx], (top, left), c)
            points[cam] = torch.from_numpy(np.where(valid[:, None], point, 0.0).astype(np.float32))
        return {
            "obs": {"images": images, "state": torch.from_numpy(self.state[obs_idx])},
            "action": torch.from_numpy(self.action[act_idx]),
            "attn_target": targets,
            "attn_valid": valids,
            "attn_point": points,
        }

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self):
            raise IndexError(index)
        return self.get_item(index)


def describe_target_report(report: dict) -> list[str]:
    """The report as lines for a person (training prints them at the start)."""
    lines = []
    for cam, v in report["views"].items():
        share = v["target_frames"] / max(v["frames"], 1)
        src = "; ".join(f"{k} ({n} demos)" for k, n in v["sources"].items())
        lines.append(f"attention targets, {cam}: {v['target_frames']:,} of {v['frames']:,} frames ({share:.0%}) in "
                     f"{v['demos_with_geometry']}/{v['demos']} demos with camera matrices: {src}")
    for src, n in report["orientation"].items():
        lines.append(f"end-effector orientation ({n} demos): {src}")
    for src, n in report.get("actions", {}).items():
        lines.append(f"actions ({n} demos): {src}")
    return lines
