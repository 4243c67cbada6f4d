"""Attention pictures: a view with the pooling attention laid over the crop it read."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np


def _colormap(values: np.ndarray) -> np.ndarray:
    """values in [0, 1] -> RGB uint8, a dark-blue -> red -> yellow ramp."""
    v = np.clip(values, 0.0, 1.0)[..., None]
    stops = np.array([[0, 0, 64], [200, 0, 0], [255, 230, 0]], dtype=np.float32)
    low = stops[0] + (stops[1] - stops[0]) * np.clip(v * 2, 0, 1)
    high = stops[1] + (stops[2] - stops[1]) * np.clip(v * 2 - 1, 0, 1)
    return np.where(v < 0.5, low, high).astype(np.uint8)


def overlay_attention(
    image: np.ndarray, attention: np.ndarray, crop_offset: tuple[int, int], crop: int, alpha: float = 0.55
) -> np.ndarray:
    """Blend the (h, w) attention map, stretched nearest-neighbour over the crop window,
    onto an (H, W, 3) uint8 image. The map is scaled by its maximum so a peaked and a
    flat map are both visible; the crop outline shows what the encoder saw."""
    out = image.astype(np.float32).copy()
    top, left = crop_offset
    gh, gw = attention.shape
    rows = np.minimum((np.arange(crop) * gh) // crop, gh - 1)
    cols = np.minimum((np.arange(crop) * gw) // crop, gw - 1)
    heat = attention[np.ix_(rows, cols)]
    heat = heat / max(float(heat.max()), 1e-12)
    window = out[top : top + crop, left : left + crop]
    window[:] = (1 - alpha * heat[..., None]) * window + alpha * heat[..., None] * _colormap(heat)
    out[top, left : left + crop] = out[top + crop - 1, left : left + crop] = 255
    out[top : top + crop, left] = out[top : top + crop, left + crop - 1] = 255
    return out.astype(np.uint8)


def upscale(image: np.ndarray, factor: int) -> np.ndarray:
    return image.repeat(factor, axis=0).repeat(factor, axis=1)


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: int = 10) -> Path:
    """MP4 when the path ends in .mp4 and an ffmpeg plugin is installed, GIF otherwise."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".mp4":
        try:
            imageio.mimwrite(path, list(frames), fps=fps, macro_block_size=1)
            return path
        except Exception:  # no ffmpeg backend: fall back to GIF beside it
            path = path.with_suffix(".gif")
    imageio.mimwrite(path, list(frames), duration=1.0 / fps, loop=0)
    return path


def attention_frame(images: dict[str, np.ndarray], attention: dict[str, np.ndarray],
                    crop_hw: dict[str, tuple[int, int]], cameras: Sequence[str], scale: int = 3) -> np.ndarray:
    """The cameras side by side, each with its attention (when there is one) drawn over
    the centre crop the encoder read, upscaled ``scale`` times."""
    from clients.layout import crop_origin

    panels = []
    for cam in cameras:
        img = images[cam]
        if cam in attention and cam in crop_hw:
            crop = crop_hw[cam]
            img = overlay_attention(img, np.asarray(attention[cam]), crop_origin(img.shape[:2], crop), int(crop[0]))
        panels.append(upscale(img, scale))
    return np.concatenate(panels, axis=1)
