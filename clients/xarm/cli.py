"""``focuspool-xarm``: run a served policy on an xArm7 (real or simulated), or
record demonstrations from it.

    focuspool-xarm run --backend sim --server tcp/127.0.0.1:7447 --duration 30
    focuspool-xarm run --backend real --ip 192.168.1.185 --cameras cameras.json \\
        --limits limits.json --server tcp/10.0.0.2:7447 [--dry-run]
    focuspool-xarm record --backend sim --driver waypoints --waypoints wp.json --episodes 5 --out demos.hdf5
    focuspool-xarm record --backend real --ip 192.168.1.185 --cameras cameras.json --driver teach \\
        --episodes 20 --out demos.hdf5

The safety layer is always on; ``--limits FILE`` (JSON) and ``--set KEY=VALUE``
change its limits (docs/xarm.md lists them with their defaults). Ctrl-C stops the
arm, then the program. Exit codes: 0 done, 2 bad arguments or configuration,
3 the server or the arm could not be reached, 4 the arm was stopped by the
watchdog, the policy or an error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections import Counter
from pathlib import Path

from ..cli_support import add_debug_flag, run_cli
from ..executor import ExecutorConfig
from ..files import write_json_atomic
from .arm_settings import GRIPPER_TYPES, ArmSettings
from .backend import ArmError
from .guards import check_model_fits, control_rate
from .safety import SafetyLayer, SafetyLimits, Target
from .streamer import ServoStreamer

#: a conservative box in front of an xArm7 on a table, in its base frame (metres); every
#: corner within the arm's 0.7 m reach from its shoulder (0.267 m above the base)
REAL_WORKSPACE = {"workspace_min": (0.20, -0.30, 0.03), "workspace_max": (0.55, 0.30, 0.40)}


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def load_limits(backend: str, path: str | None, sets: list[str]) -> SafetyLimits:
    """The backend's default limits, then the file, then each ``--set``; a bad or
    unknown field fails here, naming it."""
    data: dict = dict(REAL_WORKSPACE) if backend == "real" else {}  # the defaults: the simulated twin's table
    if path:
        try:
            data.update(json.loads(Path(path).read_text()))
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"--limits {path}: {exc}") from None
    for item in sets:
        key, sep, val = item.partition("=")
        if not sep:
            raise ValueError(f"--set needs KEY=VALUE, got {item!r}")
        data[key.strip()] = _value(val)
    return SafetyLimits.from_dict(data)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="focuspool-xarm", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    def common(q: argparse.ArgumentParser) -> None:
        add_debug_flag(q)
        q.add_argument("--backend", choices=["sim", "real"], default="sim",
                       help="sim: robosuite's XArm7 on this machine (default); real: an arm through xarm-python-sdk")
        q.add_argument("--ip", help="the arm's address (real backend)")
        q.add_argument("--servo-rate", type=float, default=None,
                       help="servo targets per second on the real arm (default 100, or servo_rate_hz in --arm; the "
                       "sim steps at 20)")
        q.add_argument("--arm", help="real arm: JSON file of arm settings (tool, start pose, controller limits; "
                       "docs/xarm.md)")
        q.add_argument("--gripper", choices=list(GRIPPER_TYPES), default=None,
                       help="real arm: the gripper fitted (default xarm, or gripper in --arm)")
        q.add_argument("--no-gripper", action="store_true", help="real arm without a gripper (--gripper none)")
        q.add_argument("--clear-errors", action="store_true",
                       help="real arm: clear a controller error at start (after you have found its cause); "
                       "without it a pending error stops the program, naming the code")
        q.add_argument("--cameras", help="JSON file: one entry per camera role (real backend; docs/xarm.md)")
        q.add_argument("--limits", help="JSON file of safety limits (docs/xarm.md)")
        q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="one safety limit, e.g. --set max_speed=0.1 (repeatable)")
        q.add_argument("--rate", type=float, default=None,
                       help="control rate in Hz (run: the model's own, action.rate_hz, and another one is refused; "
                       "record: default 10)")
        q.add_argument("--task", default="lift", help="sim backend: the tabletop task (default lift)")
        q.add_argument("--seed", type=int, default=0, help="sim backend: first scene seed (default 0)")
        q.add_argument("--episodes", type=int, default=1, help="episodes (default 1)")
        q.add_argument("--dry-run", action="store_true",
                       help="connect and read, but print the commands instead of sending them (record: and "
                            "write no demo file)")
        q.add_argument("--quiet", action="store_true", help="no per-command dry-run lines, no progress lines (why "
                       "the arm stopped and controller warnings are always printed)")

    run = sub.add_parser("run", help="run a served policy on the arm")
    common(run)
    run.add_argument("--server", default=os.environ.get("FOCUSPOOL_SERVER", "tcp/127.0.0.1:7447"),
                     help="policy server: http://HOST:PORT or a Zenoh locator tcp/HOST:PORT (default: "
                     "$FOCUSPOOL_SERVER or tcp/127.0.0.1:7447)")
    run.add_argument("--stream", action="store_true", help="Zenoh stream mode")
    run.add_argument("--namespace", default=os.environ.get("FOCUSPOOL_NAMESPACE", "default"),
                     help="Zenoh namespace of the server (default: $FOCUSPOOL_NAMESPACE or default)")
    run.add_argument("--token", default=None, help="access token (default: $FOCUSPOOL_TOKEN)")
    run.add_argument("--session", default="xarm", help="session id on the server (default xarm)")
    run.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for one chunk (default 2)")
    run.add_argument("--low-water", type=int, default=3, help="request a chunk at this many queued actions (3)")
    run.add_argument("--prefix", choices=["off", "hard", "soft"], default="off",
                     help="prefix-conditioned sampling: each request carries the queued actions and the expected "
                     "delay, so the chunk continues the motion under way (needs a model that takes a prefix; "
                     "plain requests otherwise)")
    run.add_argument("--frames", choices=["tick", "request", "server"], default="request",
                     help='earlier frames sent with each request: "request" (default), the last requests\'; "tick", '
                     'the last control ticks\' (the spacing of training windows); "server": none, '
                     'the server keeps the history (one server only). docs/protocol.md, "History"')
    run.add_argument("--blend", type=float, metavar="M",
                     help="average overlapping chunks, each older prediction weighing exp(-M * i) (ACT's temporal "
                     "ensembling; default: a new chunk replaces the queue)")
    run.add_argument("--videos", metavar="DIR",
                     help="write each episode's camera frames, as the policy saw them with its attention, to "
                     "DIR/episode_<n>.gif (asks the server for attention maps)")
    run.add_argument("--noise-stream", type=int, metavar="N",
                     help="draw each chunk's initial sampler noise from stream N, keyed by the episode's seed "
                     "and tick, so that two runs (other settings, other servers) compare like for like "
                     "(default: the server draws it)")
    run.add_argument("--rows", type=int, help="rows of each chunk to queue (default: the model's n_action_steps)")
    run.add_argument("--duration", type=float, default=30.0, help="seconds per episode (default 30)")
    run.add_argument("--out", help="write the run summary as JSON here")

    rec = sub.add_parser("record", help="record demonstrations in the project's HDF5 layout")
    common(rec)
    rec.add_argument("--driver", choices=["teach", "waypoints"], default="waypoints",
                     help="teach: guide the real arm by hand (c/o + Enter: close/open, Enter: end the episode); "
                     "waypoints: drive it through --waypoints (default)")
    rec.add_argument("--waypoints", help="JSON waypoints file (docs/xarm.md)")
    rec.add_argument("--image-size", type=int, default=84, help="square image size of the recording (default 84)")
    rec.add_argument("--max-seconds", type=float, default=60.0, help="longest episode (default 60)")
    rec.add_argument("--out", required=True, help="the HDF5 file to write")
    rec.add_argument("--resume", action="store_true", help="go on with OUT.partial from an interrupted recording")
    return p


def _backend_class(name: str):
    if name == "sim":
        from .sim import SimXArmBackend

        return SimXArmBackend
    from .sdk import XArmSdkBackend

    return XArmSdkBackend


def arm_settings(args) -> ArmSettings:
    """The real arm's settings: the file, then the flags that override it."""
    return ArmSettings.load(args.arm, gripper="none" if args.no_gripper else args.gripper,
                            servo_rate_hz=args.servo_rate)


def _controller_line(backend) -> str:
    c = backend.controller
    return (f"controller: firmware {c['firmware']}, serial number {c['serial_number']}, {c['axes']} axes, "
            f"TCP offset {c['tcp_offset_mm']} mm rpy {c['tcp_rpy_deg']} deg, payload {c['payload_kg']:g} kg")


def build_backend(args, image_hw: tuple[int, int], limits: SafetyLimits):
    """(backend, cameras) for the arguments."""
    if args.backend == "sim":
        if image_hw[0] != image_hw[1]:
            raise ValueError(f"the simulated cameras are square; the model wants {image_hw}")
        from .sim import SimXArmBackend

        backend = SimXArmBackend(task=args.task, image_size=image_hw[0], seed=args.seed)
        backend.connect()
        return backend, backend.cameras()
    if not args.ip:
        raise ValueError("--ip is required with --backend real")
    if not args.cameras:
        raise ValueError("--cameras FILE is required with --backend real (docs/xarm.md)")
    from .cameras import camera_from_config
    from .sdk import XArmSdkBackend

    try:
        spec = json.loads(Path(args.cameras).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"--cameras {args.cameras}: {exc}") from None
    backend = XArmSdkBackend(args.ip, arm_settings(args), limits=limits, clear_errors=args.clear_errors)
    try:
        backend.connect()
    except BaseException:  # a refused controller check or a half-open link: every connection is closed
        backend.close()
        raise
    print(f"focuspool-xarm: {_controller_line(backend)}", file=sys.stderr)
    for line in backend.reported:
        print(f"focuspool-xarm: the arm reports {line}", file=sys.stderr)
    cameras: dict = {}
    try:
        for role, cfg in spec.items():
            cameras[role] = camera_from_config(role, cfg, image_hw)
    except BaseException:  # a camera that does not open: release the ones that did, and the arm
        _release(backend, cameras)
        raise
    return backend, cameras


def _release(backend, cameras: dict) -> None:
    for cam in cameras.values():
        cam.close()
    backend.close()


def _warn(msg: str) -> None:
    """What --quiet never silences: why the arm stopped, controller warnings."""
    print(f"focuspool-xarm: {msg}", file=sys.stderr)


def _log(args):
    return (lambda msg: None) if args.quiet else _warn


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    return run_cli("focuspool-xarm", lambda: _main(args), args.debug)


def _main(args: argparse.Namespace) -> int:
    config: ExecutorConfig | None = None
    try:
        limits = load_limits(args.backend, args.limits, args.set)
        if args.command == "record" and args.rate is None:
            args.rate = 10.0
        if args.episodes < 1 or not (args.rate is None or args.rate > 0):
            raise ValueError("--episodes must be at least 1 and --rate positive")
        if args.command == "record" and args.driver == "waypoints" and not args.waypoints:
            raise ValueError("--driver waypoints needs --waypoints FILE")
        if args.command == "record" and args.driver == "teach" and args.backend != "real":
            raise ValueError("--driver teach needs the real arm (--backend real)")
        if args.command == "record" and args.driver == "teach" and args.dry_run:
            raise ValueError("--dry-run cannot be combined with --driver teach (hand guiding releases the arm)")
        if args.backend == "real":
            arm_settings(args)  # a bad arm settings file fails here, naming the field
        if args.command == "run":  # malformed before anything is opened: exit 2, not "unreachable"
            from ..remote import check_address, check_session_id

            check_address(args.server, args.stream)
            check_session_id(args.session)
            # the executor's settings too, before the arm and the cameras are opened
            # (at the rate asked or 10 Hz; the model's own rate replaces it once the server has told it)
            config = ExecutorConfig(rate_hz=args.rate or 10.0, low_water=args.low_water, clock="wall",
                                    prefix=args.prefix, rows=args.rows, frames=args.frames, blend=args.blend)
    except ValueError as exc:
        print(f"focuspool-xarm: error: {exc}", file=sys.stderr)
        return 2
    from .run import Interrupted, stop_on_signals

    with stop_on_signals():  # Ctrl-C / SIGTERM anywhere (connecting, enabling, between episodes) stops cleanly
        try:
            return _run(args, limits, config) if args.command == "run" else _record(args, limits)
        except Interrupted as exc:
            print(f"focuspool-xarm: interrupted ({exc})", file=sys.stderr)
            return 4


class _Refused(Exception):
    """A run that ends before the arm moves: the message for the user and the exit status
    (2: the request or the model does not fit; 3: the server, the arm or a camera is
    unreachable)."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


def _run(args, limits: SafetyLimits, config: ExecutorConfig) -> int:
    log = _log(args)
    try:
        policy, spec = _connect(args)
    except _Refused as exc:
        print(f"focuspool-xarm: error: {exc}", file=sys.stderr)
        return exc.code
    try:
        config = _fit_model(spec, args, config, log)
        backend, cameras = _open_arm(args, spec, limits)
    except _Refused as exc:
        policy.close()
        print(f"focuspool-xarm: error: {exc}", file=sys.stderr)
        return exc.code
    except BaseException:  # Ctrl-C while connecting, a camera driver's own error: the server link goes too
        policy.close()
        raise
    summaries, code = _run_episodes(args, policy=policy, spec=spec, backend=backend, cameras=cameras,
                                    limits=limits, config=config, log=log)
    totals = run_totals(summaries)
    if summaries:
        print(f"{totals['episodes']} episodes" + (f", {totals['successes']} succeeded" if "successes" in totals else "")
              + f", {totals['stopped']} stopped; safety clips {totals['clipped'] or 'none'}, servo limits "
              f"{totals['rate_limited'] or 'none'}, largest tracking error {totals['max_tracking_error_m']} m")
    if args.out:
        record = {"kind": "focuspool-xarm run", "task": args.task if args.backend == "sim" else None,
                  "server": args.server, "backend": args.backend, "dry_run": args.dry_run,
                  "model": spec.name, "rate_hz": config.rate_hz,
                  # a success rate means little without the time each episode had
                  "duration_s": args.duration,
                  "limits": limits.as_dict(), "arm_reported": list(getattr(backend, "reported", [])),
                  "controller": dict(getattr(backend, "controller", {})),
                  "totals": totals, "episodes": summaries}
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(Path(args.out), record, indent=2, default=str)
    return code


def _connect(args):
    """The policy server's session and the model's spec (a server that cannot say what it
    serves counts as unreachable)."""
    from ..remote import connect_policy
    from .run import Interrupted

    token = args.token if args.token is not None else os.environ.get("FOCUSPOOL_TOKEN")
    try:
        policy = connect_policy(args.server, session_id=args.session, stream=args.stream, namespace=args.namespace,
                                token=token, timeout=args.timeout, attention=args.videos is not None)
        spec = policy.spec
    except Interrupted:  # Ctrl-C while connecting: the interruption, not an unreachable server
        raise
    except Exception as exc:
        raise _Refused(3, f"cannot reach a policy server at {args.server}: {type(exc).__name__}: {exc}") from exc
    return policy, spec


def _fit_model(spec, args, config: ExecutorConfig, log) -> ExecutorConfig:
    """Refuses a model made for another robot or frame, before anything is opened; the
    executor's settings at the model's control rate."""
    if spec.trained is False:
        log(f"note: the server's model {spec.name!r} is an untrained placeholder")
    try:
        backend_class = _backend_class(args.backend)
        check_model_fits(spec, backend_class.robot, backend_class.frame)
        return dataclasses.replace(config, rate_hz=control_rate(spec, args.rate))
    except ValueError as exc:
        raise _Refused(2, str(exc)) from exc


def _open_arm(args, spec, limits: SafetyLimits):
    """The arm's backend and the cameras the model reads, in its camera order; the
    cameras file's others are closed."""
    sizes = {tuple(spec.image_hw[c]) for c in spec.cameras}
    try:
        if len(sizes) != 1:
            raise ValueError(f"the model's cameras have different sizes {sizes}; one size per run is supported")
        backend, cameras = build_backend(args, sizes.pop(), limits)
        missing = [c for c in spec.cameras if c not in cameras]
        if missing:
            _release(backend, cameras)
            raise ValueError(f"the model needs camera role(s) {missing}; the cameras file has {sorted(cameras)}")
        for role in set(cameras) - set(spec.cameras):  # opened by the file, not used by the model
            cameras.pop(role).close()
    except ValueError as exc:
        raise _Refused(2, str(exc)) from exc
    except ArmError as exc:
        raise _Refused(3, str(exc)) from exc
    return backend, {c: cameras[c] for c in spec.cameras}


def _run_episodes(args, *, policy, spec, backend, cameras: dict, limits: SafetyLimits, config: ExecutorConfig,
                  log) -> tuple[list[dict], int]:
    """The episodes, each through a fresh safety layer and servo stream; the arm stopped
    and everything released at the end, however it ends. Returns the episodes'
    summaries and the exit status (4: an episode stopped early, or the arm failed)."""
    summaries, code = [], 0
    try:  # from the first statement: the arm and the cameras are open, whatever stops this
        from ..policy import noise_stream
        from .film import EpisodeFilm
        from .robot import XArmRobot
        from .run import run_policy

        if not args.dry_run:
            backend.enable()
        for episode in range(args.episodes):
            if episode and args.backend == "sim":
                backend.reset(args.seed + episode)
            streamer = ServoStreamer(backend, limits, config.rate_hz, dry_run=args.dry_run, log=log, warn=_warn)
            robot = XArmRobot(backend, cameras, SafetyLayer(limits), streamer)
            noise = None if args.noise_stream is None else noise_stream(args.noise_stream, args.seed + episode, spec)
            film = None if args.videos is None else EpisodeFilm(robot, spec)
            result = run_policy(policy, robot, config, duration_s=args.duration,
                                until=(lambda: backend.success) if args.backend == "sim" else None, noise_fn=noise,
                                on_tick=film)
            if film is not None:
                film.write(Path(args.videos) / f"episode_{episode}.gif")
            s = result.summary()
            if args.backend == "sim":
                s["success"], s["seed"] = bool(backend.success), args.seed + episode
            summaries.append(s)
            ex = s["executor"]
            print(f"episode {episode}: {result.reason}; {result.ticks} ticks, {ex['chunks']} chunks, round trip p50 "
                  f"{ex['round_trip_ms']['p50'] or 0:.1f} ms, underruns {ex['underruns']}, safety clips "
                  f"{s['safety']['clipped'] or 'none'}" + (f", success {s['success']}" if 'success' in s else ""))
            if not result.completed:
                code = 4
                break
            if not args.dry_run and episode + 1 < args.episodes:
                backend.enable()
    except ArmError as exc:
        print(f"focuspool-xarm: error: {exc}", file=sys.stderr)
        code = 4
    finally:
        if not args.dry_run:  # a dry run sends nothing at all, not even a stop
            backend.stop()
        policy.close()
        _release(backend, cameras)
    return summaries, code


def run_totals(summaries: list[dict]) -> dict:
    """Counts over a run's episodes: successes (simulation), runs stopped, and every
    clip and servo limit by reason, summed."""
    clipped: Counter = Counter()
    limited: Counter = Counter()
    for s in summaries:
        clipped.update(s["safety"].get("clipped", {}))
        limited.update(s["streamer"].get("rate_limited", {}))
    errors = [s["safety"].get("max_tracking_error_m") or 0.0 for s in summaries]
    out = {"episodes": len(summaries), "stopped": sum(not s["completed"] for s in summaries),
           "clipped": dict(clipped), "rate_limited": dict(limited),
           "max_tracking_error_m": max(errors, default=0.0)}
    if summaries and "success" in summaries[0]:
        from ..stats import wilson_interval

        out["successes"] = sum(bool(s["success"]) for s in summaries)
        out["success_rate"] = out["successes"] / len(summaries)
        out["ci95"] = list(wilson_interval(out["successes"], len(summaries)))
        out["seeds"] = [summaries[0]["seed"], summaries[-1]["seed"]]
    return out


def _record(args, limits: SafetyLimits) -> int:
    from ..demo_file import DemoWriter
    from .record import (
        KeyboardGripper,
        WaypointDriver,
        drive_episode,
        load_waypoints,
        record_guided,
        recording_env_args,
    )
    from .run import Interrupted

    log = _log(args)
    try:
        backend, cameras = build_backend(args, (args.image_size, args.image_size), limits)
    except ValueError as exc:
        print(f"focuspool-xarm: error: {exc}", file=sys.stderr)
        return 2
    except ArmError as exc:
        print(f"focuspool-xarm: error: {exc}", file=sys.stderr)
        return 3
    sim_args = backend.env.env_args() if args.backend == "sim" else None
    env_args = recording_env_args(backend, cameras, args.image_size, args.rate, sim_args)
    writer = None  # a dry run moves nothing, so what it would record is not a demonstration
    if not args.dry_run:
        try:
            writer = DemoWriter(args.out, env_args, resume=args.resume,
                                match_keys=("robot", "backend", "image_size", "rate_hz", "cameras", "wrist_camera"))
        except BaseException:  # a .partial that cannot be resumed: say so with the arm released
            _release(backend, cameras)
            raise
    kept = "" if writer is None else f"; finished episodes are kept in {writer.partial}"
    code = 0
    try:
        keys = None
        if args.driver == "teach":
            print("teach mode: guide the arm by hand; type c + Enter to close the gripper, o + Enter to open it, "
                  "and a bare Enter to end the episode", file=sys.stderr)
            keys = KeyboardGripper()
        elif not args.dry_run:
            backend.enable()
        start_count = 0 if writer is None else writer.count
        for episode in range(start_count, start_count + args.episodes):
            seed = args.seed + episode
            if args.backend == "sim":
                backend.reset(seed)
            if args.driver == "teach":
                buf = record_guided(backend, cameras, keys, args.rate, max_s=args.max_seconds)
            else:
                state = backend.state()
                start = Target(state.pos, state.rot, -1.0)
                waypoints, speed = load_waypoints(args.waypoints, start)
                buf = drive_episode(backend, cameras, limits, WaypointDriver(waypoints, speed, args.rate, start),
                                    args.rate, max_s=args.max_seconds, dry_run=args.dry_run, log=log, warn=_warn)
                if not args.dry_run:
                    backend.enable()
            if writer is None:
                print(f"episode {episode}: dry run, {len(buf)} ticks, nothing written", file=sys.stderr)
                continue
            if len(buf) < 2:
                log(f"episode {episode}: too short ({len(buf)} ticks), not kept")
                continue
            name = writer.append(buf.demo(seed))
            writer.note_seed(seed + 1)
            print(f"episode {episode}: {len(buf)} ticks written as {name}", file=sys.stderr)
        if writer is not None:
            writer.finish(split_seed=0)
            print(f"wrote {args.out}")
    except (KeyboardInterrupt, Interrupted) as exc:
        print(f"focuspool-xarm: interrupted ({exc}){kept}{' (--resume goes on)' if kept else ''}", file=sys.stderr)
        code = 4
    except (ArmError, RuntimeError, ValueError) as exc:
        print(f"focuspool-xarm: error: {exc}{kept}", file=sys.stderr)
        code = 4
    finally:
        if not args.dry_run:
            backend.stop()
        if writer is not None:
            writer.close()
        _release(backend, cameras)
    return code


if __name__ == "__main__":
    sys.exit(main())
