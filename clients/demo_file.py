"""The one writer of the project's demonstration HDF5 layout (docs/architecture.md,
"Demonstration file"): ``focuspool-collect`` (scripted experts in robosuite) and
``focuspool-xarm record`` (a person guiding or driving the arm, real or simulated)
both write through :class:`DemoWriter`, and ``training.data.reader`` reads either.

Crash safety: the file is written as ``<out>.partial`` and renamed to ``<out>``
only by :meth:`DemoWriter.finish`, so an interrupted recording never leaves a file
that looks whole. A demo counts once its ``complete`` attribute (written and
flushed after everything else) is set; reopening with ``resume=True`` drops any
demo without it. Needs h5py (the client package's ``sim`` or ``xarm`` extra).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Iterable

import numpy as np

#: demo attribute written last: the demo is fully on disk
COMPLETE_ATTR = "complete"
#: ``data`` attribute of a partial file: first seed not yet tried
NEXT_SEED_ATTR = "next_seed"
VALID_FRACTION = 0.1
IMAGE_COMPRESSION = dict(compression="gzip", compression_opts=4)


class ResumeError(ValueError):
    """A ``.partial`` file that cannot be resumed: cut off, or collected with other settings."""


def check_destination(out: Path, *, resume: bool, overwrite: bool, extend: bool = False) -> None:
    """Refuse, before anything is opened, a recording that would replace a finished file
    or mix with an interrupted one the user did not name."""
    partial = out.with_name(out.name + ".partial")
    if extend and not out.exists() and not partial.exists():
        raise FileNotFoundError(f"--extend: {out} does not exist; record it first (without --extend)")
    if out.exists() and not (overwrite or extend):
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it or --extend to add demos to it")
    if partial.exists() and not (resume or overwrite or extend):
        raise FileExistsError(
            f"{partial} is left from an interrupted run; pass --resume to continue it or --overwrite to start over"
        )


class DemoWriter:
    """Appends demos to ``<out>.partial`` and publishes the finished file.

    ``extend=True`` goes on from the finished ``<out>`` itself: a copy becomes the
    ``.partial`` file (the finished one stays until the longer file replaces it), its demos
    count as complete, and the recording continues with the seeds after its last one.
    ``finish`` then draws the train/valid split again over all demos. An extension that
    was interrupted resumes from its ``.partial`` like any other recording."""

    #: ``env_args["focuspool"]`` keys that must agree before a partial file is resumed
    #: (``wrist_camera``: the XArm7 twin's wrist-camera mount)
    MATCH_KEYS: tuple[str, ...] = ("task", "robot", "image_size", "fast_render", "horizon", "wrist_camera")

    def __init__(self, out: str | Path, env_args: dict, *, resume: bool, match_keys: Iterable[str] | None = None,
                 extend: bool = False):
        import h5py

        out = Path(out)
        self.out = out
        self.partial = out.with_name(out.name + ".partial")
        copied = extend and not self.partial.exists()
        if copied:
            self._reopen_finished()
        if (resume or extend) and self.partial.exists():
            try:
                self.f = h5py.File(self.partial, "a")
            except OSError as e:
                raise ResumeError(
                    f"cannot reopen {self.partial} to resume ({e}); it was probably cut off while "
                    "being written. Delete it (or run without --resume) to start over."
                ) from None
            self.data = self.f.require_group("data")
            try:
                self._check_settings(env_args, self.MATCH_KEYS if match_keys is None else tuple(match_keys))
            except ResumeError:
                if copied:  # the copy made for this refused extension is not an interrupted recording
                    self.f.close()
                    self.partial.unlink()
                raise
            self._drop_incomplete()
        else:
            self.f = h5py.File(self.partial, "w")
            self.data = self.f.create_group("data")
            self.data.attrs["env_args"] = json.dumps(env_args)
            self.data.attrs["total"] = 0
            self.f.flush()

    def _check_settings(self, env_args: dict, keys: tuple[str, ...]) -> None:
        stored = json.loads(self.data.attrs.get("env_args", "{}")).get("focuspool", {})
        wanted = env_args["focuspool"]
        for key in keys:
            if stored.get(key) != wanted.get(key):
                raise ResumeError(
                    f"{self.partial} was collected with {key}={stored.get(key)!r}, "
                    f"this run asks for {wanted.get(key)!r}"
                )

    def _reopen_finished(self) -> None:
        """The finished file as a ``.partial`` one: demos marked complete, the split dropped,
        the next seed after the last one tried. Copied under a temporary name first, so a
        copy cut off half-way is never taken for a partial recording."""
        import h5py

        tmp = self.partial.with_name(self.partial.name + ".copying")
        shutil.copyfile(self.out, tmp)
        with h5py.File(tmp, "a") as f:
            data = f["data"]
            for name in data:
                data[name].attrs[COMPLETE_ATTR] = True
            if "mask" in f:
                del f["mask"]
            seeds = [int(data[name].attrs["seed"]) for name in data]
            data.attrs[NEXT_SEED_ATTR] = max(seeds, default=-1) + 1
        os.replace(tmp, self.partial)

    def _drop_incomplete(self) -> None:
        names = sorted(self.data.keys(), key=lambda n: int(n.split("_")[1]))
        keep = [n for n in names if self.data[n].attrs.get(COMPLETE_ATTR, False)]
        for n in names:
            if n not in keep:
                del self.data[n]
        for i, n in enumerate(keep):  # keep the names contiguous: demo_0 .. demo_{n-1}
            if n != f"demo_{i}":
                self.data.move(n, f"demo_{i}")
        self.data.attrs["total"] = int(sum(self.data[n].attrs["num_samples"] for n in self.demo_names()))
        self.f.flush()

    def demo_names(self) -> list[str]:
        return sorted(self.data.keys(), key=lambda n: int(n.split("_")[1]))

    @property
    def count(self) -> int:
        return len(self.data)

    def seeds(self) -> list[int]:
        return [int(self.data[n].attrs["seed"]) for n in self.demo_names()]

    @property
    def next_seed(self) -> int | None:
        value = self.data.attrs.get(NEXT_SEED_ATTR)
        return None if value is None else int(value)

    def note_seed(self, next_seed: int) -> None:
        self.data.attrs[NEXT_SEED_ATTR] = int(next_seed)

    def append(self, ep: dict) -> str:
        name = f"demo_{self.count}"
        g = self.data.create_group(name)
        obs = g.create_group("obs")
        for key, value in ep["obs"].items():
            if value.dtype == np.uint8 and value.ndim == 4:
                obs.create_dataset(key, data=value, chunks=(1, *value.shape[1:]), **IMAGE_COMPRESSION)
            else:
                obs.create_dataset(key, data=value.astype(np.float64))
        # Each image also carries its camera's intrinsics, which survive where the
        # extrinsics (and so the camera/ group) are unknown.
        for cam, K in ep.get("intrinsics", {}).items():
            if f"{cam}_image" in obs:
                obs[f"{cam}_image"].attrs["intrinsics"] = np.asarray(K, dtype=np.float64)
        g.create_dataset("actions", data=ep["actions"].astype(np.float64))
        g.create_dataset("states", data=ep["states"].astype(np.float64))
        g.create_dataset("rewards", data=ep["rewards"].astype(np.float64))
        g.create_dataset("dones", data=ep["dones"].astype(np.int64))
        if "timestamps" in ep:  # recordings from an arm: when each tick was observed (Unix s)
            g.create_dataset("timestamps", data=np.asarray(ep["timestamps"], dtype=np.float64))
        # No camera geometry (a real camera without calibration): no camera/ group,
        # which the reader takes as "no attention targets" rather than an error.
        cams = g.create_group("camera") if ep["extrinsics"] else None
        for cam, E in ep["extrinsics"].items():
            c = cams.create_group(cam)
            c.create_dataset("intrinsics", data=np.asarray(ep["intrinsics"][cam], dtype=np.float64))
            c.create_dataset("extrinsics", data=E.astype(np.float64))
        if ep.get("model_file"):
            # where robomimic keeps it; an attribute is limited to 64 KiB in the default
            # HDF5 file format, so a larger scene goes into a dataset of the same name
            xml = ep["model_file"]
            if len(xml.encode()) < 60_000:
                g.attrs["model_file"] = xml
            else:
                g.create_dataset("model_file", data=xml)
        g.attrs["num_samples"] = int(len(ep["actions"]))
        g.attrs["seed"] = int(ep["seed"])
        self.data.attrs["total"] = int(self.data.attrs["total"]) + int(len(ep["actions"]))
        self.f.flush()
        g.attrs[COMPLETE_ATTR] = True  # last: the demo is fully on disk
        self.f.flush()
        return name

    def finish(self, split_seed: int) -> None:
        """Write the train/valid masks, drop bookkeeping, close and rename."""
        names = self.demo_names()
        order = np.random.default_rng(split_seed).permutation(len(names))
        n_valid = 0 if len(names) < 2 else max(1, int(round(VALID_FRACTION * len(names))))
        valid = sorted((names[i] for i in order[:n_valid]), key=lambda n: int(n.split("_")[1]))
        train = [n for n in names if n not in valid]
        if "mask" in self.f:
            del self.f["mask"]
        mask = self.f.create_group("mask")
        mask.create_dataset("train", data=np.array([n.encode() for n in train], dtype="S"))
        mask.create_dataset("valid", data=np.array([n.encode() for n in valid], dtype="S"))
        for n in names:
            if COMPLETE_ATTR in self.data[n].attrs:
                del self.data[n].attrs[COMPLETE_ATTR]
        if NEXT_SEED_ATTR in self.data.attrs:
            del self.data.attrs[NEXT_SEED_ATTR]
        self.data.attrs["total"] = int(sum(self.data[n].attrs["num_samples"] for n in names))
        self.f.flush()
        self.f.close()
        os.replace(self.partial, self.out)

    def close(self) -> None:
        try:
            self.f.close()
        except Exception:
            pass
