"""What it costs per request to send the model its earlier frames.

Three ways for the model to see its To = 2 frames (docs/protocol.md, "History"):
  * ``server``: the server keeps each session's history; a request brings one frame,
    which is encoded once;
  * ``request``: the request brings the previous request's frame too; the server's frame
    cache still holds it, so one frame is encoded, and the server keeps nothing;
  * ``tick``: the request brings the previous control tick's frame, which the server
    has never seen: two frames are encoded.
For each, over a real server (``service.testing.RunningServer``: uvicorn on 127.0.0.1,
HTTP keep-alive, msgpack) on the given bundle: request bytes (raw uint8 and PNG images),
frames encoded per request, the server's inference time (its ``timing``) and the client's
round trip, p50 / p99. Requests go one at a time, as one robot's would; every frame is
new (no frame comes twice except as the ``request`` mode's earlier frame).

    .venv/bin/python benchmarks/frame_history.py                          # the shipped default
    .venv/bin/python benchmarks/frame_history.py --bundle service/xarm7_bundle --calls 300
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import httpx
import numpy as np

from clients.policy import Observation
from clients.protocol import ActRequest, HistoryFrame, encode_image_file, encode_request
from clients.remote import HttpPolicy
from service.testing import RunningServer, metric_value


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


MODES = ("server", "request", "tick")


def measure(url: str, seq: list[Observation], mode: str, calls: int) -> dict:
    """``seq`` holds 2 (calls + 10) fresh frames: request i sends frame 2i, with frame
    2i - 2 (``request``) or 2i - 1 (``tick``) as its earlier frame."""
    inference, rtt = [], []
    with HttpPolicy(url, session_id=f"bench-{mode}", attention=False) as policy:
        for i in range(1, calls + 10):  # the first 10 are warm-up
            obs = seq[2 * i]
            if mode != "server":
                obs = Observation(**{**obs.__dict__, "history": (seq[2 * i - (2 if mode == "request" else 1)],)})
            t0 = time.perf_counter()
            chunk = policy.act(obs)
            if i > 10:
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
        rows = {}
        for k, mode in enumerate(MODES):  # fresh frames for each mode: nothing cached from another
            before = metric_value(httpx.get(f"{server.url}/metrics").text, "focuspool_encoder_frames")
            rows[mode] = measure(server.url, frames(spec, 2 * (args.calls + 10), seed=k), mode, args.calls)
            after = metric_value(httpx.get(f"{server.url}/metrics").text, "focuspool_encoder_frames")
            rows[mode]["encoded"] = (after - before) / (args.calls + 9)
    load1 = os.getloadavg()
    print(f"frame history cost: bundle {args.bundle} (To = {spec.n_obs_steps}), {args.calls} requests per mode "
          "over HTTP (msgpack, keep-alive), one at a time")
    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores; load average {load0[0]:.2f} before, {load1[0]:.2f} after")
    print("| frames | frames encoded per request | request bytes (raw) | request bytes (PNG) | "
          "server inference p50 / p99 (ms) | round trip p50 / p99 (ms) |")
    print("|---|---|---|---|---|---|")
    seq = frames(spec, 2)
    for mode in MODES:
        r = rows[mode]
        e = None if mode == "server" else [seq[0]]
        print(f"| {mode} | {r['encoded']:.2f} | {request_bytes(seq[1], e, False):,} | "
              f"{request_bytes(seq[1], e, True):,} | {r['inference'][0]:.2f} / {r['inference'][1]:.2f} | "
              f"{r['round_trip'][0]:.2f} / {r['round_trip'][1]:.2f} |")
    for mode in ("request", "tick"):
        print(f"frame history: round trip p50 {mode} / server = "
              f"{rows[mode]['round_trip'][0] / rows['server']['round_trip'][0]:.2f}x")


if __name__ == "__main__":
    main()
