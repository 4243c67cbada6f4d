"""``focuspool-sim``: closed-loop robosuite episodes against a running policy server.

    focuspool-sim --server tcp/127.0.0.1:7447 --episodes 20                 # Zenoh query
    focuspool-sim --server tcp/127.0.0.1:7447 --stream --episodes 20        # Zenoh stream
    focuspool-sim --server http://127.0.0.1:8000 --episodes 20              # HTTP

Prints the success rate with its 95% Wilson interval, episode lengths, the chunk
round trip (p50/p99), underruns and the measured delay, and writes the same as JSON.
"""

from __future__ import annotations

import argparse
import os
import re
import socket
import sys
from functools import partial
from pathlib import Path

from ..cli_support import add_debug_flag, run_cli
from ..files import write_json_atomic
from ..remote import check_address, connect_policy, is_http_address

DEFAULT_SEED_START = 300_000  # apart from training's 100000+ and focuspool-eval's 200000+


def _remote_policy(address: str, stream: bool, namespace: str, token: str | None, timeout: float, prefix: str,
                   attention: bool, tag: str):
    return connect_policy(address, session_id=f"{prefix}-{tag}", stream=stream, namespace=namespace, token=token,
                          timeout=timeout, attention=attention)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="focuspool-sim",
        description="Run simulated robots (robosuite) closed-loop against a running policy server and report the "
        "success rate (95% Wilson interval), episode lengths, chunk round trip p50/p99, underruns and delay.",
        epilog="Server address forms: http://HOST:PORT (HTTP), or a Zenoh locator tcp/HOST:PORT "
        "(also udp/, tls/, quic/, ws/, unixsock-stream/PATH; several comma-separated). Zenoh uses query/reply "
        "unless --stream is given.",
    )
    p.add_argument("--server", default=os.environ.get("FOCUSPOOL_SERVER", "tcp/127.0.0.1:7447"),
                   help="server address (default: $FOCUSPOOL_SERVER or tcp/127.0.0.1:7447)")
    p.add_argument("--stream", action="store_true", help="Zenoh stream mode: publish frames, receive chunks")
    p.add_argument("--namespace", default=os.environ.get("FOCUSPOOL_NAMESPACE", "default"),
                   help="the server's Zenoh namespace (default: default)")
    p.add_argument("--token", default=None, help="access token (default: $FOCUSPOOL_TOKEN)")
    p.add_argument("--task", default="lift", help="lift, stack, pickplacecan, square, stack_three (default lift)")
    p.add_argument("--robot", default="Panda", help="Panda or XArm7 (default Panda)")
    p.add_argument("--episodes", type=int, default=20, help="episodes, one seed each (default 20)")
    p.add_argument("--seed-start", type=int, default=DEFAULT_SEED_START,
                   help=f"first seed; seeds are consecutive (default {DEFAULT_SEED_START})")
    p.add_argument("--workers", type=int, default=1, help="simulated robots in parallel, one process each (default 1)")
    p.add_argument("--max-steps", type=int, help="step limit per episode (default: the task's horizon)")
    p.add_argument("--clock", choices=["stepped", "wall"], default="stepped",
                   help="stepped: the simulation waits for each chunk (default); wall: run as a real robot would, "
                   "one tick every 1/--rate s with requests in the background")
    p.add_argument("--rate", type=float, help="control rate in Hz: wall clock only, default 10 (the stepped "
                   "clock runs at robosuite's 20)")
    p.add_argument("--low-water", type=int,
                   help="request the next chunk when at most this many actions remain (default: 3 wall; stepped 0, "
                   "or the --delay-ms delay in ticks without --synchronous, plus 3 with a prefix)")
    p.add_argument("--blend", type=float, help="blend overlapping chunks with temporal-ensembling decay M "
                   "(default: a new chunk replaces the queue)")
    p.add_argument("--delay-ms", type=float, help="stepped clock: run as a real robot would, the simulation "
                   "advancing while each chunk is in flight, for an injected delay of MS (in whole ticks); with "
                   "--synchronous the simulation pauses for it instead")
    p.add_argument("--delay-jitter-ms", type=float, default=0.0,
                   help="normal jitter (standard deviation) of the injected delay, seeded per episode (default 0)")
    p.add_argument("--delay-seed", type=int, default=0, help="seed of the delay jitter (default 0)")
    p.add_argument("--delay-measured", action="store_true",
                   help="stepped clock: delay each chunk by its real round trip (rounded up to ticks)")
    p.add_argument("--synchronous", action="store_true",
                   help="stepped clock: the simulation pauses while a chunk is computed; the pauses count in the "
                   "episode time")
    p.add_argument("--prefix", choices=["off", "hard", "soft"], default="off",
                   help="prefix-conditioned sampling (Real-Time Chunking): send the queued actions with each "
                   "request so the new chunk continues them (falls back to plain requests for a model without it)")
    p.add_argument("--frames", choices=["tick", "request", "server"], default="request",
                   help='earlier frames sent with each request: "request" (default), the last requests\'; "tick", '
                   'the last control ticks\' (the spacing of training windows); "server": none, '
                   'the server keeps the history (one server only). docs/protocol.md, "History"')
    p.add_argument("--rows", type=int, help="rows of each chunk to queue (default: the model's n_action_steps; "
                   "long delays need more, up to the rest of the horizon)")
    p.add_argument("--underrun", choices=["hold", "stop"], default="hold",
                   help="with no action for a tick: hold the last target (default) or stop the episode")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for one chunk (default 5)")
    p.add_argument("--noise-stream", type=int, metavar="N",
                   help="send each chunk's initial noise from stream N (depends on stream, seed and tick only), so "
                   "runs against different servers or bundles are like for like (default: the server draws it)")
    p.add_argument("--videos", type=int, default=0, help="record the first N episodes as MP4 with attention overlays")
    p.add_argument("--out", default="runs/sim", help="where summary.json and videos/ go (default runs/sim)")
    p.add_argument("--session-prefix", default="sim-" + re.sub(r"[^A-Za-z0-9_.:-]", "-", socket.gethostname())[:40],
                   help="session ids are PREFIX-<pid of the simulator process> (default sim-HOSTNAME), so that "
                   "concurrent runs never share a session")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_debug_flag(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    return run_cli("focuspool-sim", lambda: _main(args), args.debug)


def _main(args: argparse.Namespace) -> int:
    token = args.token if args.token is not None else os.environ.get("FOCUSPOOL_TOKEN")
    try:
        if args.episodes < 1 or args.workers < 1:
            raise ValueError("--episodes and --workers must be at least 1")
        check_address(args.server, args.stream)
        from ..executor import delay_ticks
        from .env import CONTROL_FREQ, canonical_robot, canonical_task
        from .episodes import sim_executor_config

        task, robot = canonical_task(args.task), canonical_robot(args.robot)
        wall = args.clock == "wall"
        if not wall and args.rate is not None and args.rate != CONTROL_FREQ:
            # each stepped tick is one robosuite step: another rate would only rescale delays and times
            raise ValueError(f"--rate {args.rate:g}: the stepped clock ticks once per robosuite step "
                             f"({CONTROL_FREQ} Hz); another rate needs --clock wall")
        rate = args.rate or (10.0 if wall else float(CONTROL_FREQ))
        low_water = args.low_water
        if low_water is None:  # request early enough that the chunk comes before the queue runs dry
            delayed = args.delay_ms is not None and not args.synchronous
            low_water = 3 if wall else (delay_ticks(args.delay_ms, rate) if delayed else 0)
            if args.prefix != "off" and not wall:
                low_water += 3  # a prefix needs committed actions still queued when the request goes
        config = sim_executor_config(
            clock=args.clock, rate_hz=rate, low_water=low_water,
            blend=args.blend, underrun=args.underrun, delay_ms=args.delay_ms,
            delay_jitter_ms=args.delay_jitter_ms, delay_seed=args.delay_seed, delay_measured=args.delay_measured,
            synchronous=args.synchronous, prefix=args.prefix, rows=args.rows, frames=args.frames)
    except ValueError as exc:
        print(f"focuspool-sim: error: {exc}", file=sys.stderr)
        return 2
    factory = partial(_remote_policy, args.server, args.stream, args.namespace, token, args.timeout,
                      args.session_prefix, True)
    # Fail fast, with the server's own words, when it cannot be reached or refuses us.
    try:
        probe = factory(f"probe{os.getpid()}")
        try:
            spec = probe.spec
        finally:
            probe.close()
    except Exception as exc:
        print(f"focuspool-sim: error: cannot reach a policy server at {args.server}: {type(exc).__name__}: {exc}",
              file=sys.stderr)
        return 3
    if spec.trained is False:
        print(f"focuspool-sim: note: the server's model {spec.name!r} is an untrained placeholder", file=sys.stderr)
    from .episodes import run_episodes

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = range(args.seed_start, args.seed_start + args.episodes)
    result = run_episodes(factory, task, robot, seeds, workers=args.workers, config=config,
                          max_steps=args.max_steps, video_dir=str(out / "videos") if args.videos else None,
                          videos=args.videos, progress=not args.no_progress, noise=args.noise_stream)
    summary = {
        "server": args.server,
        "transport": "http" if is_http_address(args.server) else ("zenoh_stream" if args.stream else "zenoh_query"),
        "model": {"name": spec.name, "version": spec.version, "trained": spec.trained},
        "clock": config.clock, "rate_hz": config.rate_hz, "low_water": config.low_water, "blend": config.blend,
        "delay_ms": config.delay_ms, "delay_jitter_ms": config.delay_jitter_ms, "prefix": config.prefix,
        "synchronous": config.synchronous, "rows": config.rows,
        "underrun": config.underrun, "seed_start": args.seed_start, "noise_stream": args.noise_stream,
        **result.summary(),
    }
    write_json_atomic(out / "summary.json", summary, indent=2)
    print(report(summary))
    print(f"per-seed results in {out / 'summary.json'}")
    if result.aborted:
        print(f"focuspool-sim: error: stopped early, the policy server became unavailable ({result.aborted})",
              file=sys.stderr)
        return 3
    return 0


def report(s: dict) -> str:
    ex = s["executor"]
    rt, dl = ex["round_trip_ms"], ex["delay_ms"]
    lo, hi = s["ci95"]

    def ms(v):
        return "n/a" if v is None else f"{v:.1f}"

    lines = [
        f"{s['task']}/{s['robot']} via {s['transport']} ({s['model']['name']}): success {s['successes']}/"
        f"{s['episodes']} = {s['success_rate']:.1%} (95% CI {lo:.1%}-{hi:.1%})",
        f"  episode steps: mean {s['mean_steps']:.0f}, min {s['steps']['p0'] or 0:.0f}, "
        f"max {s['steps']['p100'] or 0:.0f}"
        + (f"; successes {s['mean_steps_success']:.0f}" if s["mean_steps_success"] else ""),
        f"  chunks {ex['chunks']}: round trip p50 {ms(rt['p50'])} ms, p99 {ms(rt['p99'])} ms; delay p50 "
        f"{ms(dl['p50'])} "
        f"ms ({ex['delay_ticks_mean'] or 0:.2f} ticks mean), {ex['dropped_steps']} stale steps dropped, "
        f"{ex['blended_steps']} blended",
        f"  underruns {ex['underruns']} ({(ex.get('underruns_per_min') or 0):.1f}/min at {s['rate_hz']:g} Hz), "
        f"failed requests {ex['failures']}, overrun ticks {ex['overrun_ticks']}",
        f"  mean episode time {s.get('mean_time_s', 0):.2f} s (paused {ex.get('paused_s', 0):.1f} s in all); "
        f"jump at chunk boundaries {1e3 * (ex.get('boundary_jump_m_mean') or 0):.1f} mm mean, jerk "
        f"{ex.get('jerk_mean') or 0:.1f} m/s^3 mean; {ex.get('prefix_requests', 0)} requests with a prefix",
    ]
    if s.get("stopped_episodes"):
        lines.append(f"  {s['stopped_episodes']} episode(s) stopped by the executor (counted as failures)")
    if s.get("failed_episodes"):
        lines.append(f"  {s['failed_episodes']} episode(s) ended by an error (not counted): {s['aborted']}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
