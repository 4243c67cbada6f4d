"""Closed-loop parity of one checkpoint, three ways, on the same seeds.

    python -m training.parity --ckpt runs/lift_fp_l2/best --bundle bundles/lift_fp_l2 \\
        --seed-start 500000 --episodes 50 --free-episodes 100 --out runs/parity

1. the torch policy in this process (``training.torch_policy.TorchPolicy``);
2. the exported bundle in this process (``service.local_policy.LocalBundlePolicy``);
3. the bundle behind a running ``focuspool-serve``, driven by the simulator client
   over Zenoh (``clients.remote.ZenohQueryPolicy``).

**Like for like**: all three get the same initial noise for every chunk
(``clients.policy.noise_stream``: it depends on stream, seed and tick only), so their
trajectories agree up to float error; the report counts the episodes that end the
same way (same outcome and same length) as the torch policy's. **Free noise**: each
samples its own noise; the success rates with Wilson intervals over many episodes
say whether export and serving keep the policy's success.

Writes ``OUT/parity.json`` and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from functools import partial
from pathlib import Path

from clients.remote import connect_policy
from clients.sim.episodes import EpisodesResult, run_episodes, sim_executor_config

TOKEN = "parity-token"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Server:
    """``focuspool-serve`` as its own process on loopback ports."""

    def __init__(self, bundle: Path):
        self.http_port, self.zenoh_port = _free_port(), _free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("FOCUSPOOL_")}
        env["FOCUSPOOL_TOKEN"] = TOKEN
        cmd = [sys.executable, "-m", "service.cli", "--bundle", str(bundle), "--http-host", "127.0.0.1",
               "--http-port", str(self.http_port), "--zenoh-listen", self.endpoint, "--no-zenoh-multicast-scouting",
               "--log-level", "warning"]
        self.proc = subprocess.Popen(cmd, env=env)
        deadline = time.time() + 120
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.http_port}/readyz", timeout=1) as r:
                    if r.status == 200:
                        return
            except OSError:
                pass
            if self.proc.poll() is not None or time.time() > deadline:
                self.stop()
                raise RuntimeError("the policy server did not come up")
            time.sleep(0.1)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _torch_factory(ckpt: str, steps: int | None, tag: str):
    import torch

    from .checkpoint import load_policy
    from .torch_policy import TorchPolicy

    torch.set_num_threads(1)
    policy, _ = load_policy(ckpt)
    policy.use_sampler("ddim", steps)  # the bundle's steps: like for like
    return TorchPolicy(policy)


def _bundle_steps(bundle: Path) -> int | None:
    """The DDIM steps unrolled in a bundle's sampler (the torch side samples with the same)."""
    sampler = json.loads((bundle / "manifest.json").read_text()).get("sampler") or {}
    return int(sampler["steps"]) if sampler.get("kind") == "ddim" and sampler.get("steps") else None


def _bundle_factory(bundle: str, tag: str):
    from service.local_policy import LocalBundlePolicy

    return LocalBundlePolicy(bundle, session_id=f"parity-{tag}")


def _served_factory(endpoint: str, tag: str):
    return connect_policy(endpoint, session_id=f"parity-{tag}", token=TOKEN, timeout=10.0)


def _row(res: EpisodesResult) -> dict:
    s = res.summary()
    return {k: s[k] for k in ("episodes", "successes", "success_rate", "ci95", "mean_steps", "mean_steps_success",
                              "failed_episodes", "per_seed")} | {"round_trip_ms": s["executor"]["round_trip_ms"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.parity", description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", required=True)
    p.add_argument("--bundle", required=True, help="the checkpoint exported (focuspool-export --sampler ddim)")
    p.add_argument("--task", default="lift")
    p.add_argument("--robot", default="Panda")
    p.add_argument("--seed-start", type=int, default=500_000)
    p.add_argument("--episodes", type=int, default=50, help="like-for-like episodes (default 50)")
    p.add_argument("--free-episodes", type=int, default=100, help="free-noise episodes per way (default 100)")
    p.add_argument("--noise-stream", type=int, default=1)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--max-steps", type=int, help="step limit per episode (default: the task's horizon)")
    p.add_argument("--out", default="runs/parity")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    server = _Server(Path(a.bundle))
    ways = {
        "torch": partial(_torch_factory, a.ckpt, _bundle_steps(Path(a.bundle))),
        "bundle": partial(_bundle_factory, a.bundle),
        "served": partial(_served_factory, server.endpoint),
    }
    report: dict = {"ckpt": a.ckpt, "bundle": a.bundle, "task": a.task, "robot": a.robot,
                    "noise_stream": a.noise_stream, "like_for_like": {}, "free_noise": {}}
    cfg = sim_executor_config()
    try:
        like_seeds = range(a.seed_start, a.seed_start + a.episodes)
        free_seeds = range(a.seed_start + a.episodes, a.seed_start + a.episodes + a.free_episodes)
        for phase, seeds, noise in (("like_for_like", like_seeds, a.noise_stream), ("free_noise", free_seeds, None)):
            for name, factory in ways.items():
                t0 = time.time()
                res = run_episodes(factory, a.task, a.robot, seeds, workers=a.workers, config=cfg, noise=noise,
                                   max_steps=a.max_steps, progress=True)
                report[phase][name] = _row(res) | {"wall_s": round(time.time() - t0, 1),
                                                   "seeds": [seeds[0], seeds[-1]]}
                (out / "parity.json").write_text(json.dumps(report, indent=2))
    finally:
        server.stop()
    ref = {r["seed"]: (r["success"], r["steps"]) for r in report["like_for_like"]["torch"]["per_seed"]}
    for name in ("bundle", "served"):
        rows = report["like_for_like"][name]["per_seed"]
        report["like_for_like"][name]["same_as_torch"] = sum((r["success"], r["steps"]) == ref[r["seed"]] for r in rows)
        report["like_for_like"][name]["same_outcome_as_torch"] = sum(r["success"] == ref[r["seed"]][0] for r in rows)
    report["load_average"] = os.getloadavg()
    (out / "parity.json").write_text(json.dumps(report, indent=2))
    print(markdown(report))
    return 0


def markdown(report: dict) -> str:
    lines = ["| way | like for like: successes | ends as torch (outcome and length) | free noise: successes | "
             "95% CI | chunk round trip p50 (ms) |", "|---|---|---|---|---|---|"]
    for name in ("torch", "bundle", "served"):
        ll, fr = report["like_for_like"][name], report["free_noise"][name]
        same = "reference" if name == "torch" else f"{ll['same_as_torch']}/{ll['episodes']}"
        lo, hi = fr["ci95"]
        rt = fr["round_trip_ms"]["p50"]
        lines.append(f"| {name} | {ll['successes']}/{ll['episodes']} | {same} | {fr['successes']}/{fr['episodes']} = "
                     f"{fr['success_rate']:.0%} | {lo:.0%}-{hi:.0%} | {rt:.1f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
