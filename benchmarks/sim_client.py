"""The simulator client as a real robot runs: a wall-clock control loop at 10 Hz
against a policy server with the cpu-preset bundle, over Zenoh (query and stream)
and HTTP, in one run.

    .venv/bin/python benchmarks/sim_client.py                      # default bundle, 3 x 200 steps each
    .venv/bin/python benchmarks/sim_client.py --bundle bundles/lift_fp_l2 --episodes 5

For each transport it prints the chunk round trip (p50/p99, the time ``act`` took),
the measured delay (observation sent -> chunk back, and in ticks until the chunk
joined the queue), stale steps dropped, underruns per minute and overrun ticks. The
stepped-clock row is the reference: the same episodes with the simulation waiting
for every chunk, i.e. a robot that never has to move while inference runs.

The server runs as its own process (``python -m service.cli``) and the robot in
this one, so on 2 cores they share the CPU with the simulator's renderer as a robot
computer and a policy server on one machine would.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from functools import partial
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]

from serve_load import ServerProcess  # noqa: E402

from clients.remote import connect_policy  # noqa: E402
from clients.sim.episodes import run_episodes, sim_executor_config  # noqa: E402

TOKEN = "sim-bench-token"


def _factory(address: str, stream: bool, tag: str):
    return connect_policy(address, session_id=f"bench-{tag}", stream=stream, token=TOKEN, timeout=5.0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", default=str(ROOT / "service" / "default_bundle"))
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--max-steps", type=int, default=200, help="ticks per episode (Lift's horizon: 200)")
    p.add_argument("--rate", type=float, default=10.0)
    p.add_argument("--low-water", type=int, default=3)
    p.add_argument("--seed-start", type=int, default=400_000)
    p.add_argument("--json", help="also write the summaries to this file")
    a = p.parse_args(argv)

    server = ServerProcess(Path(a.bundle), token=TOKEN, extra=["--no-zenoh-multicast-scouting"])
    server.start()
    rows = []
    try:
        seeds = range(a.seed_start, a.seed_start + a.episodes)
        runs = [
            ("zenoh query, stepped (reference)", server.zenoh_endpoint, False, "stepped"),
            ("zenoh query, wall clock", server.zenoh_endpoint, False, "wall"),
            ("zenoh stream, wall clock", server.zenoh_endpoint, True, "wall"),
            ("http, wall clock", server.http_url, False, "wall"),
        ]
        for name, address, stream, clock in runs:
            cfg = sim_executor_config(clock=clock, rate_hz=a.rate if clock == "wall" else None,
                                      low_water=a.low_water if clock == "wall" else 0)
            res = run_episodes(partial(_factory, address, stream), "lift", "Panda", seeds, config=cfg,
                               max_steps=a.max_steps, stop_on_error=True)
            s = res.summary()
            rows.append((name, s))
            if res.aborted:
                print(f"{name}: aborted: {res.aborted}", file=sys.stderr)
    finally:
        server.stop()

    load = os.getloadavg()
    print(f"\nsimulator client, Lift/Panda, {a.episodes} episodes x {a.max_steps} ticks, bundle {Path(a.bundle).name}, "
          f"low water {a.low_water}; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    head = (f"{'run':34s} {'Hz':>5s} {'chunks':>6s} {'rtt p50':>8s} {'rtt p99':>8s} {'delay p50':>9s} "
            f"{'delay p99':>9s} {'ticks':>5s} {'dropped':>7s} {'underruns/min':>13s} {'overruns':>8s} {'success':>7s}")
    print(head)
    print("-" * len(head))
    for name, s in rows:
        ex = s["executor"]
        rt, dl = ex["round_trip_ms"], ex["delay_ms"]
        print(f"{name:34s} {_rate(name, a):>5s} {ex['chunks']:6d} {rt['p50']:8.1f} "
              f"{rt['p99']:8.1f} {dl['p50']:9.1f} {dl['p99']:9.1f} {ex['delay_ticks_mean'] or 0:5.2f} "
              f"{ex['dropped_steps']:7d} {ex.get('underruns_per_min') or 0:13.2f} {ex['overrun_ticks']:8d} "
              f"{s['successes']:3d}/{s['episodes']:<3d}")
    if a.json:
        Path(a.json).write_text(json.dumps({"load_average": load, "rate_hz": a.rate, "low_water": a.low_water,
                                            "runs": {name: s for name, s in rows}}, indent=2))
    print("rtt: act() as the robot saw it; delay: observation sent -> chunk back (ms) and -> joined the queue "
          "(ticks, mean); dropped: rows whose tick had passed (latency compensation); ms")
    return 0


def _rate(name: str, a) -> str:
    return "sim" if "stepped" in name else f"{a.rate:g}"


if __name__ == "__main__":
    sys.exit(main())
