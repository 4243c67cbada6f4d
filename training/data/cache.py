"""Whole-split image cache: every frame of every view in RAM (or a memory map).

Training reads each frame many times (once per window it falls in, every
epoch); reading those from HDF5 would bound the loader. The cache reads every
``obs/<cam>_image`` of the split once into one uint8 array per view, shape
(N_frames_total, H, W, 3), episodes back to back; ``offsets[e]`` is the first
row of episode e (the same offsets the sequence sampler uses).

With ``cache_dir`` the arrays live in ``.npy`` files opened memory-mapped,
named by the HDF5 file's SHA-256, the split's demo names and the view, so a
changed file or another split never reuses a stale cache. A file is written
under a temporary name in the same folder and renamed into place, so a reader
never sees a half-written cache, and two processes building the same cache at
once both end with a complete one. Memory-mapped pages are shared between
DataLoader workers and between runs through the OS page cache.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from typing import Sequence

import h5py
import numpy as np

from clients.hashing import sha256_file

from .reader import check_images


def cache_file_name(file_hash: str, names: Sequence[str], cam: str) -> str:
    names_digest = hashlib.sha256("\n".join(names).encode()).hexdigest()[:16]
    return f"images-{file_hash[:32]}-{names_digest}-{cam}.npy"


class ImageCache:
    def __init__(
        self,
        path: str,
        names: Sequence[str],
        cameras: Sequence[str],
        cache_dir: str | None = None,
        file_hash: str | None = None,
        min_hw: int = 0,
    ):
        self.path = path
        self.names = list(names)
        self.cameras = tuple(cameras)
        self.images: dict[str, np.ndarray] = {}
        self.cache_files: dict[str, str] = {}
        with h5py.File(path, "r") as f:
            self.lengths = np.array([f[f"data/{n}/obs/robot0_eef_pos"].shape[0] for n in self.names], np.int64)
            self.offsets = np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)
            total = int(self.lengths.sum())
            for cam in self.cameras:
                h, w = check_images(f, self.names, cam, min_hw)
                shape = (total, h, w, 3)
                if cache_dir is None:
                    arr = np.empty(shape, dtype=np.uint8)
                    self._fill(f, cam, arr)
                    self.images[cam] = arr
                else:
                    if file_hash is None:
                        file_hash = sha256_file(path)
                    final = os.path.join(cache_dir, cache_file_name(file_hash, self.names, cam))
                    self.images[cam] = self._memmap(f, cam, final, shape)
                    self.cache_files[cam] = final

    def _fill(self, f: h5py.File, cam: str, out: np.ndarray) -> None:
        for name, off, T in zip(self.names, self.offsets, self.lengths):
            f[f"data/{name}/obs/{cam}_image"].read_direct(out, dest_sel=np.s_[int(off) : int(off + T)])

    def _memmap(self, f: h5py.File, cam: str, final: str, shape: tuple) -> np.ndarray:
        if os.path.exists(final):
            arr = np.load(final, mmap_mode="r")
            if arr.shape == shape and arr.dtype == np.uint8:
                return arr
            del arr  # stale or foreign file under our name: rebuild it
        os.makedirs(os.path.dirname(final) or ".", exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=os.path.basename(final) + ".", suffix=".tmp", dir=os.path.dirname(final) or ".")
        os.close(fd)
        try:
            mm = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=shape)
            self._fill(f, cam, mm)
            mm.flush()
            del mm
            os.replace(tmp, final)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return np.load(final, mmap_mode="r")

    def episode(self, cam: str, e: int) -> np.ndarray:
        """The (T, H, W, 3) images of episode e (a view, not a copy)."""
        off, T = int(self.offsets[e]), int(self.lengths[e])
        return self.images[cam][off : off + T]

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in self.images.values()))
