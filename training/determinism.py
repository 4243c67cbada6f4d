"""What makes a resumed training run identical to an uninterrupted one: the data order and
crop offsets derived from (seed, epoch, position) rather than from a stateful RNG, and the
torch / numpy / Python RNG states saved with each checkpoint."""

from __future__ import annotations

import json
import random
from typing import Any, Iterator

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from .data.dataset import DemoDataset


class SeededWindows(Dataset):
    """Crop offsets derived from (seed, epoch, position) instead of a stateful RNG, so a
    resumed run sees exactly the samples and augmentations an uninterrupted one would,
    whatever the number of loader workers."""

    def __init__(self, base: DemoDataset, seed: int) -> None:
        self.base, self.seed = base, seed

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key: tuple[int, int, int]) -> dict:
        epoch, position, index = key
        rng = np.random.default_rng([self.seed, epoch, position])
        offsets = {}
        for cam in self.base.cameras:
            h, w = self.base.image_hw[cam]
            offsets[cam] = (int(rng.integers(0, h - self.base.crop + 1)), int(rng.integers(0, w - self.base.crop + 1)))
        return self.base.get_item(index, offsets)


class EpochOrder(Sampler):
    """A permutation per epoch from (seed, epoch); this rank's share of it, starting at
    ``start`` batches in (to resume mid-epoch)."""

    def __init__(self, n: int, batch_size: int, seed: int, rank: int = 0, world: int = 1) -> None:
        self.n, self.batch_size, self.seed, self.rank, self.world = n, batch_size, seed, rank, world
        self.epoch, self.start = 0, 0

    def batches_per_epoch(self) -> int:
        return self.n // (self.batch_size * self.world)

    def __len__(self) -> int:
        return (self.batches_per_epoch() - self.start) * self.batch_size

    def __iter__(self) -> Iterator[tuple[int, int, int]]:
        order = np.random.default_rng([self.seed, self.epoch]).permutation(self.n)
        per_rank = self.batches_per_epoch() * self.batch_size
        mine = order[self.rank * per_rank : (self.rank + 1) * per_rank]
        for pos in range(self.start * self.batch_size, per_rank):
            yield (self.epoch, self.rank * per_rank + pos, int(mine[pos]))


def rng_state(device: torch.device) -> dict[str, Any]:
    state = {
        "torch": torch.get_rng_state(),
        "numpy": torch.from_numpy(np.frombuffer(json.dumps(_np_state()).encode(), dtype=np.uint8).copy()),
        "python": torch.from_numpy(np.frombuffer(json.dumps(random.getstate()).encode(), dtype=np.uint8).copy()),
    }
    if device.type == "cuda":  # noise, timesteps and the prior's keep-mask are drawn there
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _np_state() -> list:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return [name, keys.tolist(), int(pos), int(has_gauss), float(cached)]


def set_rng_state(state: dict[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)
    name, keys, pos, has_gauss, cached = json.loads(bytes(state["numpy"].numpy()).decode())
    np.random.set_state((name, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))
    py = json.loads(bytes(state["python"].numpy()).decode())
    random.setstate((py[0], tuple(py[1]), py[2]))


def seed_all(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)
