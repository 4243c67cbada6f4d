"""Many robots on one server: synthetic robots that behave as the chunk executor
does, against the real default bundle, swept over the robot count.

    python benchmarks/robots.py                       # 1, 2, 4, 8, 12, 16 robots, 20 s each, Zenoh query
    python benchmarks/robots.py --counts 8 16 --duration 30 --transport http

Each robot is its own process (robots are separate machines: no shared GIL) running
``clients.executor.ChunkExecutor`` on the wall clock at ``--rate`` Hz with
``--low-water`` 3: it observes every control tick (two fresh 84x84 views and the
state), executes one queued action per tick, and requests the next chunk, in the
background, when three actions or fewer remain. The server is ``focuspool-serve``
at its default settings in its own process.

A count *holds* when, over the measured window (after every robot's first chunk),
no robot had an underrun and the chunk round trip p99 is at most 100 ms (issue 14).
The baseline row is the behaviour of the earlier load test (``serve_load.py``): the
same robots requesting a chunk every tick and waiting for it.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

import numpy as np  # noqa: E402
from percentiles import percentiles  # noqa: E402
from serve_load import ServerProcess  # noqa: E402

DEFAULT_BUNDLE = HERE.parent / "service" / "default_bundle"
TOKEN = "robots-bench-token"
P99_LIMIT_MS = 100.0


class SyntheticRobot:
    """Fresh frames every tick (drawn from a pre-made pool: generating noise images
    would cost the robots' CPU, which this machine shares with the server)."""

    def __init__(self, seed: int):
        from clients.policy import Observation

        self._Observation = Observation
        rng = np.random.default_rng(seed)
        self.pool = [{c: rng.integers(0, 256, (84, 84, 3), dtype=np.uint8) for c in ("agentview", "robot0_eye_in_hand")}
                     for _ in range(16)]
        self.k = 0

    def observe(self):
        self.k += 1
        state = {"eef_pos": [0.0, 0.0, 1.0 + 0.001 * (self.k % 50)], "eef_rot6d": [1, 0, 0, 0, -1, 0],
                 "gripper": [0.04]}
        return self._Observation(images=self.pool[self.k % len(self.pool)], state=state, timestamp=time.time(),
                                 frame_id=self.k)

    def apply(self, action) -> None:
        pass


def robot_process(i: int, address: str, mode: str, rate: float, low_water: int, start_at: float, duration: float,
                  out) -> None:
    from clients.executor import ChunkExecutor, ExecutorConfig
    from clients.remote import connect_policy

    policy = connect_policy(address, session_id=f"bench-robot-{i}", namespace="default", token=TOKEN, timeout=2.0,
                            attention=False)
    robot = SyntheticRobot(i)
    try:
        if mode == "per_tick":  # the baseline: a chunk every tick, waited for
            rtt, ticks, late, failed = [], 0, 0, 0
            dt = 1.0 / rate
            while time.time() < start_at:
                try:
                    policy.act(robot.observe())
                except Exception:
                    time.sleep(dt)
            t_next, end = time.monotonic(), time.monotonic() + duration
            while time.monotonic() < end:
                t0 = time.perf_counter()
                try:
                    policy.act(robot.observe())
                    rtt.append((time.perf_counter() - t0) * 1e3)
                except Exception:  # a timeout or an overloaded server
                    failed += 1
                ticks += 1
                t_next += dt
                wait = t_next - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                else:
                    late += 1
            out.put({"i": i, "rtt": rtt, "ticks": ticks, "underruns": late, "seconds": duration, "failures": failed,
                     "stops": 0})
            return
        from clients.executor import ExecutorStats, ExecutorStopped
        from clients.policy import PolicyUnavailable

        ex = ChunkExecutor(policy, ExecutorConfig(rate_hz=rate, low_water=low_water, clock="wall"))
        ex.reset()
        while time.time() < start_at:  # warm up; the measured window starts for everyone at once
            try:
                ex.step(robot)
            except (ExecutorStopped, PolicyUnavailable):  # robots still starting up crowd the CPU
                ex.reset()
        ex.reset()  # the measured window: fresh stats, first chunk waited for as on a real start
        total, stops, rtt = ExecutorStats(), 0, []
        t0 = time.monotonic()
        while time.monotonic() - t0 < duration:
            try:
                ex.step(robot)
            except (ExecutorStopped, PolicyUnavailable):  # a real robot would have stopped here
                stops += 1
                rtt += ex.stats.round_trip_ms[1:]
                total.merge(ex.stats)
                ex.reset()
        rtt += ex.stats.round_trip_ms[1:]  # the first chunk of a start is waited for: not a running round trip
        total.merge(ex.stats)
        out.put({"i": i, "rtt": rtt, "ticks": total.ticks, "underruns": total.underruns, "stops": stops,
                 "seconds": time.monotonic() - t0, "failures": total.failures, "overruns": total.overrun_ticks})
        ex.close()
    finally:
        policy.close()


def run_count(address: str, n: int, mode: str, args) -> dict:
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    start_at = time.time() + args.warmup + 0.5 * n  # spawning takes a moment per robot
    procs = [ctx.Process(target=robot_process, args=(i, address, mode, args.rate, args.low_water, start_at,
                                                     args.duration, out)) for i in range(n)]
    for p in procs:
        p.start()
    rows = [out.get(timeout=args.duration + args.warmup + 60 + n) for _ in procs]
    for p in procs:
        p.join(30)
    rtt = [x for r in rows for x in r["rtt"]]
    ticks = sum(r["ticks"] for r in rows)
    seconds = float(np.mean([r["seconds"] for r in rows]))
    res = {"robots": n, "mode": mode, "underruns": sum(r["underruns"] for r in rows),
           "stops": sum(r.get("stops", 0) for r in rows),
           "failures": sum(r["failures"] for r in rows), "chunks": len(rtt), "rtt_ms": percentiles(rtt, digits=3),
           "tick_hz_per_robot": ticks / n / seconds}
    res["holds"] = res["underruns"] == 0 and res["stops"] == 0 and res["failures"] == 0 and bool(rtt) and \
        res["rtt_ms"]["p99"] <= P99_LIMIT_MS
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=DEFAULT_BUNDLE)
    ap.add_argument("--counts", type=int, nargs="+", default=[1, 2, 4, 8, 12, 16])
    ap.add_argument("--duration", type=float, default=20.0, help="measured seconds per count")
    ap.add_argument("--warmup", type=float, default=4.0)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--low-water", type=int, default=3)
    ap.add_argument("--transport", choices=["zenoh", "http"], default="zenoh")
    ap.add_argument("--baseline-count", type=int, default=8, help="robots in the per-tick baseline row (0: skip)")
    ap.add_argument("--server-arg", action="append", default=[], help="extra focuspool-serve argument (repeatable)")
    ap.add_argument("--json", type=Path, help="write the rows here")
    args = ap.parse_args()
    load0 = os.getloadavg()
    server = ServerProcess(args.bundle, token=TOKEN, extra=args.server_arg)
    server.start()
    address = server.zenoh_endpoint if args.transport == "zenoh" else server.http_url
    rows = []
    try:
        for n in args.counts:
            rows.append(run_count(address, n, "executor", args))
            r = rows[-1]
            print(f"{n:>3} robots: underruns {r['underruns']}, chunk round trip p50 {r['rtt_ms']['p50']} ms "
                  f"p99 {r['rtt_ms']['p99']} ms, {r['tick_hz_per_robot']:.2f} Hz, holds {r['holds']}", flush=True)
        base = run_count(address, args.baseline_count, "per_tick", args) if args.baseline_count else None
    finally:
        server.stop()
    load1 = os.getloadavg()
    print(f"\n{args.bundle.name}, {args.transport}, robots at {args.rate:g} Hz (executor, low_water {args.low_water}), "
          f"{args.duration:g} s measured per count; load average before {load0[0]:.2f}, after {load1[0]:.2f}")
    print(f"{'robots':>6} {'underruns':>9} {'failed':>6} {'chunks':>6} {'rtt p50':>8} {'rtt p99':>8} {'Hz/robot':>8} "
          "holds")
    for r in rows + ([base] if base else []):
        label = f"{r['robots']}" + (" *" if r["mode"] == "per_tick" else "")
        print(f"{label:>6} {r['underruns']:>9} {r['failures']:>6} {r['chunks']:>6} {r['rtt_ms']['p50']:>6.1f}ms "
              f"{r['rtt_ms']['p99']:>6.1f}ms {r['tick_hz_per_robot']:>8.2f} {'yes' if r['holds'] else 'no'}")
    if base:
        print("  * baseline: the same robots requesting a chunk every tick and waiting for it "
              "(underruns = ticks missed)")
    if args.json:
        import json

        args.json.write_text(json.dumps({"load_average": [load0, load1], "rows": rows, "baseline": base}, indent=2))
    held = [r["robots"] for r in rows if r["holds"]]
    best = max(held) if held else 0
    eight = next((r for r in rows if r["robots"] == 8), None)
    print(f"\nlargest robot count that holds (no underrun, p99 <= {P99_LIMIT_MS:g} ms): {best}")
    if eight is not None:
        print(f"target 8 robots: {'MET' if eight['holds'] else 'NOT MET'}; moonshot 16: "
              f"{'MET' if 16 in held else 'NOT MET'}")
    return 0 if eight is None or eight["holds"] else 1


if __name__ == "__main__":
    sys.exit(main())
