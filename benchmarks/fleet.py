"""Replicas behind one Zenoh router: how many robots one and two replicas hold, and
what a replica's death costs the robots it served (docs/serving.md, "Fleet").

    python benchmarks/fleet.py                                  # default bundle, counts 4..32
    python benchmarks/fleet.py --counts 8 16 24 32 40 --duration 20
    python benchmarks/fleet.py --failover-only --robots 12

A router (``focuspool-router``) and ``--replicas-max`` servers (``focuspool-serve``
with ``require_history``, one inference thread each, ``zenoh_connect`` to the router)
each run in their own process; robots are processes too, each a
``clients.executor.ChunkExecutor`` at ``--rate`` Hz (low water 3, frames as trained:
every request carries the previous tick's frame), talking to the router only. A
count *holds* when, over the measured window, no robot had an underrun or a stop
and the chunk round trip p99 is at most 100 ms (benchmarks/robots.py's rule).

The failover row: ``--robots`` robots on two replicas; one replica is killed with
SIGKILL halfway through. Reported: robots stopped (a hold longer than max_hold_s, or
PolicyUnavailable), failed requests, and the pause: the longest time between two
chunks of any robot around the kill, against the same figure before it.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from robots import P99_LIMIT_MS, TOKEN, SyntheticRobot  # noqa: E402
from serve_load import ROOT, ServerProcess, free_port, percentiles  # noqa: E402

DEFAULT_BUNDLE = HERE.parent / "service" / "default_bundle"


class Router:
    def __init__(self):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.proc = subprocess.Popen([sys.executable, "-m", "service.zenoh_router", "--listen", self.endpoint],
                                     cwd=ROOT, stdout=subprocess.PIPE, text=True)
        assert "routing on" in self.proc.stdout.readline()

    def stop(self):
        self.proc.terminate()
        self.proc.wait(10)


def replica(bundle: Path, router: Router, sid: str) -> ServerProcess:
    return ServerProcess(bundle, token=TOKEN, extra=[
        "--zenoh-connect", router.endpoint, "--server-id", sid, "--require-history", "--namespace", "default",
        "--intra-op-threads", "1", "--no-ui"])


def robot_process(i: int, address: str, rate: float, start_at: float, duration: float, out) -> None:
    from clients.executor import ChunkExecutor, ExecutorConfig, ExecutorStats, ExecutorStopped
    from clients.policy import PolicyUnavailable
    from clients.remote import connect_policy

    policy = connect_policy(address, session_id=f"fleet-robot-{i}", namespace="default", token=TOKEN, timeout=2.0,
                            attention=False)
    robot = SyntheticRobot(i)
    ex = ChunkExecutor(policy, ExecutorConfig(rate_hz=rate, low_water=3, clock="wall"))
    try:
        ex.reset()
        while time.time() < start_at:  # warm up; the measured window starts for everyone at once
            try:
                ex.step(robot)
            except (ExecutorStopped, PolicyUnavailable):
                ex.reset()
        ex.reset()
        total, stops, rtt, arrivals, seen = ExecutorStats(), 0, [], [], 0
        t0 = time.monotonic()
        while time.monotonic() - t0 < duration:
            try:
                ex.step(robot)
            except (ExecutorStopped, PolicyUnavailable):
                stops += 1
                rtt += ex.stats.round_trip_ms[1:]
                total.merge(ex.stats)
                ex.reset()
                seen = 0
                continue
            if ex.stats.chunks != seen:
                seen = ex.stats.chunks
                arrivals.append(time.time())
        rtt += ex.stats.round_trip_ms[1:]
        total.merge(ex.stats)
        out.put({"i": i, "rtt": rtt, "underruns": total.underruns, "stops": stops, "failures": total.failures,
                 "arrivals": arrivals, "replica": getattr(policy.client, "last_replica", None)})
    finally:
        ex.close()
        policy.close()


def run_robots(address: str, n: int, args, during=None) -> list[dict]:
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    start_at = time.time() + args.warmup + 0.5 * n
    procs = [ctx.Process(target=robot_process, args=(i, address, args.rate, start_at, args.duration, out))
             for i in range(n)]
    for p in procs:
        p.start()
    if during is not None:
        time.sleep(max(0.0, start_at - time.time()) + args.duration / 2)
        during()
    rows = [out.get(timeout=args.duration + args.warmup + 60 + n) for _ in procs]
    for p in procs:
        p.join(30)
    return rows


def summarise(rows: list[dict], n: int, replicas: int) -> dict:
    rtt = [x for r in rows for x in r["rtt"]]
    res = {"replicas": replicas, "robots": n, "underruns": sum(r["underruns"] for r in rows),
           "stops": sum(r["stops"] for r in rows), "failures": sum(r["failures"] for r in rows),
           "chunks": len(rtt), "rtt_ms": percentiles(rtt)}
    res["holds"] = not (res["underruns"] or res["stops"] or res["failures"]) and bool(rtt) and \
        res["rtt_ms"]["p99"] <= P99_LIMIT_MS
    return res


def capacity(args, router: Router, replicas: int) -> list[dict]:
    servers = [replica(args.bundle, router, f"replica-{k}") for k in range(replicas)]
    for s in servers:
        s.start()
    out = []
    try:
        for n in args.counts:
            r = summarise(run_robots(router.endpoint, n, args), n, replicas)
            out.append(r)
            print(f"{replicas} replica(s), {n:>3} robots: underruns {r['underruns']}, stops {r['stops']}, "
                  f"failures {r['failures']}, round trip p50 {r['rtt_ms']['p50']} p99 {r['rtt_ms']['p99']} ms, "
                  f"holds {r['holds']}", flush=True)
            if not r["holds"] and len(out) >= 2 and not out[-2]["holds"]:
                break  # two counts in a row fail: the larger ones will too
    finally:
        for s in servers:
            s.stop()
    return out


def failover(args, router: Router) -> dict:
    victim, survivor = replica(args.bundle, router, "victim"), replica(args.bundle, router, "survivor")
    victim.start()
    survivor.start()
    killed: list[float] = []

    def kill():
        killed.append(time.time())
        victim.kill()

    try:
        rows = run_robots(router.endpoint, args.robots, args, during=kill)
    finally:
        victim.stop()
        survivor.stop()
    t_kill = killed[0]

    def longest_gap(lo: float, hi: float) -> float:
        gaps = [b - a for r in rows for a, b in zip(r["arrivals"], r["arrivals"][1:]) if lo <= b and a <= hi]
        return max(gaps) if gaps else float("nan")

    res = summarise(rows, args.robots, 2)
    res.update(pause_s=longest_gap(t_kill, t_kill + 3.0), gap_before_s=longest_gap(t_kill - 5.0, t_kill - 0.5),
               on_survivor=sum(r["replica"] == "survivor" for r in rows))
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=DEFAULT_BUNDLE)
    ap.add_argument("--counts", type=int, nargs="+", default=[4, 8, 12, 16, 24, 32])
    ap.add_argument("--duration", type=float, default=15.0, help="measured seconds per count")
    ap.add_argument("--warmup", type=float, default=4.0)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--robots", type=int, default=8, help="robots in the failover run")
    ap.add_argument("--failover-only", action="store_true")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    load0 = os.getloadavg()
    router = Router()
    try:
        rows = [] if args.failover_only else capacity(args, router, 1) + capacity(args, router, 2)
        fo = failover(args, router)
    finally:
        router.stop()
    load1 = os.getloadavg()
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "?")
    print(f"\nfleet: {args.bundle.name}, robots at {args.rate:g} Hz, {args.duration:g} s per count; CPU {cpu}, "
          f"{os.cpu_count()} cores; load average {load0[0]:.2f} before, {load1[0]:.2f} after")
    if rows:
        print("| replicas | robots | underruns | stops | failures | round trip p50 / p99 (ms) | holds |")
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['replicas']} | {r['robots']} | {r['underruns']} | {r['stops']} | {r['failures']} | "
                  f"{r['rtt_ms']['p50']} / {r['rtt_ms']['p99']} | {'yes' if r['holds'] else 'no'} |")
        best = {k: max([r["robots"] for r in rows if r["replicas"] == k and r["holds"]], default=0) for k in (1, 2)}
        ratio = best[2] / best[1] if best[1] else float("nan")
        print(f"fleet capacity: 1 replica holds {best[1]} robots, 2 replicas {best[2]}: x={ratio:.2f} (target 1.5)")
    print(f"fleet failover: {fo['robots']} robots, one of 2 replicas SIGKILLed: stops {fo['stops']}, failed requests "
          f"{fo['failures']}, underruns {fo['underruns']}, longest wait for a chunk after the kill "
          f"{fo['pause_s']:.3f} s (before it {fo['gap_before_s']:.3f} s), {fo['on_survivor']} robots ended on the "
          "survivor")
    if args.json:
        import json

        args.json.write_text(json.dumps({"load_average": [load0, load1], "cpu": cpu, "rows": rows, "failover": fo},
                                        indent=2))
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))
    sys.exit(main())
