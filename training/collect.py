"""``focuspool-collect``: record scripted-expert demonstrations into the HDF5
layout of docs/architecture.md.

    focuspool-collect --task lift --robot Panda --episodes 100 --workers 2 \\
        --out data/lift_panda.hdf5 [--seed-start 0] [--resume] [--full-quality]
    focuspool-collect inspect FILE --demo 0 --out demo0.png
    focuspool-collect --through xarm --task lift --robot XArm7 --episodes 100 --out data/lift_xarm7.hdf5

Each worker process (spawn context) builds one rendering environment and runs
whole episodes, returning arrays; only the parent writes the file. Only
successful episodes are kept; new seeds are tried until ``--episodes`` demos are
written or ``--max-attempts`` episodes have run.

The file is written as ``<out>.partial`` and renamed to ``<out>`` once complete,
so an interrupted run never leaves a file at ``<out>``. A demo counts once its
``complete`` attribute (written and flushed after everything else) is set;
``--resume`` reopens the ``.partial`` file, drops any demo without it, and goes
on with seeds after the last one tried. The finished file carries exactly the
documented layout (the bookkeeping attributes are removed before the rename).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Iterator  # noqa: E402

import numpy as np  # noqa: E402

from clients.cli_support import add_debug_flag, run_cli  # noqa: E402
from clients.demo_file import DemoWriter, check_destination  # noqa: E402

#: exit status when the cap on attempts ended the run before --episodes demos: a result to resume,
#: not an error (clients.cli_support: 2 is a usage error, 1 a bug)
EXIT_INCOMPLETE = 3


# ------------------------------------------------------------------ episodes
def record_episode(env, seed: int) -> dict | None:
    """Run the scripted expert on ``env`` (a rendering ``SimEnv``) from ``seed``.

    Returns the episode as arrays (the observation each action was chosen from,
    the action, the MuJoCo state, reward, done and per-frame camera extrinsics),
    or None when the expert did not succeed within the horizon. The episode ends
    on the first step at which the task reports success."""
    from training.sim.experts import run_episode

    obs_log: dict[str, list] = {}
    actions, states, rewards = [], [], []
    extrinsics: dict[str, list] = {}
    intrinsics: dict[str, np.ndarray] = {}

    def before_step(obs, action):
        # the state and cameras of the observation about to be acted on
        states.append(env.sim_state())
        for cam, (K, E) in env.camera_geometry().items():
            intrinsics[cam] = K
            extrinsics.setdefault(cam, []).append(E)

    def on_step(obs, action, reward, info):
        for key, value in obs.items():
            obs_log.setdefault(key, []).append(value)
        actions.append(np.asarray(action, dtype=np.float64))
        rewards.append(float(reward))

    result = run_episode(env, seed, before_step=before_step, on_step=on_step)
    if not result.success:
        return None
    T = len(actions)
    dones = np.zeros(T, dtype=np.int64)
    dones[-1] = 1
    return {
        "seed": int(seed),
        "obs": {k: np.stack(v) for k, v in obs_log.items()},
        "actions": np.stack(actions),
        "states": np.stack(states),
        "rewards": np.asarray(rewards, dtype=np.float64),
        "dones": dones,
        "intrinsics": intrinsics,
        "extrinsics": {cam: np.stack(v) for cam, v in extrinsics.items()},
        # the scene as robomimic files keep it: states + model XML replay every frame
        "model_file": env.model_xml(),
    }


# ------------------------------------------------------------------ workers
_WORKER_ENV = None


def _init_worker(env_kwargs: dict) -> None:
    import torch

    from clients.lifetime import die_with_parent
    from clients.sim.env import make_env

    die_with_parent()  # after kill -9 of focuspool-collect, its workers go too
    torch.set_num_threads(1)
    global _WORKER_ENV
    _WORKER_ENV = make_env(**env_kwargs)


def _run_seed(seed: int) -> tuple[int, dict | None, str | None]:
    try:
        return seed, record_episode(_WORKER_ENV, seed), None
    except Exception:  # a simulator failure costs this seed, not the run
        return seed, None, traceback.format_exc(limit=5)


class _InlineExecutor:
    """``--workers 0``: run episodes in this process (debugging)."""

    def __init__(self, env_kwargs: dict):
        _init_worker(env_kwargs)

    def submit(self, fn, *args) -> Future:
        fut: Future = Future()
        fut.set_result(fn(*args))
        return fut

    def shutdown(self, wait=True, cancel_futures=False) -> None:
        if _WORKER_ENV is not None:
            _WORKER_ENV.close()


# ---------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    from clients.sim.env import ROBOTS, TASKS

    p = argparse.ArgumentParser(
        prog="focuspool-collect",
        description="Record scripted-expert demonstrations (successful episodes only) into an HDF5 file "
        "with the layout of docs/architecture.md. Run 'focuspool-collect inspect -h' for the inspect command.",
        epilog="Example: focuspool-collect --task lift --robot Panda --episodes 100 --workers 2 "
        "--out data/lift_panda.hdf5",
    )
    add = p.add_argument
    add("--task", required=True, help=f"task to collect: {', '.join(TASKS)} (case-insensitive)")
    add("--robot", default="Panda", help=f"robot: {', '.join(ROBOTS)} (default Panda)")
    add("--episodes", type=int, required=True, help="number of successful demos to write")
    add("--workers", type=int, default=2,
        help="worker processes running episodes (default 2; 0 runs them in this process)")
    add("--out", type=Path, required=True,
        help="output HDF5 file; written as <out>.partial and renamed to <out> when complete")
    add("--seed-start", type=int, default=0,
        help="first episode seed to try (default 0); further attempts use the following seeds")
    add("--resume", action="store_true",
        help="reopen <out>.partial, keep its complete demos and continue with the seeds after them")
    add("--extend", action="store_true",
        help="add demos to the finished <out> until it holds --episodes, with the seeds after its last one; "
             "the file stays whole until the longer one replaces it, and the train/valid split is drawn again")
    add("--full-quality", action="store_true",
        help="render with robosuite's full quality (640x480 buffer, 4x MSAA, shadows) instead of the fast renderer")
    add("--image-size", type=int, default=84, help="camera image height and width in pixels (default 84)")
    add("--horizon", type=int, default=None,
        help="episode step limit (default: the task's horizon in clients.sim.env.DEFAULT_HORIZONS)")
    add("--max-attempts", type=int, default=None,
        help="give up after this many episodes in this run (default: max(2 x episodes, episodes + 20))")
    add("--overwrite", action="store_true", help="replace an existing <out> or <out>.partial instead of refusing")
    add("-v", "--verbose", action="store_true", help="print a line for every demo written and every failed seed")
    add("--through", choices=["sim", "xarm"], default="sim",
        help="sim: step the robosuite env directly (default); xarm: record the XArm7 twin through "
        "focuspool-xarm's recording path (safety layer, servo stream, the arm's base frame, --rate Hz; "
        "training.xarm_collect)")
    from training.xarm_collect import add_arguments

    add_arguments(p)
    add_debug_flag(p)
    return p


def build_inspect_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="focuspool-collect inspect",
        description="Render a demo's keyframe attention targets over its camera images to a PNG "
        "(training.data.inspect.render_demo_targets).",
    )
    p.add_argument("file", help="demonstration HDF5 file")
    p.add_argument("--demo", type=int, default=0, help="demo index, i.e. data/demo_<N> (default 0)")
    p.add_argument("--out", required=True, help="output PNG path")
    p.add_argument("--every", type=int, default=10, help="draw every N-th frame (default 10)")
    add_debug_flag(p)
    return p


def inspect_main(args: argparse.Namespace) -> int:
    from training.data.inspect import render_demo_targets

    render_demo_targets(args.file, args.demo, args.out, every=args.every)
    print(f"wrote {args.out}")
    return 0


def _seeds_from(start: int) -> Iterator[int]:
    """start, start + 1, ..."""
    s = start
    while True:
        yield s
        s += 1


def _start_seed(writer: DemoWriter, seed_start: int, resuming: bool) -> int:
    """The first seed to try: ``seed_start``, or, resuming or extending a file, the seed
    after every one the file has tried (written, failed, or noted as passed)."""
    if not resuming:
        return seed_start
    tried = [s + 1 for s in writer.seeds()] + ([writer.next_seed] if writer.next_seed is not None else [])
    return max([seed_start, *tried])


def _episode_pool(workers: int, env_kwargs: dict):
    """What runs the episodes: ``workers`` spawned processes, each with its own
    environment, or this process for ``--workers 0``."""
    # one core per worker: no BLAS / OpenMP thread pools, and with several
    # workers a single-threaded software rasteriser each (spawned workers inherit
    # these; set them yourself to override)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    if workers >= 2:
        os.environ.setdefault("LP_NUM_THREADS", "1")
    if workers == 0:
        return _InlineExecutor(env_kwargs)
    import multiprocessing as mp

    return ProcessPoolExecutor(
        max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_init_worker, initargs=(env_kwargs,)
    )


class _SeedOrderCollection:
    """Runs seeds on a pool until ``target`` demos are written or ``max_attempts``
    episodes have run, and writes the successful ones in seed order.

    A finished seed waits for the smaller ones still running, so a run gives the same
    file whatever the worker timing, and a resumed run the same file as an
    uninterrupted one."""

    def __init__(self, writer: DemoWriter, pool, *, target: int, max_attempts: int, workers: int,
                 bar, verbose: bool) -> None:
        self.writer, self.pool, self.bar, self.verbose = writer, pool, bar, verbose
        self.target, self.max_attempts, self.workers = target, max_attempts, workers
        self.attempts = self.failures = 0
        self._inflight: dict[Future, int] = {}
        self._unresolved: list[int] = []  # dispatched seeds, ascending, not yet written or dropped
        self._results: dict[int, dict | None] = {}

    def run(self, seeds: Iterator[int]) -> None:
        while self.writer.count < self.target:
            self._dispatch(seeds)
            if not self._inflight:
                return  # the cap on attempts is reached
            self._gather()
            self._write_in_order()
            self.writer.f.flush()
            self.bar.set_postfix(attempts=self.attempts, failed=self.failures)

    def _dispatch(self, seeds: Iterator[int]) -> None:
        # keep every worker busy (and one queued each) while attempts remain
        while (
            len(self._inflight) < max(1, 2 * self.workers)
            and self.attempts + len(self._inflight) < self.max_attempts
            and self.writer.count + len(self._unresolved) < self.target + 2 * max(self.workers, 1)
        ):
            s = next(seeds)
            self._inflight[self.pool.submit(_run_seed, s)] = s
            self._unresolved.append(s)

    def _gather(self) -> None:
        from tqdm import tqdm

        done, _ = wait(list(self._inflight), return_when=FIRST_COMPLETED)
        for fut in done:
            self._inflight.pop(fut)
            seed, episode, error = fut.result()
            self.attempts += 1
            self._results[seed] = episode
            if episode is None:
                self.failures += 1
                if error:
                    tqdm.write(f"seed {seed}: worker error\n{error}", file=sys.stderr)
                elif self.verbose:
                    tqdm.write(f"seed {seed}: expert failed", file=sys.stderr)

    def _write_in_order(self) -> None:
        from tqdm import tqdm

        while self._unresolved and self._unresolved[0] in self._results and self.writer.count < self.target:
            seed = self._unresolved.pop(0)
            episode = self._results.pop(seed)
            if episode is not None:
                name = self.writer.append(episode)
                self.bar.update(1)
                if self.verbose:
                    tqdm.write(f"wrote {name} (seed {seed}, {len(episode['actions'])} steps)", file=sys.stderr)
            # every seed below this one is written or failed
            self.writer.note_seed(seed + 1)


def collect(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from clients.sim.env import canonical_robot, canonical_task, describe_env

    task, robot = canonical_task(args.task), canonical_robot(args.robot)
    if args.episodes < 1:
        raise ValueError("--episodes must be at least 1")
    out: Path = args.out
    partial = out.with_name(out.name + ".partial")
    check_destination(out, resume=args.resume, overwrite=args.overwrite, extend=args.extend)
    if args.overwrite and not (args.resume or args.extend) and partial.exists():
        partial.unlink()
    out.parent.mkdir(parents=True, exist_ok=True)

    fast = not args.full_quality
    env_args = describe_env(task, robot, image_size=args.image_size, fast_render=fast, horizon=args.horizon)
    env_kwargs = dict(
        task=task, robot=robot, render=True, image_size=args.image_size, fast_render=fast, horizon=args.horizon
    )
    writer = DemoWriter(out, env_args, resume=args.resume, extend=args.extend)
    have = writer.count
    start_seed = _start_seed(writer, args.seed_start, resuming=args.resume or args.extend)
    if have and (args.resume or args.extend):
        print(f"resuming {partial}: {have} complete demos, continuing from seed {start_seed}", file=sys.stderr)
    max_attempts = args.max_attempts or max(2 * args.episodes, args.episodes + 20)
    if args.episodes - have <= 0:
        writer.finish(split_seed=args.seed_start)
        print(f"{out}: {writer.count} demos (nothing left to collect)", file=sys.stderr)
        return 0

    workers = max(0, int(args.workers))
    pool = _episode_pool(workers, env_kwargs)
    bar = tqdm(total=args.episodes, initial=have, desc=f"{task}/{robot}", unit="demo", dynamic_ncols=True)
    run = _SeedOrderCollection(writer, pool, target=args.episodes, max_attempts=max_attempts, workers=workers,
                               bar=bar, verbose=args.verbose)
    t0 = time.perf_counter()
    try:
        run.run(_seeds_from(start_seed))
        if writer.count < args.episodes:
            print(
                f"focuspool-collect: only {writer.count} of {args.episodes} {task}/{robot} episodes succeeded "
                f"after {run.attempts} attempts this run (cap --max-attempts {max_attempts}). The complete demos "
                f"stay in {partial}; rerun with --resume (and a larger --max-attempts) to continue.",
                file=sys.stderr,
            )
            writer.close()
            return EXIT_INCOMPLETE
        writer.finish(split_seed=args.seed_start)
    except KeyboardInterrupt:
        writer.close()
        print(f"\ninterrupted: {writer.count} complete demos kept in {partial} (continue with --resume)",
              file=sys.stderr)
        return 130
    finally:
        bar.close()
        pool.shutdown(wait=False, cancel_futures=True)
    elapsed = time.perf_counter() - t0
    print(
        f"wrote {out}: {args.episodes} demos ({run.attempts} attempts this run, {run.failures} failed) in "
        f"{elapsed:.0f} s",
        file=sys.stderr,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "inspect":
        args = build_inspect_parser().parse_args(argv[1:])
        return run_cli("focuspool-collect inspect", lambda: inspect_main(args), args.debug)
    args = build_parser().parse_args(argv)
    if args.through == "xarm":
        from training.xarm_collect import collect_through_xarm

        return run_cli("focuspool-collect", lambda: collect_through_xarm(args), args.debug)
    return run_cli("focuspool-collect", lambda: collect(args), args.debug)


if __name__ == "__main__":
    sys.exit(main())
