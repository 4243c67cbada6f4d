"""What it costs per request to send the frames the model was trained on.

Two ways for the model to see its To frames (docs/protocol.md, "History"):
  * ``stored``: the server keeps each session's history; a request brings one frame,
    which is encoded once (the frames the model sees are a request apart);
  * ``history``: the request brings the To - 1 frames of the ticks before its own too;
    all To are encoded, the server keeps nothing.
For each, over a real server (``service.testing.RunningServer``: uvicorn on 127.0.0.1,
HTTP keep-alive, msgpack) on the given bundle: request bytes (raw uint8 and PNG images),
the server's inference time (its ``timing``) and the client's round trip, p50 / p99.
The requests go one at a time, as one robot's would.

    .venv/bin/python benchmarks/frame_history.py                          # the shipped default
    .venv/bin/python benchmarks/frame_history.py --bundle service/xarm7_bundle --calls 300
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from clients.policy import Observation
from clients.protocol import ActRequest, HistoryFrame, encode_image_file, encode_request
from clients.remote import HttpPolicy
from service.testing import RunningServer


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), platform.machine())
    except OSError:
        return platform.machine()


def frames(spec, n: int, seed: int = 0) -> list[Observation]:
    """Smooth synthetic frames of the model's sizes (PNG sizes like a camera's, not like noise)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        images = {}
        for cam in spec.cameras:
            h, w = spec.image_hw[cam]
            y, x = np.mgrid[0:h, 0:w]
            base = (np.stack([x, y, x + y], -1) * 2 + i) % 256
            images[cam] = (base + rng.integers(0, 8, (h, w, 3))).astype(np.uint8)
        state = {k: rng.standard_normal(d).astype(np.float32) * 0.1 for k, d in spec.state}
        out.append(Observation(images=images, state=state, frame_id=i))
    return out


def request_bytes(obs: Observation, earlier: list[Observation] | None, png: bool) -> int:
    def imgs(o):
        return {c: encode_image_file(im) for c, im in o.images.items()} if png else o.images

    history = None if earlier is None else [HistoryFrame(imgs(o), o.state, o.frame_id) for o in earlier]
    return len(encode_request(ActRequest("robot", imgs(obs), obs.state, frame_id=obs.frame_id, history=history)))


def measure(url: str, seq: list[Observation], to: int, mode: str, calls: int) -> dict:
    inference, rtt = [], []
    with HttpPolicy(url, session_id=f"bench-{mode}", attention=False) as policy:
        for i in range(calls + 10):  # 10 warm-up calls
            k = to + i % (len(seq) - to)
            obs = seq[k]
            if mode == "history":
                obs = Observation(**{**obs.__dict__, "history": tuple(seq[k - to + 1:k])})
            t0 = time.perf_counter()
            chunk = policy.act(obs)
            if i >= 10:
                rtt.append((time.perf_counter() - t0) * 1e3)
                inference.append(chunk.timing["inference_ms"])
    pct = lambda v: (float(np.percentile(v, 50)), float(np.percentile(v, 99)))  # noqa: E731
    return {"inference": pct(inference), "round_trip": pct(rtt)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default="service/default_bundle")
    ap.add_argument("--calls", type=int, default=200, help="timed requests per mode (default 200)")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()
    with RunningServer(args.bundle, zenoh_enabled=False, max_age_s=60, warmup_runs=3) as server:
        with HttpPolicy(server.url) as probe:
            spec = probe.spec
        to = spec.n_obs_steps
        seq = frames(spec, 40)
        rows = {mode: measure(server.url, seq, to, mode, args.calls) for mode in ("stored", "history")}
    load1 = os.getloadavg()
    print(f"frame history cost: bundle {args.bundle} (To = {to}), {args.calls} requests per mode over HTTP "
          f"(msgpack, keep-alive), one at a time")
    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores; load average {load0[0]:.2f} before, {load1[0]:.2f} after")
    print("| frames | frames encoded per request | request bytes (raw) | request bytes (PNG) | "
          "server inference p50 / p99 (ms) | round trip p50 / p99 (ms) |")
    print("|---|---|---|---|---|---|")
    obs, earlier = seq[to], seq[1:to]
    for mode, encoded in (("stored", 1), ("history", to)):
        r = rows[mode]
        e = earlier if mode == "history" else None
        print(f"| {mode} | {encoded} | {request_bytes(obs, e, False):,} | {request_bytes(obs, e, True):,} | "
              f"{r['inference'][0]:.2f} / {r['inference'][1]:.2f} | "
              f"{r['round_trip'][0]:.2f} / {r['round_trip'][1]:.2f} |")
    ratio = rows["history"]["round_trip"][0] / rows["stored"]["round_trip"][0]
    print(f"frame history: round trip p50 history / stored = {ratio:.2f}x")


if __name__ == "__main__":
    main()
