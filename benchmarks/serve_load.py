"""Load test of the policy server on loopback: simulated robots over Zenoh and HTTP.

    python benchmarks/serve_load.py                 # 60 s, 8 robots per transport at 10 Hz
    python benchmarks/serve_load.py --duration 20   # shorter
    python benchmarks/serve_load.py --bundle DIR    # a real bundle instead of the test bundle

Every robot is its own process (robots are separate machines; no shared GIL) and
sends two 84x84 views + state at ``--rate`` Hz, waiting for each chunk (``--reply-timeout``, 1 s):

- ``--robots`` robots over Zenoh (alternately query/reply and streaming obs -> action)
  and ``--robots`` robots over HTTP (msgpack, keep-alive);
- at 30 % of the run a Zenoh and an HTTP "victim" robot send a request and are
  SIGKILLed before the reply, then come back (new process, new connection);
- at 60 % the server is SIGKILLed and started again on the same ports; robots keep
  trying and must resume.

The clock starts once every robot has its first reply. The server-restart window
holds the requests in flight at the kill and those sent from the kill to
``--restart-grace`` seconds after the new server is ready.

Checks (exit status 0 when all hold): outside the server-restart window every
request of every regular robot is answered with a chunk (none lost, none
unanswered, no error) — including while the victims die; every robot, victims
included, gets chunks again after the restart. Reports p50/p99 latency per
transport, the restart downtime and each robot's recovery time.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

import numpy as np  # noqa: E402
from percentiles import percentiles  # noqa: E402  (benchmarks/percentiles.py)

from service.testing import free_port  # noqa: E402

TOKEN = "serve-load-token"
ROOT = HERE.parent


# ---------------------------------------------------------------------------------------
# helpers shared with transport_overhead.py
# ---------------------------------------------------------------------------------------


def make_bundle(realistic: bool = False) -> Path:
    """A two-view 84x84 synthetic bundle (training.synthetic_bundle; needs the onnx package)."""
    import atexit
    import shutil

    from training.synthetic_bundle import write_test_bundle

    root = Path(tempfile.mkdtemp(prefix="focuspool-bench-"))
    atexit.register(shutil.rmtree, root, True)
    path = root / "bundle"
    write_test_bundle(path, realistic=realistic, feature_dim=256 if realistic else 32)
    return path


class ServerProcess:
    """``python -m service.cli`` on loopback ports; restartable on the same ports."""

    def __init__(self, bundle: Path, token: str | None = None, extra: list[str] | None = None):
        self.bundle, self.token, self.extra = bundle, token, list(extra or [])
        self.http_port, self.zenoh_port = free_port(), free_port()
        self.http_url = f"http://127.0.0.1:{self.http_port}"
        self.zenoh_endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 60.0) -> float:
        """Start and wait for /readyz; returns the seconds it took."""
        import urllib.request

        cmd = [sys.executable, "-m", "service.cli", "--bundle", str(self.bundle), "--http-host", "127.0.0.1",
               "--http-port", str(self.http_port), "--zenoh-listen", self.zenoh_endpoint, "--log-level", "warning",
               *self.extra]
        env = {k: v for k, v in os.environ.items() if not k.startswith("FOCUSPOOL_")}
        if self.token:
            env["FOCUSPOOL_TOKEN"] = self.token
        t0 = time.time()
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env)
        while True:
            try:
                with urllib.request.urlopen(self.http_url + "/readyz", timeout=1) as r:
                    if r.status == 200:
                        return time.time() - t0
            except OSError:
                pass
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}")
            if time.time() - t0 > timeout:
                raise RuntimeError("server did not become ready")
            time.sleep(0.05)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.kill()


# ---------------------------------------------------------------------------------------
# robot (child process)
# ---------------------------------------------------------------------------------------


def robot_main(a) -> int:
    from clients import protocol as P
    from clients.errors import ServiceError
    from clients.http_client import HttpPolicyClient
    from clients.zenoh_client import ZenohPolicyClient

    rng = np.random.default_rng(abs(hash(a.robot_id)) % 2**32)
    frames = [{c: rng.integers(0, 256, (84, 84, 3), dtype=np.uint8) for c in ("agentview", "robot0_eye_in_hand")}
              for _ in range(4)]
    out = open(a.out, "a", buffering=1)
    state = {"eef_pos": [0.1, 0.0, 0.9], "eef_rot6d": [1, 0, 0, 0, 1, 0], "gripper": [0.04]}

    def record(i, t_send, lat_ms, outcome, extra=None):
        row = {"robot": a.robot_id, "transport": a.transport, "mode": a.mode, "i": i, "t": t_send,
               "lat_ms": lat_ms, "outcome": outcome}
        if extra:
            row.update(extra)
        out.write(json.dumps(row) + "\n")

    if a.transport == "http":
        client = HttpPolicyClient(a.http_url, token=TOKEN, timeout=a.reply_timeout)
    else:
        client = ZenohPolicyClient([a.zenoh_endpoint], namespace="default", token=TOKEN,
                                   timeout=a.reply_timeout)
    chunks: queue.Queue = queue.Queue()
    if a.mode == "stream":
        client.on_action(a.robot_id, lambda resp, err: chunks.put((resp, err)))
        # until the server's observation subscriber is seen (a fixed wait can be too short on a
        # loaded machine, and a first observation published before it is lost), then a little
        # more for this robot's own chunk subscriber to reach the server
        probe = client.session.declare_publisher(P.obs_key("default", a.robot_id))
        deadline = time.time() + 10
        while not probe.matching_status.matching and time.time() < deadline:
            time.sleep(0.02)
        probe.undeclare()
        time.sleep(0.2)

    period = 1.0 / a.rate
    t_next = time.time()
    i = 0
    stop_file = Path(a.stop_file)
    while not stop_file.exists():
        if a.die_after is not None and i == a.die_after:
            die_mid_request(a, client, frames[0], state)
        req = P.ActRequest(a.robot_id if a.mode != "stream" else None, frames[i % 4], state,
                           timestamp=time.time(), frame_id=i)
        t_send = time.time()
        t0 = time.perf_counter()
        try:
            if a.mode == "stream":
                client.publish(a.robot_id, req)
                resp = wait_chunk(chunks, i, t0 + a.reply_timeout)
            else:
                resp = client.act(req)
            record(i, t_send, (time.perf_counter() - t0) * 1e3, "ok",
                   {"batch": resp.timing.get("batch_size"), "inference_ms": resp.timing.get("inference_ms")})
        except ServiceError as exc:
            record(i, t_send, (time.perf_counter() - t0) * 1e3, exc.code or "error", {"msg": str(exc)[:200]})
        except TimeoutError:
            record(i, t_send, (time.perf_counter() - t0) * 1e3, "unanswered")
        except OSError as exc:
            record(i, t_send, (time.perf_counter() - t0) * 1e3, "connection", {"msg": str(exc)[:200]})
        i += 1
        t_next += period
        delay = t_next - time.time()
        if delay > 0:
            time.sleep(delay)
        else:
            t_next = time.time()  # late: do not burst to catch up
    client.close()
    out.close()
    return 0


def wait_chunk(chunks: queue.Queue, frame_id: int, deadline: float):
    while True:
        left = deadline - time.perf_counter()
        if left <= 0:
            raise TimeoutError
        try:
            resp, err = chunks.get(timeout=left)
        except queue.Empty:
            raise TimeoutError from None
        if err is not None:
            raise err
        if resp.frame_id == frame_id:
            return resp


def die_mid_request(a, client, images, state) -> None:
    """Send a request and SIGKILL this process before the reply can arrive."""
    from clients import protocol as P

    req = P.ActRequest(a.robot_id, images, state, timestamp=time.time(), frame_id=10**6)
    if a.transport == "http":
        conn = client._connection()
        conn.request("POST", "/v1/act", body=P.encode_request(req), headers={
            "Content-Type": P.MSGPACK, "Authorization": f"Bearer {TOKEN}"})
    else:
        client.session.get(P.act_key("default"), lambda reply: None, payload=P.encode_request(req),
                           attachment=P.auth_attachment(TOKEN), timeout=a.reply_timeout)
    os.kill(os.getpid(), signal.SIGKILL)


# ---------------------------------------------------------------------------------------
# orchestration
# ---------------------------------------------------------------------------------------


def spawn_robot(server, robot_id, transport, mode, rate, stop_file, out, reply_timeout,
                die_after=None) -> subprocess.Popen:
    cmd = [sys.executable, __file__, "--_robot", robot_id, "--_transport", transport, "--_mode", mode,
           "--_http-url", server.http_url, "--_zenoh-endpoint", server.zenoh_endpoint, "--rate", str(rate),
           "--_stop-file", str(stop_file), "--_out", str(out), "--reply-timeout", str(reply_timeout)]
    if die_after is not None:
        cmd += ["--_die-after", str(die_after)]
    return subprocess.Popen(cmd, cwd=HERE.parent)


def analyse(rows, events, args) -> tuple[dict, bool]:
    kill_t, ready_t = events["server_killed"], events["server_ready_again"]
    window = (kill_t, ready_t + args.restart_grace)

    def in_window(r) -> bool:
        # sent while the server was down or coming back, or in flight when it was killed
        return window[0] <= r["t"] <= window[1] or (r["t"] < kill_t <= r["t"] + r["lat_ms"] / 1e3)

    report: dict = {"events": events, "restart_window_s": [round(window[0] - events["t0"], 2),
                                                           round(window[1] - events["t0"], 2)]}
    ok = True
    by_transport: dict = {}
    for r in rows:
        by_transport.setdefault(f"{r['transport']}/{r['mode']}", []).append(r)
    for name, rs in sorted(by_transport.items()):
        regular = [r for r in rs if not r["robot"].startswith("victim")]
        outside = [r for r in regular if not in_window(r)]
        bad = [r for r in outside if r["outcome"] != "ok"]
        lat = [r["lat_ms"] for r in outside if r["outcome"] == "ok"]
        inside = [r for r in regular if in_window(r)]
        robots = sorted({r["robot"] for r in rs})
        recovery = {}
        for rob in robots:
            after = [r for r in rs if r["robot"] == rob and r["t"] >= kill_t and r["outcome"] == "ok"]
            recovery[rob] = None if not after else round(min(r["t"] for r in after) - kill_t, 2)
        resumed = all(v is not None for v in recovery.values())
        report[name] = {
            "robots": len(robots), "requests": len(rs), "outside_restart": len(outside),
            "not_ok_outside_restart": len(bad), "not_ok_examples": bad[:5],
            "latency_ms": percentiles(lat, (50, 90, 99), digits=3), "max_ms": round(max(lat), 2) if lat else None,
            "during_restart": {o: sum(1 for r in inside if r["outcome"] == o) for o in {r["outcome"] for r in inside}},
            "recovery_after_kill_s": recovery, "all_resumed": resumed,
            "mean_batch": round(float(np.mean([r.get("batch") or 1 for r in outside if r["outcome"] == "ok"])), 2)
            if lat else None,
        }
        ok &= not bad and resumed and len(outside) > 0
    return report, ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of load (default 60)")
    ap.add_argument("--robots", type=int, default=8, help="robots per transport")
    ap.add_argument("--rate", type=float, default=10.0, help="requests per second per robot")
    ap.add_argument("--transports", default="zenoh,http")
    ap.add_argument("--zenoh-mode", choices=["query", "stream", "mixed"], default="mixed")
    ap.add_argument("--bundle", type=Path)
    ap.add_argument("--realistic", action="store_true", help="test bundle with a few ms of compute per call")
    ap.add_argument("--server-args", default="", help="extra focuspool-serve flags, e.g. '--max-batch 4'")
    ap.add_argument("--restart-grace", type=float, default=3.0,
                    help="seconds after the restarted server is ready that still count as the restart window")
    ap.add_argument("--reply-timeout", type=float, default=1.0,
                    help="seconds a robot waits for its chunk before counting the request unanswered")
    ap.add_argument("--json", type=Path, help="write the report here")
    ap.add_argument("--keep-logs", action="store_true", help="keep the per-request logs even when all checks pass")
    # child-process arguments
    ap.add_argument("--_robot", dest="robot_id")
    ap.add_argument("--_transport", dest="transport")
    ap.add_argument("--_mode", dest="mode")
    ap.add_argument("--_http-url", dest="http_url")
    ap.add_argument("--_zenoh-endpoint", dest="zenoh_endpoint")
    ap.add_argument("--_stop-file", dest="stop_file")
    ap.add_argument("--_out", dest="out")
    ap.add_argument("--_die-after", dest="die_after", type=int)
    args = ap.parse_args(argv)
    if args.robot_id:
        return robot_main(args)

    bundle = args.bundle or make_bundle(args.realistic)
    server = ServerProcess(bundle, token=TOKEN, extra=args.server_args.split())
    ready_s = server.start()
    work = Path(tempfile.mkdtemp(prefix="focuspool-load-"))
    load0 = os.getloadavg()
    stop_file = work / "stop"
    procs: list[subprocess.Popen] = []
    logs: list[Path] = []
    transports = [t.strip() for t in args.transports.split(",") if t.strip()]
    for tr in transports:
        for k in range(args.robots):
            mode = "http" if tr == "http" else ({"query": "query", "stream": "stream"}.get(args.zenoh_mode)
                                                or ("query" if k % 2 == 0 else "stream"))
            logs.append(work / f"{tr}{k}.jsonl")
            procs.append(spawn_robot(server, f"{tr}-{mode}-{k}", tr, mode, args.rate, stop_file, logs[-1],
                                     args.reply_timeout))
    # the clock starts once every robot has had its first reply (process start-up can take
    # seconds on a loaded machine)
    deadline = time.time() + 120
    while not all(f.exists() and f.stat().st_size > 0 for f in logs):
        if time.time() > deadline or any(p.poll() is not None for p in procs):
            stop_file.touch()
            server.stop()
            print("robots did not start", file=sys.stderr)
            return 1
        time.sleep(0.1)
    t0 = time.time()
    events: dict = {"t0": t0, "first_ready_s": round(ready_s, 2)}
    print(f"{len(procs)} robots at {args.rate} Hz for {args.duration:.0f} s; server ready in {ready_s:.2f} s",
          flush=True)

    def at(frac):
        time.sleep(max(0.0, t0 + frac * args.duration - time.time()))

    # victims: die mid-request at 30 %, come back right after
    at(0.3)
    victims = []
    for tr in transports:
        mode = "http" if tr == "http" else "query"
        p = spawn_robot(server, f"victim-{tr}", tr, mode, args.rate, stop_file, work / f"victim-{tr}-1.jsonl",
                        args.reply_timeout, die_after=5)
        victims.append((tr, mode, p))
    for tr, mode, p in victims:
        p.wait(30)
        events[f"victim_{tr}_exit"] = p.returncode  # -9: killed while its request was in flight
        procs.append(spawn_robot(server, f"victim-{tr}", tr, mode, args.rate, stop_file,
                                 work / f"victim-{tr}-2.jsonl", args.reply_timeout))
    events["victims_back"] = time.time()

    # server restart at 60 %
    at(0.6)
    events["server_killed"] = time.time()
    server.kill()
    try:
        events["restart_s"] = round(server.start(), 2)
    except RuntimeError as exc:
        events["restart_error"] = str(exc)
    events["server_ready_again"] = time.time()
    events["downtime_s"] = round(events["server_ready_again"] - events["server_killed"], 2)

    at(1.0)
    # A late restart (a loaded machine) must still leave every robot time to reconnect and
    # be served after the restart window, or "resumed" would be judged on no data.
    time.sleep(max(0.0, events["server_ready_again"] + args.restart_grace + 2.0 - time.time()))
    stop_file.touch()
    for p in procs:
        p.wait(60)
    server.stop()
    rows = []
    for f in sorted(work.glob("*.jsonl")):
        rows += [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
    report, ok = analyse(rows, events, args)
    report["ok"] = ok
    report["load_average"] = [load0[0], os.getloadavg()[0]]
    report["args"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
                      if not k.startswith("_") and k not in ("robot_id", "transport", "mode", "http_url",
                                                             "zenoh_endpoint", "stop_file", "out", "die_after",
                                                             "keep_logs")}

    print(f"server downtime (SIGKILL -> ready): {events['downtime_s']} s; victims exited with "
          f"{[events.get(f'victim_{t}_exit') for t in transports]}")
    print(f"{'transport':<14}{'robots':>7}{'requests':>9}{'not ok*':>9}{'p50 ms':>8}{'p90 ms':>8}{'p99 ms':>8}"
          f"{'max ms':>8}{'batch':>7}  recovery after server kill (s)")
    for name in sorted(k for k in report if "/" in k):
        r = report[name]
        rec = sorted(v for v in r["recovery_after_kill_s"].values() if v is not None)
        rec_s = f"{rec[0]}..{rec[-1]}" if rec else "none"
        if not r["all_resumed"]:
            rec_s += " (NOT ALL RESUMED)"
        lat = r["latency_ms"]
        print(f"{name:<14}{r['robots']:>7}{r['requests']:>9}{r['not_ok_outside_restart']:>9}{lat['p50'] or 0:>8.2f}"
              f"{lat['p90'] or 0:>8.2f}{lat['p99'] or 0:>8.2f}{r['max_ms'] or 0:>8.2f}{r['mean_batch'] or 0:>7}"
              f"  {rec_s}")
        for ex in r["not_ok_examples"]:
            print("    not ok:", ex)
    print("* outside the server-restart window, regular robots (must be 0)")
    print("during the restart window:", {k: report[k]["during_restart"] for k in report if "/" in k})
    print(f"load average {report['load_average'][0]:.2f} before, {report['load_average'][1]:.2f} after")
    print("PASS" if ok else f"FAIL (per-request logs kept in {work})")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2, default=str))
    if ok and not args.keep_logs:
        import shutil

        shutil.rmtree(work, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
