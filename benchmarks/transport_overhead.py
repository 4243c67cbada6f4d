"""Transport overhead of the policy server: round trip minus server-side inference.

    python benchmarks/transport_overhead.py [--n 300] [--bundle DIR] [--json out.json]

One client, sequential requests (two views, 84x84 uint8, 10-d state), against a
server subprocess on loopback (its own process, so client and server do not share
a GIL). Per request:

    overhead = round trip - timing.inference_ms   (preprocess + encode + sample + postprocess)
    wire     = round trip - timing.server_ms      (what is outside the server's clock:
                                                   client encode/decode, transport, body read)

Targets (issue 14): p50 overhead <= 1 ms over Zenoh (query/reply), <= 2 ms over HTTP.
Exit status 0 when both are met.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np  # noqa: E402
from percentiles import percentiles  # noqa: E402
from serve_load import ServerProcess, make_bundle  # noqa: E402

from clients import protocol as P  # noqa: E402
from clients.http_client import HttpPolicyClient  # noqa: E402
from clients.zenoh_client import ZenohPolicyClient  # noqa: E402

TARGETS_MS = {"zenoh": 1.0, "http": 2.0}  # issue 14 (issue 6 had 3 ms over HTTP)


def measure(client, n: int, warmup: int, rng) -> dict:
    imgs = [{c: rng.integers(0, 256, (84, 84, 3), dtype=np.uint8) for c in ("agentview", "robot0_eye_in_hand")}
            for _ in range(8)]
    state = {"eef_pos": [0.1, 0.0, 0.9], "eef_rot6d": [1, 0, 0, 0, 1, 0], "gripper": [0.04]}
    rows = []
    for i in range(warmup + n):
        req = P.ActRequest("overhead", imgs[i % len(imgs)], state, timestamp=time.time(), frame_id=i)
        t0 = time.perf_counter()
        resp = client.act(req)
        rtt = (time.perf_counter() - t0) * 1e3
        if i >= warmup:
            t = resp.timing
            rows.append((rtt, t["inference_ms"], t["server_ms"], t["queue_ms"]))
    a = np.asarray(rows)
    return {
        "n": n,
        "rtt_ms": percentiles(a[:, 0], digits=3),
        "inference_ms": percentiles(a[:, 1], digits=3),
        "server_ms": percentiles(a[:, 2], digits=3),
        "queue_ms": percentiles(a[:, 3], digits=3),
        "overhead_ms": percentiles(a[:, 0] - a[:, 1], digits=3),
        "wire_ms": percentiles(a[:, 0] - a[:, 2], digits=3),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=300, help="measured requests per transport")
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--bundle", type=Path, help="bundle to serve (default: a small two-view test bundle)")
    ap.add_argument("--realistic", action="store_true", help="test bundle with a few ms of compute per call")
    ap.add_argument("--intra-op-threads", type=int, default=1)
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()

    bundle = args.bundle or make_bundle(args.realistic)
    server = ServerProcess(bundle, token="overhead-token", extra=["--intra-op-threads", str(args.intra_op_threads)])
    ready_s = server.start()
    rng = np.random.default_rng(0)
    results = {"ready_s": round(ready_s, 2), "bundle": str(bundle)}
    try:
        z = ZenohPolicyClient([server.zenoh_endpoint], namespace="default", token="overhead-token")
        deadline = time.time() + 10
        while True:  # until the peer link and the queryable are up
            try:
                z.model(timeout=1)
                break
            except Exception:
                if time.time() > deadline:
                    raise
        results["zenoh"] = measure(z, args.n, args.warmup, rng)
        z.close()
        h = HttpPolicyClient(server.http_url, token="overhead-token")
        results["http"] = measure(h, args.n, args.warmup, rng)
        hj = HttpPolicyClient(server.http_url, token="overhead-token", fmt="json")
        results["http_json"] = measure(hj, max(50, args.n // 3), 10, rng)
        h.close()
        hj.close()
    finally:
        server.stop()

    ok = True
    results["load_average"] = [load0[0], os.getloadavg()[0]]
    print(f"server ready in {results['ready_s']} s; bundle {bundle}; load average {load0[0]:.2f} before, "
          f"{results['load_average'][1]:.2f} after")
    print(f"{'transport':<11}{'rtt p50':>9}{'infer p50':>11}{'overhead p50':>14}{'p90':>8}{'p99':>8}"
          f"{'wire p50':>10}  target")
    for name in ("zenoh", "http", "http_json"):
        r = results[name]
        target = TARGETS_MS.get(name)
        verdict = ""
        if target is not None:
            passed = r["overhead_ms"]["p50"] <= target
            ok &= passed
            verdict = f"<= {target} ms {'PASS' if passed else 'FAIL'}"
        print(f"{name:<11}{r['rtt_ms']['p50']:>9.3f}{r['inference_ms']['p50']:>11.3f}{r['overhead_ms']['p50']:>14.3f}"
              f"{r['overhead_ms']['p90']:>8.3f}{r['overhead_ms']['p99']:>8.3f}{r['wire_ms']['p50']:>10.3f}  {verdict}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
