"""What the operator page costs a robot: chunk round trip with and without one viewer.

    python benchmarks/ui_cost.py [--bundle DIR] [--n 200] [--blocks 4]

A ``focuspool-serve`` subprocess on loopback (its own GIL) with the page on at its
default 2 updates a second; one robot sends sequential Zenoh queries, 20 ms apart
(two 84x84 views, a new frame each time). Blocks of ``--n`` requests alternate
between no viewer and one viewer (an event-stream client reading ``/ui/events`` as
the page does, in a process of its own as a browser would be: in the robot's process
its thread would hold the robot's GIL), so drift of the machine falls on both alike.
Prints the round-trip p50/p99 of each condition and the difference of the p50s.

Target (issue 18): one viewer adds at most 0.5 ms to the p50.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import signal
import sys
import time
from pathlib import Path

import httpx
import numpy as np

from clients.policy import Observation
from clients.remote import connect_policy
from service.testing import free_port, serve_subprocess

TOKEN = "ui-cost-benchmark"
TARGET_MS = 0.5


def _read_events(url: str, events, stop) -> None:
    with httpx.stream("GET", url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30) as resp:
        resp.raise_for_status()
        for line in resp.iter_lines():
            if line.startswith("data: "):
                events.value += 1
            if stop.is_set():
                return


class Viewer:
    """One page's worth of event stream, read by another process until stopped."""

    def __init__(self, url: str):
        ctx = mp.get_context("spawn")
        self._events, self._stop = ctx.Value("i", 0), ctx.Event()
        self._proc = ctx.Process(target=_read_events, args=(url, self._events, self._stop), daemon=True)

    @property
    def events(self) -> int:
        return self._events.value

    def __enter__(self) -> "Viewer":
        self._proc.start()
        deadline = time.time() + 20
        while self.events == 0 and time.time() < deadline:
            time.sleep(0.05)
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._proc.join(5)
        if self._proc.is_alive():
            self._proc.terminate()


def block(policy, n: int, rng: np.random.Generator, frame0: int) -> list[float]:
    state = {"eef_pos": [0.1, 0.0, 0.9], "eef_rot6d": [1, 0, 0, 0, 1, 0], "gripper": [0.04]}
    ms = []
    for i in range(n):
        images = {c: rng.integers(0, 256, (84, 84, 3), dtype=np.uint8) for c in ("agentview", "robot0_eye_in_hand")}
        chunk = policy.act(Observation(images=images, state=state, frame_id=frame0 + i))
        ms.append(chunk.timing["round_trip_ms"])
        time.sleep(0.02)
    return ms


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=Path("service/default_bundle"))
    ap.add_argument("--n", type=int, default=200, help="requests per block")
    ap.add_argument("--blocks", type=int, default=4, help="blocks per condition, alternating")
    args = ap.parse_args(argv)
    http_port, zenoh_port = free_port(), free_port()
    load0 = os.getloadavg()
    proc = serve_subprocess(http_port, zenoh_port, args.bundle, TOKEN)
    try:
        policy = connect_policy(f"tcp/127.0.0.1:{zenoh_port}", session_id="ui-cost", token=TOKEN, namespace="test")
        rng = np.random.default_rng(0)
        block(policy, 20, rng, 0)  # warm-up
        times: dict[str, list[float]] = {"no viewer": [], "one viewer": []}
        events = 0
        frame = 100
        for _ in range(args.blocks):
            times["no viewer"] += block(policy, args.n, rng, frame)
            frame += args.n
            with Viewer(f"http://127.0.0.1:{http_port}/ui/events") as viewer:
                times["one viewer"] += block(policy, args.n, rng, frame)
                events += viewer.events
            frame += args.n
        policy.close()
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(10)
    load1 = os.getloadavg()
    print(f"\n{args.bundle}, Zenoh query, {args.blocks} x {args.n} requests per condition, 20 ms apart; "
          f"the viewer read {events} events; load average {load0[0]:.2f} before, {load1[0]:.2f} after")
    p50 = {}
    for name, v in times.items():
        p50[name] = float(np.percentile(v, 50))
        print(f"  {name:<11} round trip p50 {p50[name]:.2f} ms, p99 {np.percentile(v, 99):.2f} ms")
    added = p50["one viewer"] - p50["no viewer"]
    print(f"one viewer adds {added:+.2f} ms to the p50 (target <= {TARGET_MS} ms): "
          f"{'MET' if added <= TARGET_MS else 'NOT MET'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
