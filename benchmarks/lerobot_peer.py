"""The shipped bundles against LeRobot's DiffusionPolicy at matched sizes (issue 30).

LeRobot is the peer a user would pick. It is not a dependency: its pins on torch and
torchvision exclude this project's torch. So it runs in its own virtualenv, and this
script drives that interpreter with ``--lerobot-python``. Without that option it uses
the current interpreter if ``lerobot`` imports there, and stops with the set-up
commands if not. It never reports a figure it did not measure.

    .venv/bin/python benchmarks/lerobot_peer.py --lerobot-python ../lerobot-venv/bin/python

One run measures both sides on the same machine, batch 1. Matched sizes:
- two 84x84 cameras cropped to 76x76, two observation steps, a 16-step chunk with 8
  executed;
- LeRobot's UNet at the shipped head's widths (``down_dims``, kernel, groups, step
  embedding), random weights, with its own vision encoder as configured (one ResNet-18
  with spatial softmax per camera, group norm).

Per call, LeRobot's `generate_actions` encodes the whole two-frame window, as its
`select_action` does whenever its action queue runs empty. The runtime's frame cache
encodes only the new frame, as the server does; that is part of what is compared.
LeRobot is timed at 1 and 2 threads; onnxruntime runs on 1, as the server does. The
two sides alternate over ``--rounds`` rounds, and each row keeps its best p50 (every
round's is printed beside it). Lines printed:

    peer: lerobot 0.4.4 ddim-5 threads=1 p50=33.1 ms p99=35.0 ms (rounds [33.1, 34.0])
    ours: lift-panda-focuspool-l2 ddim-5 p50=7.6 ms p99=9.1 ms (rounds [7.6, 7.9])
    ratio: lift-panda-focuspool-l2 against lerobot ddim-5 per thread x=4.4
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from percentiles import percentiles  # beside this script; numpy only, so LeRobot's interpreter imports it too

REPO = Path(__file__).resolve().parents[1]
CAMS = ("agentview", "robot0_eye_in_hand")
SETUP = """LeRobot is not importable here. Give it its own virtualenv, then pass its python:
    python3 -m venv ../lerobot-venv
    ../lerobot-venv/bin/pip install torch==2.14.1 torchvision==0.29.1
    ../lerobot-venv/bin/pip install --no-deps lerobot==0.4.4
    ../lerobot-venv/bin/pip install 'diffusers<0.36' 'einops<0.9' draccus==0.10.0 'huggingface-hub<0.36' \\
        safetensors 'packaging<26' termcolor 'datasets>=4,<5' accelerate imageio 'pyserial<4' deepdiff av
    .venv/bin/python benchmarks/lerobot_peer.py --lerobot-python ../lerobot-venv/bin/python
(--no-deps: lerobot pins torch<2.11, which pip would fetch as a CUDA build of several GB)"""


# --- the LeRobot side: runs under the LeRobot interpreter, imports nothing of this project ---

def lerobot_policy(sizes: dict, sampler: str, steps: int | None):
    """LeRobot's DiffusionPolicy at ``sizes``, random weights, in eval mode."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    hw = sizes["image_hw"]
    features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(sizes["state_dim"],))}
    features.update({f"observation.images.{c}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, hw, hw))
                     for c in sizes["cameras"]})
    cfg = DiffusionConfig(
        input_features=features,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(sizes["action_dim"],))},
        n_obs_steps=sizes["n_obs_steps"], horizon=sizes["horizon"], n_action_steps=sizes["n_action_steps"],
        crop_shape=(sizes["crop"], sizes["crop"]), pretrained_backbone_weights=None, use_group_norm=True,
        use_separate_rgb_encoder_per_camera=True, down_dims=tuple(sizes["down_dims"]),
        kernel_size=sizes["kernel_size"], n_groups=sizes["n_groups"],
        diffusion_step_embed_dim=sizes["step_embed_dim"], noise_scheduler_type=sampler.upper(),
        num_train_timesteps=sizes["num_train_timesteps"], num_inference_steps=steps,
        device="cpu")
    return DiffusionPolicy(cfg).eval()


def lerobot_worker(spec: dict) -> dict:
    import lerobot
    import torch

    sizes = spec["sizes"]
    out = {"lerobot": getattr(lerobot, "__version__", "?"), "torch": torch.__version__, "runs": []}
    torch.manual_seed(0)
    for sampler, steps, calls in spec["samplers"]:
        policy = lerobot_policy(sizes, sampler, steps)
        model = policy.diffusion
        out.setdefault("params_m", {
            "unet": round(sum(p.numel() for p in model.unet.parameters()) / 1e6, 3),
            "vision": round(sum(p.numel() for p in model.rgb_encoder.parameters()) / 1e6, 3),
            "total": round(sum(p.numel() for p in policy.parameters()) / 1e6, 3)})
        hw, cams = sizes["image_hw"], len(sizes["cameras"])
        batch = {"observation.state": torch.randn(1, sizes["n_obs_steps"], sizes["state_dim"]),
                 "observation.images": torch.rand(1, sizes["n_obs_steps"], cams, 3, hw, hw)}
        for threads in spec["threads"]:
            torch.set_num_threads(threads)
            ms = []
            with torch.no_grad():
                for i in range(spec["warmup"] + calls):
                    t0 = time.perf_counter()
                    chunk = model.generate_actions(batch)
                    if i >= spec["warmup"]:
                        ms.append((time.perf_counter() - t0) * 1e3)
            assert tuple(chunk.shape) == (1, sizes["n_action_steps"], sizes["action_dim"]), chunk.shape
            out["runs"].append({"sampler": sampler, "steps": model.num_inference_steps, "threads": threads,
                                "calls": calls, **percentiles(ms, digits=2)})
    return out


# --- this project's side ---

def matched_sizes(bundle: Path) -> dict:
    """The sizes LeRobot is built at: those of ``bundle``'s manifest."""
    m = json.loads((bundle / "manifest.json").read_text())
    cfg = m["model"]["policy_config"]
    head = cfg["head"]
    return {"cameras": list(cfg["encoder"]["cameras"]), "image_hw": 84, "crop": cfg["encoder"]["image_hw"][0],
            "n_obs_steps": cfg["n_obs_steps"], "horizon": cfg["horizon"], "n_action_steps": cfg["n_action_steps"],
            "state_dim": cfg["state_dim"], "action_dim": cfg["action_dim"], "down_dims": head["down_dims"],
            "kernel_size": head["kernel_size"], "n_groups": head["n_groups"],
            "step_embed_dim": head["step_embed_dim"], "num_train_timesteps": head["num_train_timesteps"]}


def our_unet_params_m(bundle: Path) -> float:
    from model.config import PolicyConfig
    from model.policy import FocusPoolPolicy

    m = json.loads((bundle / "manifest.json").read_text())
    policy = FocusPoolPolicy(PolicyConfig.model_validate(m["model"]["policy_config"]))
    return round(sum(p.numel() for p in policy.denoiser.parameters()) / 1e6, 3)


def time_bundle(bundle: Path, calls: int, warmup: int) -> dict:
    """The runtime's chunk time at the server's settings (1 thread, no spinning), a new
    frame each call."""
    import numpy as np

    from service.runtime import PolicyRuntime

    runtime = PolicyRuntime(bundle, intra_op_threads=1, allow_spinning=False)
    rng = np.random.default_rng(1)
    ms = []
    for i in range(warmup + calls):
        images = {c: rng.integers(0, 256, (84, 84, 3), dtype=np.uint8) for c in runtime.cameras}
        state = rng.standard_normal(10).astype(np.float32)
        t0 = time.perf_counter()
        runtime.act("bench", images, state, frame_id=i)
        if i >= warmup:
            ms.append((time.perf_counter() - t0) * 1e3)
    m = runtime.manifest
    return {"bundle": str(bundle), "name": m.name, "sampler": f"{m.sampler.kind}-{m.sampler.steps}",
            **percentiles(ms, digits=2)}


def best_of(rounds: list[dict]) -> tuple[dict, list[dict]]:
    """Each row's round with the lowest p50 (the least disturbed), and every round's p50."""
    def pick(rows_by_round: list[list[dict]], key) -> list[dict]:
        out = []
        for rows in zip(*rows_by_round):
            assert len({key(r) for r in rows}) == 1
            best = min(rows, key=lambda r: r["p50"])
            out.append({**best, "rounds": [r["p50"] for r in rows]})
        return out

    peer = {**rounds[0]["peer"], "runs": pick([r["peer"]["runs"] for r in rounds],
                                              lambda r: (r["sampler"], r["steps"], r["threads"]))}
    return peer, pick([r["ours"] for r in rounds], lambda r: r["bundle"])


def run_peer(python: str, spec: dict) -> dict:
    env = {**os.environ, "PYTHONPATH": ""}  # nothing of this checkout on the peer's path
    proc = subprocess.run([python, str(Path(__file__).resolve()), "--worker"], input=json.dumps(spec),
                          capture_output=True, text=True, env=env, cwd="/")
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-5:]
        raise SystemExit("lerobot_peer: the LeRobot side failed:\n  " + "\n  ".join(tail) + f"\n\n{SETUP}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def lerobot_here() -> bool:
    try:
        import lerobot.policies.diffusion.modeling_diffusion  # noqa: F401
    except ImportError:
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lerobot-python", help="the interpreter of a virtualenv with lerobot installed "
                                             "(default: this one, if lerobot imports here)")
    ap.add_argument("--bundles", nargs="+", type=Path,
                    default=[REPO / "service/default_bundle", REPO / "service/xarm7_bundle"],
                    help="bundles to time; LeRobot is built at the first one's sizes")
    ap.add_argument("--calls", type=int, default=100, help="timed calls per row (DDIM and the bundles)")
    ap.add_argument("--ddpm-calls", type=int, default=10, help="timed calls of LeRobot's default DDPM-100")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds of both sides (default 2)")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="LeRobot's torch thread counts")
    ap.add_argument("--json", type=Path, help="write the measurements here too")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:  # the LeRobot side: a spec on stdin, one JSON line on stdout
        print(json.dumps(lerobot_worker(json.loads(sys.stdin.read()))))
        return 0
    for b in args.bundles:
        if not (b / "manifest.json").is_file():
            ap.error(f"--bundles: {b} has no manifest.json")
    python = args.lerobot_python or (sys.executable if lerobot_here() else None)
    if python is None:
        print(SETUP, file=sys.stderr)
        return 2

    from training.provenance import cpu_description  # torch-free; our side only

    sizes = matched_sizes(args.bundles[0])
    steps = sorted({json.loads((b / "manifest.json").read_text())["sampler"]["steps"] for b in args.bundles})
    spec = {"sizes": sizes, "threads": args.threads, "warmup": args.warmup,
            "samplers": [["ddim", s, args.calls] for s in steps] + [["ddpm", None, args.ddpm_calls]]}
    load_before = os.getloadavg()[0]
    print(f"CPU: {cpu_description()}, {os.cpu_count()} cores; load average "
          f"{load_before:.2f}; sizes: {json.dumps(sizes)}", flush=True)
    rounds = []  # alternating, so that a noisy minute on this shared machine hits both sides
    for r in range(args.rounds):
        rounds.append({"peer": run_peer(python, spec), "ours": [time_bundle(b, args.calls, args.warmup)
                                                                 for b in args.bundles]})
        print(f"round {r + 1} of {args.rounds} done", flush=True)
    load_after = os.getloadavg()[0]
    peer, ours = best_of(rounds)

    print(f"peer: lerobot {peer['lerobot']} (torch {peer['torch']}), parameters {peer['params_m']} M; "
          f"our UNet {our_unet_params_m(args.bundles[0])} M; the best p50 of {args.rounds} round(s) on each side")
    for r in peer["runs"]:
        print(f"peer: lerobot {peer['lerobot']} {r['sampler']}-{r['steps']} threads={r['threads']} "
              f"p50={r['p50']} ms p99={r['p99']} ms (rounds {r['rounds']})")
    for o in ours:
        print(f"ours: {o['name']} {o['sampler']} p50={o['p50']} ms p99={o['p99']} ms (rounds {o['rounds']})")
    one = {(r["sampler"], r["steps"]): r["p50"] for r in peer["runs"] if r["threads"] == 1}
    for o in ours:
        for (sampler, n), p50 in sorted(one.items()):
            print(f"ratio: {o['name']} ({o['sampler']}) against lerobot {sampler}-{n} per thread "
                  f"x={p50 / o['p50']:.1f}")
    print(f"load average {load_before:.2f} before, {load_after:.2f} after")
    if args.json:
        args.json.write_text(json.dumps({"cpu": cpu_description(), "sizes": sizes, "peer": peer, "ours": ours,
                                         "rounds": rounds, "load_before": load_before,
                                         "load_after": load_after}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
