"""Demonstration data: reader, sequence sampler, normaliser statistics, image
cache, keyframes, attention-prior targets and the torch Dataset (docs/data.md).

``training.data.inspect`` (matplotlib) and ``training.data.synthetic`` (test
files) are not imported here.
"""

from .cache import ImageCache
from .dataset import DemoDataset
from .keyframes import keyframe_reasons, keyframes, next_keyframe
from .reader import (
    DEFAULT_CAMERAS,
    DemoFileError,
    Episode,
    delta_to_absolute,
    demo_names,
    policy_state,
    read_episode,
    read_episodes,
)
from .sampler import SequenceSampler
from .stats import compute_stats, stats_to_lists
from .targets import attention_targets, episode_target_pixels, project_points, stage_grid

__all__ = [
    "DEFAULT_CAMERAS",
    "DemoDataset",
    "DemoFileError",
    "Episode",
    "ImageCache",
    "SequenceSampler",
    "attention_targets",
    "compute_stats",
    "delta_to_absolute",
    "demo_names",
    "episode_target_pixels",
    "keyframe_reasons",
    "keyframes",
    "next_keyframe",
    "policy_state",
    "project_points",
    "read_episode",
    "read_episodes",
    "stage_grid",
    "stats_to_lists",
]
