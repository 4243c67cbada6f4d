"""Closed-loop simulator episodes for any policy (``clients.policy``), through the
chunk executor: what ``focuspool-sim`` runs against a server and ``focuspool-eval``
runs with a checkpoint, so both measure the same loop.

``SimRobot`` is the simulator as the executor sees a robot: ``observe()`` renders
the cameras and reads the state, ``apply(action)`` steps the environment. With the
stepped clock and ``low_water=0`` (the defaults here) a new chunk is requested when
the previous one is used up and the simulation waits for it, which is how the
policies were evaluated during training.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from ..executor import ChunkExecutor, ExecutorConfig, ExecutorStats, ExecutorStopped
from ..lifetime import die_with_parent
from ..policy import Observation, Policy, PolicyUnavailable, noise_stream
from ..stats import percentiles, wilson_interval
from .env import CAMERAS, CONTROL_FREQ, SimEnv, make_env, policy_state_dict

#: ``factory(worker_tag) -> Policy``; the tag (``"0"`` in-process, the worker's pid
#: otherwise) keeps the session ids of parallel workers apart.
PolicyFactory = Callable[[str], Policy]


def sim_executor_config(**overrides: Any) -> ExecutorConfig:
    """The executor settings of a simulated episode: one tick per simulator step
    (robosuite's control rate), stepped clock, a new chunk when the last one is used up."""
    cfg: dict[str, Any] = dict(rate_hz=float(CONTROL_FREQ), clock="stepped", low_water=0)
    cfg.update({k: v for k, v in overrides.items() if v is not None})
    return ExecutorConfig(**cfg)


class SimRobot:
    """A :class:`clients.sim.env.SimEnv` behind the executor's robot interface."""

    def __init__(self, env: SimEnv, cameras: Iterable[str] = CAMERAS):
        self.env = env
        self.cameras = tuple(cameras)
        self.obs: dict = {}
        self.steps = 0
        self.success = False
        self.done = False

    def start(self, seed: int) -> None:
        self.obs = self.env.reset(seed)
        self.steps, self.success, self.done = 0, False, False

    def observe(self) -> Observation:
        return Observation(images={c: self.obs[f"{c}_image"] for c in self.cameras},
                           state=policy_state_dict(self.obs), timestamp=time.time(), frame_id=self.env.t)

    def apply(self, action: np.ndarray) -> None:
        a = np.asarray(action, dtype=np.float64)
        if a.shape == (10,):
            self.obs, _, self.done, info = self.env.step(a)
        elif a.shape == (7,):
            self.obs, _, self.done, info = self.env.step_raw7(a)
        else:
            raise ValueError(f"the simulator takes 10-d (pos|rot6d|gripper) or 7-d actions, got shape {a.shape}")
        self.steps += 1
        self.success = bool(info["success"])


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    steps: int
    video: str | None = None
    #: the policy became unavailable: the episode is not counted, the run stops
    error: str | None = None
    #: the executor stopped the episode (underrun with ``underrun="stop"``, or the last
    #: target held too long): counted as a failure
    stopped: str | None = None
    executor: ExecutorStats = field(default_factory=ExecutorStats, repr=False)
    rate_hz: float = 20.0

    @property
    def time_s(self) -> float:
        """The episode's duration as the robot lives it: its ticks, plus the pauses of a
        synchronous executor."""
        return self.steps / self.rate_hz + self.executor.paused_s

    def row(self) -> dict:
        return {"seed": self.seed, "success": self.success, "steps": self.steps, "time_s": round(self.time_s, 3),
                "video": self.video, "error": self.error, "stopped": self.stopped, "chunks": self.executor.chunks,
                "underruns": self.executor.underruns}


def run_episode(policy: Policy, env: SimEnv, seed: int, *, config: ExecutorConfig | None = None,
                max_steps: int | None = None, video_path: str | None = None,
                noise_fn: Callable[[int], np.ndarray] | None = None) -> EpisodeResult:
    """One seeded episode; ends at success, at the horizon (or ``max_steps``), or when
    the policy fails (``error`` set, the episode counts as no success)."""
    from .video import attention_frame, write_video

    config = config or sim_executor_config()
    robot = SimRobot(env)
    robot.start(seed)
    limit = max_steps or env.horizon
    frames: list[np.ndarray] = []
    crop_hw: dict = {}
    if video_path is not None:
        try:
            crop_hw = dict(policy.spec.crop_hw)
        except Exception:  # a policy without a spec still records plain frames
            crop_hw = {}
    error = stopped = None
    # the injected delays of an episode depend on (delay_seed, episode seed) only
    with ChunkExecutor(policy, config, noise_fn=noise_fn, delay_seed=[int(config.delay_seed), int(seed)]) as ex:
        ex.reset()
        try:
            while robot.steps < limit and not robot.success and not robot.done:
                if ex.step(robot) is not None and video_path is not None:
                    att = ex.last_chunk.attention if ex.last_chunk is not None else {}
                    images = {c: robot.obs[f"{c}_image"] for c in robot.cameras}
                    frames.append(attention_frame(images, att, crop_hw, robot.cameras))
        except PolicyUnavailable as exc:
            error = f"{type(exc).__name__}: {exc}"
        except ExecutorStopped as exc:
            stopped = str(exc)
        stats = ex.stats
    written = str(write_video(frames, video_path)) if video_path and frames else None
    return EpisodeResult(seed, robot.success, robot.steps, written, error, stopped, stats, config.rate_hz)


@dataclass
class EpisodesResult:
    task: str
    robot: str
    rate_hz: float
    episodes: list[EpisodeResult] = field(default_factory=list)
    #: set when the run stopped before all episodes (the policy became unavailable)
    aborted: str | None = None

    def summary(self) -> dict[str, Any]:
        done = [e for e in self.episodes if e.error is None]
        n, k = len(done), sum(e.success for e in done)
        low, high = wilson_interval(k, n)
        stats = ExecutorStats()
        for e in self.episodes:
            stats.merge(e.executor)
        lengths = [e.steps for e in done]
        return {
            "task": self.task,
            "robot": self.robot,
            "episodes": n,
            "successes": k,
            "success_rate": k / n if n else 0.0,
            "ci95": [low, high],
            "mean_steps": float(np.mean(lengths)) if n else 0.0,
            "mean_steps_success": float(np.mean([e.steps for e in done if e.success])) if k else None,
            "mean_time_s": float(np.mean([e.time_s for e in done])) if n else 0.0,
            "steps": percentiles(lengths, (0, 50, 100)),
            "failed_episodes": len(self.episodes) - n,
            "stopped_episodes": sum(e.stopped is not None for e in done),
            "aborted": self.aborted,
            "executor": stats.summary(self.rate_hz),
            "per_seed": [e.row() for e in sorted(self.episodes, key=lambda e: e.seed)],
        }


# One policy and one simulator per worker process, built once; episodes are dealt out
# one at a time so that a long episode does not hold up a whole shard.
_WORKER: dict[str, Any] = {}


def _init_worker(factory: PolicyFactory, task: str, robot: str) -> None:
    # Out of the parent's process group: Ctrl-C or a group SIGTERM would kill a worker
    # mid-episode and leave the pool waiting for its result. The parent stops the pool.
    os.setpgid(0, 0)
    die_with_parent()  # ... but not outlive it: kill -9 of the parent takes the workers too
    try:
        _WORKER["policy"] = factory(str(os.getpid()))
        _WORKER["env"] = make_env(task, robot, render=True)  # lives as long as the worker
    except Exception:
        # Raised from the initializer, the pool would start a new worker forever; the first
        # episode reports it instead, as text, since not every exception survives pickling.
        _WORKER["error"] = traceback.format_exc()


def _episode(policy: Policy, env: SimEnv, job: tuple) -> EpisodeResult:
    seed, config, max_steps, video, stream = job
    noise_fn = None if stream is None else noise_stream(stream, seed, policy.spec)
    return run_episode(policy, env, seed, config=config, max_steps=max_steps, video_path=video, noise_fn=noise_fn)


def _worker_episode(job: tuple) -> EpisodeResult:
    if "error" in _WORKER:
        raise RuntimeError(f"simulator worker failed to start:\n{_WORKER['error']}")
    return _episode(_WORKER["policy"], _WORKER["env"], job)


def run_episodes(factory: PolicyFactory, task: str, robot: str, seeds: Iterable[int], *, workers: int = 1,
                 config: ExecutorConfig | None = None, max_steps: int | None = None, video_dir: str | None = None,
                 videos: int = 0, progress: bool = False, stop_on_error: bool = True,
                 noise: int | None = None) -> EpisodesResult:
    """Episodes on ``seeds`` with ``workers`` simulator processes (1: in this process).
    The first ``videos`` seeds are recorded into ``video_dir``. With ``stop_on_error``,
    the first episode whose policy became unavailable ends the run (``aborted``).
    ``noise`` names a noise stream (``clients.policy.noise_stream``): every chunk's
    initial noise then depends on (stream, seed, tick) only, whatever the policy."""
    config = config or sim_executor_config()
    seeds = [int(s) for s in seeds]
    jobs = [(s, config, max_steps, str(Path(video_dir) / f"seed_{s}.mp4") if video_dir and i < videos else None,
             noise) for i, s in enumerate(seeds)]
    result = EpisodesResult(task, robot, config.rate_hz)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), unit="episode", dynamic_ncols=True, desc=f"{task}/{robot}")

    def record(ep: EpisodeResult) -> bool:
        result.episodes.append(ep)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(success=f"{sum(e.success for e in result.episodes)}/{len(result.episodes)}")
        if ep.error and stop_on_error:
            result.aborted = f"seed {ep.seed}: {ep.error}"
            return False
        return True

    try:
        if workers <= 1 or len(jobs) <= 1:
            policy = factory(str(os.getpid()))
            try:
                with make_env(task, robot, render=True) as env:
                    for job in jobs:
                        if not record(_episode(policy, env, job)):
                            break
            finally:
                close = getattr(policy, "close", None)
                if close is not None:
                    close()
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(min(workers, len(jobs)), _init_worker, (factory, task, robot)) as pool:
                for ep in pool.imap_unordered(_worker_episode, jobs):
                    if not record(ep):
                        pool.terminate()
                        break
    finally:
        if bar is not None:
            bar.close()
    result.episodes.sort(key=lambda e: e.seed)
    return result
