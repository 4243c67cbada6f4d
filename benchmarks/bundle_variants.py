"""Faster bundles against the one they replace: chunk latency and closed-loop
success on the same held-out seeds, in one run.

    python benchmarks/bundle_variants.py REFERENCE VARIANT [VARIANT ...] [--episodes 50] [--seed-start 700000]

Each bundle is timed with ``service.runtime.PolicyRuntime`` at the server's default
settings (one intra-op thread, batch 1, a new frame every call; the bundles'
calls are interleaved so that they share the machine's state), then run on the
Lift task for ``--episodes`` episodes (``clients.sim.episodes.run_episodes`` with
the bundle in-process, 2 simulator processes, the server's own noise) on the same
seeds. A variant is accepted when its success rate lies inside the 95% Wilson
interval of the reference's (issue 14: a change to what a policy computes needs a
closed-loop check on held-out seeds); one above the interval is reported as such.

The latency columns here come from calls interleaved across all the bundles, which
also means each call finds the caches full of the other bundles' weights: compare
them with each other, and take standalone figures from benchmarks/latency.py.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np  # noqa: E402

CAMS = ("agentview", "robot0_eye_in_hand")


def _factory(bundle: str, tag: str):
    from service.local_policy import LocalBundlePolicy

    return LocalBundlePolicy(bundle, session_id=f"variants-{tag}")


def latency(bundles: list[Path], calls: int) -> dict[str, dict]:
    from service.runtime import PolicyRuntime

    rts = {str(b): PolicyRuntime(b, warmup_runs=3) for b in bundles}
    rng = np.random.default_rng(0)
    frames = [{c: rng.integers(0, 256, (84, 84, 3), dtype=np.uint8) for c in CAMS} for _ in range(16)]
    state = np.zeros(10, np.float32)
    ms: dict[str, list] = {k: [] for k in rts}
    parts: dict[str, dict[str, list]] = {k: {"encode_ms": [], "sample_ms": []} for k in rts}
    for i in range(calls + 10):
        for k, rt in rts.items():
            t0 = time.perf_counter()
            res = rt.act("bench", frames[i % len(frames)], state, frame_id=i)
            if i >= 10:
                ms[k].append((time.perf_counter() - t0) * 1e3)
                for p in parts[k]:
                    parts[k][p].append(res.timing[p])
    out = {}
    for k, rt in rts.items():
        out[k] = {"p50": float(np.percentile(ms[k], 50)), "p99": float(np.percentile(ms[k], 99)),
                  **{p: float(np.percentile(v, 50)) for p, v in parts[k].items()}}
        rt.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundles", nargs="+", type=Path, help="the reference bundle first, then the variants")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed-start", type=int, default=700_000, help="held-out seeds (training 100000+, "
                    "evaluation 200000+, focuspool-sim 300000+, parity 500000+, quickstart 600000+)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--calls", type=int, default=200, help="timed calls per bundle")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()
    from clients.sim.episodes import run_episodes
    from clients.stats import wilson_interval

    load0 = os.getloadavg()
    lat = latency(args.bundles, args.calls)
    load1 = os.getloadavg()
    seeds = range(args.seed_start, args.seed_start + args.episodes)
    rows = []
    for b in args.bundles:
        manifest = json.loads((b / "manifest.json").read_text())
        t0 = time.time()
        res = run_episodes(partial(_factory, str(b)), "lift", "Panda", seeds, workers=args.workers, progress=True)
        s = res.summary()
        rows.append({"bundle": str(b), "name": manifest["name"], "sampler": manifest["sampler"],
                     "precision": manifest.get("precision", {"encoder": "float32", "sampler": "float32"}),
                     "latency_ms": lat[str(b)], "successes": s["successes"], "episodes": s["episodes"],
                     "ci95": s["ci95"], "minutes": (time.time() - t0) / 60})
    ref = rows[0]
    lo, hi = wilson_interval(ref["successes"], ref["episodes"])
    print(f"\nlatency: PolicyRuntime defaults (1 thread), batch 1, {args.calls} calls each, interleaved; load average "
          f"{load0[0]:.2f} before, {load1[0]:.2f} after; closed loop: Lift/Panda, seeds {args.seed_start}.."
          f"{args.seed_start + args.episodes - 1}, {args.workers} workers")
    print(f"{'bundle':<34} {'sampler':<8} {'encoder':<8} {'p50':>7} {'p99':>7} {'encode':>7} {'sample':>7} "
          f"{'success':>8} {'95% CI':>13}  accepted")
    for r in rows:
        rate = r["successes"] / r["episodes"]
        ok = "reference" if r is ref else ("yes" if lo <= rate <= hi else
                                           ("yes (above the interval)" if rate > hi else "NO"))
        r["accepted"] = ok
        L = r["latency_ms"]
        print(f"{r['name'][:34]:<34} {r['sampler']['kind']}-{r['sampler']['steps']:<3} {r['precision']['encoder']:<8} "
              f"{L['p50']:>5.1f}ms {L['p99']:>5.1f}ms {L['encode_ms']:>5.1f}ms {L['sample_ms']:>5.1f}ms "
              f"{r['successes']:>3}/{r['episodes']:<4} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]  {ok}")
    if args.json:
        args.json.write_text(json.dumps({"load_average": [load0, load1], "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
