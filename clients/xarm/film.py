"""An episode's frames as the policy saw them, with its attention drawn over the crop
it read (``focuspool-xarm run --videos``): one GIF per episode, for finding out why
an episode failed."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..policy import PolicySpec
from .robot import XArmRobot


class EpisodeFilm:
    """``on_tick`` for ``run_policy``: keeps every tick's camera frames (at most
    ``max_frames``) and the attention of the chunk in use."""

    def __init__(self, robot: XArmRobot, spec: PolicySpec, max_frames: int = 1200):
        self.robot, self.spec, self.max_frames = robot, spec, max_frames
        self.frames: list[np.ndarray] = []

    def __call__(self, ex) -> None:
        from ..sim.video import attention_frame

        if len(self.frames) >= self.max_frames or not self.robot.last_frames:
            return
        images = {role: f.image for role, f in self.robot.last_frames.items()}
        attention = ex.last_chunk.attention if ex.last_chunk is not None else {}
        self.frames.append(attention_frame(images, attention, dict(self.spec.crop_hw), tuple(self.spec.cameras)))

    def write(self, path: Path) -> Path | None:
        from ..sim.video import write_video

        return write_video(self.frames, path) if self.frames else None
