"""Scale-out: replicas behind one Zenoh router, each on its own core and its own test
host, robots on another (docs/serving.md, "Fleet").

    python benchmarks/scaleout.py                 # 1 and 2 replicas, counts 8..48, then a failover
    python benchmarks/scaleout.py --quick         # 2 replicas only, fewer counts (under 10 minutes)
    python benchmarks/scaleout.py --no-netns      # everything on loopback (no root, or no ip netns)

Hosts: network namespaces on veth pairs to a bridge in the 198.18.0.0/24 benchmarking
range (the machine's own interface sits on 192.0.2.0/24 here; the script refuses to
run if the range is in use): ``fp-router`` (the router), ``fp-rep<k>`` (replica k),
``fp-robots`` (every robot). Replica k runs on core k (``taskset``); the router and the
robots run on any core, so the robots' CPU share is measured and reported beside
each count. Each replica is ``focuspool-serve`` on the bundle with ``require_history``
and one inference thread; each robot is a process running ``clients.executor`` at
``--rate`` Hz (low water 3, the default frames) against the router's address.

A count *holds* when, over the measured window, no robot had an underrun, a stop or
a failed request and the chunk round trip p99 is at most 100 ms. The failover run puts
``--failover-robots`` robots on two replicas and kills one with SIGKILL halfway: the
robots it stopped and the longest wait any robot had for a chunk around the kill
(against the same figure before the kill). The last line is

    scale-out: replicas=N robots=R held=yes|no failover_stopped=K failover_pause_ms=P

for the largest replica count run (R: the most robots it held, held: whether any
count held).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from percentiles import percentiles  # noqa: E402  (benchmarks/percentiles.py)

SUBNET = "198.18.0"
BRIDGE = "fpbr0"
TOKEN = "scaleout-token"
P99_LIMIT_MS = 100.0
PORT = 7447


# ---------------------------------------------------------------------------------------
# hosts
# ---------------------------------------------------------------------------------------


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


class Hosts:
    """Test hosts: network namespaces on a bridge (or, with ``netns=False``, loopback)."""

    def __init__(self, names: list[str], netns: bool):
        self.netns = netns
        self.addr = {n: (f"{SUBNET}.{10 + i}" if netns else "127.0.0.1") for i, n in enumerate(names)}
        self.names = names

    def up(self) -> None:
        if not self.netns:
            return
        taken = subprocess.run(["ip", "-o", "addr"], capture_output=True, text=True).stdout
        if f" {SUBNET}." in taken:
            raise SystemExit(f"{SUBNET}.0/24 is in use on this machine: pick another range (see ip -o addr)")
        _ip("link", "add", BRIDGE, "type", "bridge")
        _ip("addr", "add", f"{SUBNET}.1/24", "dev", BRIDGE)
        _ip("link", "set", BRIDGE, "up")
        # A Docker engine sets the FORWARD policy to DROP and has bridged frames pass iptables:
        # let the test hosts' traffic through for the run (removed in down())
        subprocess.run(["iptables", "-I", "FORWARD", "-i", BRIDGE, "-o", BRIDGE, "-j", "ACCEPT"], capture_output=True)
        for i, n in enumerate(self.names):
            ns, a, b = f"fp-{n}", f"fpv{i}a", f"fpv{i}b"
            _ip("netns", "add", ns)
            _ip("link", "add", a, "type", "veth", "peer", "name", b)
            _ip("link", "set", a, "master", BRIDGE)
            _ip("link", "set", a, "up")
            _ip("link", "set", b, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{self.addr[n]}/24", "dev", b)
            _ip("-n", ns, "link", "set", b, "up")
            _ip("-n", ns, "link", "set", "lo", "up")

    def down(self) -> None:
        if not self.netns:
            return
        for i, n in enumerate(self.names):
            subprocess.run(["ip", "netns", "del", f"fp-{n}"], capture_output=True)
            subprocess.run(["ip", "link", "del", f"fpv{i}a"], capture_output=True)
        subprocess.run(["ip", "link", "del", BRIDGE], capture_output=True)
        while subprocess.run(["iptables", "-D", "FORWARD", "-i", BRIDGE, "-o", BRIDGE, "-j", "ACCEPT"],
                             capture_output=True).returncode == 0:
            pass

    def run(self, host: str, cmd: list[str], core: int | None = None, **kw) -> subprocess.Popen:
        pre = ["ip", "netns", "exec", f"fp-{host}"] if self.netns else []
        pin = ["taskset", "-c", str(core)] if core is not None else []
        env = {k: v for k, v in os.environ.items() if not k.startswith("FOCUSPOOL_")}
        return subprocess.Popen([*pre, *pin, *cmd], cwd=ROOT, env={**env, "PYTHONPATH": str(ROOT)}, **kw)


@contextmanager
def hosts_up(names: list[str], netns: bool):
    h = Hosts(names, netns)
    h.down()  # leftovers of a killed run
    h.up()
    try:
        yield h
    finally:
        h.down()


# ---------------------------------------------------------------------------------------
# processes
# ---------------------------------------------------------------------------------------


def start_router(h: Hosts) -> tuple[subprocess.Popen, str]:
    endpoint = f"tcp/{h.addr['router']}:{PORT}"
    p = h.run("router", [sys.executable, "-m", "service.zenoh_router", "--listen", endpoint], stdout=subprocess.PIPE,
              text=True)
    assert "routing on" in p.stdout.readline()
    return p, endpoint


def start_replica(h: Hosts, k: int, router: str, bundle: Path, port_base: int) -> subprocess.Popen:
    host, addr = f"rep{k}", h.addr[f"rep{k}"]
    http_port = port_base + k
    cmd = [sys.executable, "-m", "service.cli", "--bundle", str(bundle), "--http-host", addr, "--http-port",
           str(http_port), "--zenoh-listen", f"tcp/{addr}:{PORT + 1 + k}", "--zenoh-connect", router,
           "--server-id", f"replica-{k}", "--require-history", "--intra-op-threads", "1", "--no-ui",
           "--log-level", "warning"]
    env_cmd = ["env", f"FOCUSPOOL_TOKEN={TOKEN}", *cmd]
    p = h.run(host, env_cmd, core=k % (os.cpu_count() or 1))
    deadline = time.time() + 90
    probe = [*(["ip", "netns", "exec", f"fp-{host}"] if h.netns else []), sys.executable, "-c",
             f"import urllib.request; urllib.request.urlopen('http://{addr}:{http_port}/readyz', timeout=1)"]
    while subprocess.run(probe, capture_output=True).returncode != 0:
        assert p.poll() is None, "replica exited"
        assert time.time() < deadline, "replica did not become ready"
        time.sleep(0.3)
    return p


def robot_main(args) -> None:
    """One robot (its own process, in the robots' host): run, then print a JSON line."""
    from robots import SyntheticRobot

    from clients.executor import ChunkExecutor, ExecutorConfig, ExecutorStats, ExecutorStopped
    from clients.policy import PolicyUnavailable
    from clients.remote import connect_policy

    policy = connect_policy(args.address, session_id=f"robot-{args.robot}", namespace="default", token=TOKEN,
                            timeout=2.0, attention=False)
    robot = SyntheticRobot(args.robot)
    ex = ChunkExecutor(policy, ExecutorConfig(rate_hz=args.rate, low_water=3, clock="wall"))
    total, stops, rtt, arrivals, seen = ExecutorStats(), 0, [], [], 0
    try:
        ex.reset()
        while time.time() < args.start_at:  # warm up; the window starts for every robot at once
            try:
                ex.step(robot)
            except (ExecutorStopped, PolicyUnavailable):
                ex.reset()
        ex.reset()
        cpu0, t0 = time.process_time(), time.monotonic()
        while time.monotonic() - t0 < args.duration:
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
        cpu = time.process_time() - cpu0
        print(json.dumps({"robot": args.robot, "rtt": rtt, "underruns": total.underruns, "stops": stops,
                          "failures": total.failures, "arrivals": arrivals, "cpu_s": cpu,
                          "seconds": time.monotonic() - t0}), flush=True)
    finally:
        ex.close()
        policy.close()


def run_robots(h: Hosts, router: str, n: int, args, during=None) -> list[dict]:
    start_at = time.time() + args.warmup + 0.4 * n
    procs = [h.run("robots", [sys.executable, str(HERE / "scaleout.py"), "--robot", str(i), "--address", router,
                              "--start-at", str(start_at), "--duration", str(args.duration), "--rate",
                              str(args.rate)], stdout=subprocess.PIPE, text=True) for i in range(n)]
    if during is not None:
        time.sleep(max(0.0, start_at - time.time()) + args.duration / 2)
        during()
    rows = []
    for p in procs:
        out, _ = p.communicate(timeout=args.duration + args.warmup + 120 + n)
        lines = [ln for ln in out.splitlines() if ln.startswith("{")]
        rows.append(json.loads(lines[-1]) if lines else {"robot": -1, "rtt": [], "underruns": 0, "stops": 1,
                                                          "failures": 0, "arrivals": [], "cpu_s": 0, "seconds": 1})
    return rows


def summarise(rows: list[dict], n: int, replicas: int) -> dict:
    rtt = [x for r in rows for x in r["rtt"]]
    seconds = max(r["seconds"] for r in rows)
    res = {"replicas": replicas, "robots": n, "underruns": sum(r["underruns"] for r in rows),
           "stops": sum(r["stops"] for r in rows), "failures": sum(r["failures"] for r in rows),
           **{f"rtt_{k}_ms": v for k, v in percentiles(rtt, (50, 99), digits=1).items()},
           # the robots' CPU, as a share of the machine's cores over the window
           "robot_cpu_share": round(sum(r["cpu_s"] for r in rows) / seconds / (os.cpu_count() or 1), 3)}
    res["holds"] = not (res["underruns"] or res["stops"] or res["failures"]) and bool(rtt) and \
        res["rtt_p99_ms"] <= P99_LIMIT_MS
    return res


def sweep(h: Hosts, router: str, replicas: int, args) -> list[dict]:
    procs = [start_replica(h, k, router, args.bundle, args.port_base) for k in range(replicas)]
    out = []
    try:
        for n in args.counts:
            r = summarise(run_robots(h, router, n, args), n, replicas)
            out.append(r)
            print(f"{replicas} replica(s), {n:>3} robots: underruns {r['underruns']}, stops {r['stops']}, failures "
                  f"{r['failures']}, round trip p50 {r['rtt_p50_ms']} p99 {r['rtt_p99_ms']} ms, robots' CPU "
                  f"{100 * r['robot_cpu_share']:.0f}% of the machine, holds {r['holds']}", flush=True)
            if not r["holds"] and len(out) >= 2 and not out[-2]["holds"]:
                break  # two counts in a row fail: the larger ones will too
    finally:
        for p in procs:
            p.kill()
            p.wait()
    return out


def failover(h: Hosts, router: str, args) -> dict:
    procs = [start_replica(h, k, router, args.bundle, args.port_base) for k in range(2)]
    killed: list[float] = []

    def kill():
        killed.append(time.time())
        procs[1].kill()

    try:
        rows = run_robots(h, router, args.failover_robots, args, during=kill)
    finally:
        for p in procs:
            p.kill()
            p.wait()
    t = killed[0]

    def longest_gap(lo: float, hi: float) -> float:
        gaps = [b - a for r in rows for a, b in zip(r["arrivals"], r["arrivals"][1:]) if lo <= b and a <= hi]
        return max(gaps) if gaps else float("nan")

    res = summarise(rows, args.failover_robots, 2)
    after, before = longest_gap(t, t + 3.0), longest_gap(t - 5.0, t - 0.5)
    res.update(pause_ms=None if after != after else round(1e3 * after),  # NaN: no chunk came at all
               gap_before_ms=None if before != before else round(1e3 * before))
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=ROOT / "service" / "default_bundle")
    ap.add_argument("--counts", type=int, nargs="+", default=[8, 16, 24, 32, 40, 48])
    ap.add_argument("--replicas", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--duration", type=float, default=15.0, help="measured seconds per count")
    ap.add_argument("--warmup", type=float, default=4.0)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--failover-robots", type=int, default=8)
    ap.add_argument("--port-base", type=int, default=18100)
    ap.add_argument("--quick", action="store_true", help="2 replicas, counts 8 16 24, 10 s each")
    ap.add_argument("--no-netns", dest="netns", action="store_false", help="all hosts on loopback")
    ap.add_argument("--json", type=Path)
    # one robot (internal: the benchmark starts these itself)
    ap.add_argument("--robot", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--address", help=argparse.SUPPRESS)
    ap.add_argument("--start-at", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.robot is not None:
        robot_main(args)
        return 0
    if args.quick:
        args.replicas, args.counts, args.duration = [2], [8, 16, 24], 10.0
    names = ["router", *(f"rep{k}" for k in range(max(args.replicas))), "robots"]
    load0 = os.getloadavg()
    rows, fo = [], {}
    with hosts_up(names, args.netns) as h:
        router_proc, router = start_router(h)
        try:
            for k in args.replicas:
                rows += sweep(h, router, k, args)
            fo = failover(h, router, args)
        finally:
            router_proc.terminate()
            router_proc.wait(10)
    load1 = os.getloadavg()
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "?")
    print(f"\nscale-out: {args.bundle.name}, robots at {args.rate:g} Hz, {args.duration:g} s per count, hosts "
          f"{'network namespaces' if args.netns else 'loopback'}, replica k on core k; CPU {cpu}, "
          f"{os.cpu_count()} cores; load average {load0[0]:.2f} before, {load1[0]:.2f} after")
    print("| replicas | robots | underruns | stops | failures | round trip p50 / p99 (ms) | robots' CPU | holds |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['replicas']} | {r['robots']} | {r['underruns']} | {r['stops']} | {r['failures']} | "
              f"{r['rtt_p50_ms']} / {r['rtt_p99_ms']} | {100 * r['robot_cpu_share']:.0f}% | "
              f"{'yes' if r['holds'] else 'no'} |")
    print(f"failover: {fo['robots']} robots on 2 replicas, one SIGKILLed: stops {fo['stops']}, failed requests "
          f"{fo['failures']}, underruns {fo['underruns']}, longest wait for a chunk after the kill {fo['pause_ms']} ms "
          f"(before it {fo['gap_before_ms']} ms)")
    if args.json:
        args.json.write_text(json.dumps({"load_average": [load0, load1], "cpu": cpu, "netns": args.netns,
                                         "rows": rows, "failover": fo}, indent=2))
    top = max(args.replicas)
    held = [r["robots"] for r in rows if r["replicas"] == top and r["holds"]]
    print(f"scale-out: replicas={top} robots={max(held, default=0)} held={'yes' if held else 'no'} "
          f"failover_stopped={fo['stops']} failover_pause_ms={fo['pause_ms']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
