"""Demonstrations of the simulated xArm7 recorded through ``focuspool-xarm record``'s
own path: the scripted expert drives the twin (``clients.xarm.sim``) through the
safety layer and the servo streamer at the control rate, in the arm's base frame,
and every tick is stored by ``clients.xarm.record`` as a recording of the real arm
would be. A policy trained on the file therefore sees what ``focuspool-xarm run``
gives it: base-frame poses, the control rate's spacing and safe targets as actions.

    focuspool-collect --through xarm --task lift --episodes 100 --out data/lift_xarm7.hdf5

The expert plans in robosuite's world (it reads the scene's object poses); its
targets are turned into the base frame by ``clients.frames`` before they reach the
safety layer. Only episodes that succeed are kept; the file is published at the end
(``DemoWriter``), and ``--resume`` goes on from an interrupted run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from clients.demo_file import DemoWriter, check_destination
from clients.layout import CAMERAS

#: the recording's control rate (Hz): the expert's per-step motion was tuned for 20 Hz
#: simulator steps, so at 10 Hz a carrot step of 2 cm is 0.2 m/s, inside the safety
#: layer's 0.25 m/s, and the twin's servo stream interpolates between ticks
RATE_HZ = 10.0
#: ``env_args["focuspool"]`` keys a resumed recording must share
MATCH_KEYS = ("task", "robot", "backend", "frame", "image_size", "rate_hz", "cameras", "wrist_camera")


class ExpertDriver:
    """A record driver (``done`` / ``action()``) backed by the task's scripted expert,
    stepping it once per control tick on the simulator's thread."""

    def __init__(self, backend, seed: int):
        from training.sim.experts import make_expert

        self.backend = backend
        self.expert = backend.run_in_sim(make_expert, backend.env, int(seed))

    @property
    def done(self) -> bool:
        return bool(self.backend.success)

    def action(self) -> np.ndarray:
        world = self.backend.run_in_sim(self.expert.act, self.backend.world_observation())
        return self.backend.base.action10_to_child(world)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rate", type=float, default=RATE_HZ,
                   help=f"--through xarm: control rate of the recording in Hz (default {RATE_HZ:g})")
    p.add_argument("--max-seconds", type=float, default=30.0,
                   help="--through xarm: longest episode in seconds of wall time (default 30)")


def collect_through_xarm(args) -> int:
    """The ``--through xarm`` collection (arguments as ``focuspool-collect`` parses them)."""
    from clients.sim.env import canonical_robot, canonical_task
    from clients.xarm.cli import load_limits
    from clients.xarm.record import drive_episode, recording_env_args
    from clients.xarm.sim import SimXArmBackend

    task = canonical_task(args.task)
    if canonical_robot(args.robot) != "XArm7":
        raise ValueError("--through xarm records the xArm7 twin; pass --robot XArm7")
    if args.workers > 1:
        print("focuspool-collect: --through xarm runs one twin in real time; --workers is ignored", file=sys.stderr)
    out = Path(args.out)
    check_destination(out, resume=args.resume, overwrite=args.overwrite, extend=args.extend)
    out.parent.mkdir(parents=True, exist_ok=True)
    limits = load_limits("sim", None, [])
    backend = SimXArmBackend(task=task, image_size=args.image_size, seed=args.seed_start, horizon=args.horizon)
    backend.connect()
    try:
        env_args = recording_env_args(backend, CAMERAS, args.image_size, args.rate, backend.env.env_args())
        env_args["focuspool"]["recorded_by"] = "focuspool-collect --through xarm (scripted expert)"
        writer = DemoWriter(out, env_args, resume=args.resume, match_keys=MATCH_KEYS, extend=args.extend)
        return _episodes(args, backend, limits, writer, drive_episode)
    finally:
        backend.close()


def _episodes(args, backend, limits, writer: DemoWriter, drive_episode) -> int:
    cameras = backend.cameras()
    seed = max([args.seed_start, *[s + 1 for s in writer.seeds()],
                *([writer.next_seed] if writer.next_seed is not None else [])])
    max_attempts = args.max_attempts or max(2 * args.episodes, args.episodes + 20)
    attempts = failures = 0
    bar = tqdm(total=args.episodes, initial=writer.count, desc=f"{backend.task}/xarm7-sim", unit="demo",
               dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        while writer.count < args.episodes and attempts < max_attempts:
            backend.reset(seed)
            backend.enable()
            try:
                buf = drive_episode(backend, cameras, limits, ExpertDriver(backend, seed), args.rate,
                                    max_s=args.max_seconds, warn=lambda m: None)
            except RuntimeError as exc:  # the watchdog stopped the twin (a stall): this seed is lost, not the run
                tqdm.write(f"seed {seed}: {exc}", file=sys.stderr)
                buf = None
            attempts += 1
            if buf is not None and backend.success and len(buf) >= 2:
                writer.append(buf.demo(seed))
                bar.update(1)
            else:
                failures += 1
                if args.verbose:
                    tqdm.write(f"seed {seed}: no success", file=sys.stderr)
            writer.note_seed(seed + 1)
            writer.f.flush()
            seed += 1
            bar.set_postfix(attempts=attempts, failed=failures)
        if writer.count < args.episodes:
            writer.close()
            print(f"focuspool-collect: only {writer.count} of {args.episodes} episodes succeeded after {attempts} "
                  f"attempts; the demos stay in {writer.partial} (--resume goes on)", file=sys.stderr)
            return 3
        count = writer.count
        writer.finish(split_seed=args.seed_start)
    except KeyboardInterrupt:
        writer.close()
        print(f"\ninterrupted: {writer.count} complete demos kept in {writer.partial} (continue with --resume)",
              file=sys.stderr)
        return 130
    finally:
        bar.close()
    print(f"wrote {args.out}: {count} demos ({attempts} attempts, {failures} failed) in "
          f"{time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0
