"""Per-chunk inference latency: torch eager against the onnxruntime bundle runtime.

For each preset (the model config of `training.config.PRESETS`), batch 1, two views,
two observation steps, DDIM with --steps steps:
  * torch eager: `FocusPoolPolicy.predict_action` on the To-frame window (it encodes
    both frames every call, as a torch loop would);
  * onnxruntime: `service.runtime.PolicyRuntime.act` with a new frame each call (the
    frame cache encodes only that frame, the sampling loop is one unrolled graph);
  * for the record, the alternatives the bundle design was chosen over: encoding both
    frames every call, and a one-step denoiser graph driven by a numpy loop.
Also the multiply-accumulates per chunk (torch's FLOP counter / 2) and the GFLOP/s
achieved, beside a single-core peak measured in the same run (a 1024^3 float32
MatMul, and an int8 MatMulInteger, in onnxruntime with one thread), to show the
distance to the machine's limit. ``--bundles`` adds rows for exported bundles (for
example a DDIM-5 or int8-encoder variant, benchmarks/bundle_variants.py), timed the
same way, each against torch eager running an untrained twin of its architecture with
its own sampler steps (a DDIM-5 bundle against torch DDIM-5).

    .venv/bin/python benchmarks/latency.py                  # cpu preset, 300 calls
    .venv/bin/python benchmarks/latency.py --presets cpu paper --paper-calls 30
    .venv/bin/python benchmarks/latency.py --bundles service/default_bundle runs/variants/int8_ddim5

Targets (issue 14): cpu preset chunk p50 <= 12 ms at the server's default settings
(moonshot 8 ms) and at least 3x torch eager at its best thread count.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from percentiles import percentile  # benchmarks/percentiles.py, beside this script

from model.config import PolicyConfig  # noqa: E402
from model.policy import FocusPoolPolicy  # noqa: E402
from service.runtime import PolicyRuntime, make_session_options  # noqa: E402
from training.config import build_config  # noqa: E402
from training.export import export_bundle  # noqa: E402

CAMS = ("agentview", "robot0_eye_in_hand")


def p50_p99(ms: list[float]) -> tuple[float, float]:
    return percentile(ms, 50), percentile(ms, 99)


def make_policy(preset: str, steps: int) -> FocusPoolPolicy:
    cfg = build_config(preset).policy
    head = cfg.head.model_copy(update={"sampler": "ddim", "inference_steps": steps})
    cfg = PolicyConfig.model_validate({**cfg.model_dump(), "head": head.model_dump()})
    torch.manual_seed(0)
    return FocusPoolPolicy(cfg).eval()


def frame(rng: np.random.Generator) -> tuple[dict, np.ndarray]:
    images = {c: rng.integers(0, 256, (84, 84, 3), dtype=np.uint8) for c in CAMS}
    return images, rng.standard_normal(10).astype(np.float32)


def torch_window(frames: list) -> dict:
    def crop(img):
        return torch.from_numpy(img[4:80, 4:80].transpose(2, 0, 1).astype(np.float32) / 255.0)

    return {
        "images": {c: torch.stack([crop(f[0][c]) for f in frames])[None] for c in CAMS},
        "state": torch.from_numpy(np.stack([f[1] for f in frames]))[None],
    }


def macs_per_chunk(policy: FocusPoolPolicy) -> tuple[float, float]:
    """(MACs of encoding one frame, MACs of the whole sampling loop)."""
    from torch.utils.flop_counter import FlopCounterMode

    rng = np.random.default_rng(0)
    obs = torch_window([frame(rng)])
    with torch.no_grad(), FlopCounterMode(display=False) as enc_counter:
        policy.encoder({c: obs["images"][c][:, 0] for c in CAMS}, obs["state"][:, 0])
    cond = torch.zeros(1, policy.cfg.n_obs_steps * policy.encoder.feature_dim)
    with torch.no_grad(), FlopCounterMode(display=False) as smp_counter:
        policy.sample_normalized(cond, torch.zeros(1, policy.cfg.horizon, policy.cfg.action_dim))
    return enc_counter.get_total_flops() / 2, smp_counter.get_total_flops() / 2


def single_core_peak(seconds: float = 1.5) -> dict[str, float]:
    """GFLOP/s (float32) and GOP/s (int8) of one onnxruntime thread on a large MatMul."""
    import onnxruntime as ort
    from onnx import TensorProto, helper

    n = 1024
    out = {}
    for kind in ("float32", "int8"):
        if kind == "float32":
            node = helper.make_node("MatMul", ["a", "b"], ["c"])
            ins = [helper.make_tensor_value_info(x, TensorProto.FLOAT, [n, n]) for x in ("a", "b")]
            outv = helper.make_tensor_value_info("c", TensorProto.FLOAT, [n, n])
            feed = {"a": np.random.rand(n, n).astype(np.float32), "b": np.random.rand(n, n).astype(np.float32)}
        else:
            node = helper.make_node("MatMulInteger", ["a", "b"], ["c"])
            ins = [helper.make_tensor_value_info("a", TensorProto.UINT8, [n, n]),
                   helper.make_tensor_value_info("b", TensorProto.INT8, [n, n])]
            outv = helper.make_tensor_value_info("c", TensorProto.INT32, [n, n])
            feed = {"a": np.random.randint(0, 255, (n, n), dtype=np.uint8),
                    "b": np.random.randint(-127, 127, (n, n), dtype=np.int8)}
        model = helper.make_model(helper.make_graph([node], "peak", ins, [outv]),
                                  opset_imports=[helper.make_opsetid("", 17)])
        model.ir_version = 8
        sess = ort.InferenceSession(model.SerializeToString(), make_session_options(1),
                                    providers=["CPUExecutionProvider"])
        for _ in range(3):
            sess.run(None, feed)
        runs, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            sess.run(None, feed)
            runs += 1
        out[kind] = 2 * n ** 3 * runs / (time.perf_counter() - t0) / 1e9
    return out


def bundle_twin(bundle: Path) -> tuple[FocusPoolPolicy, float, str]:
    """An untrained torch twin of a bundle's architecture and sampler (its manifest's
    policy_config and sampler steps), the MACs per chunk counted on it (one new frame
    + its sampling loop), and the bundle's label. The twin is the bundle's torch
    baseline: same network, same number of denoising steps."""
    import json

    m = json.loads((bundle / "manifest.json").read_text())
    cfg = PolicyConfig.model_validate(m["model"]["policy_config"])
    head = cfg.head.model_copy(update={"sampler": m["sampler"]["kind"], "inference_steps": m["sampler"]["steps"]})
    cfg = PolicyConfig.model_validate({**cfg.model_dump(), "head": head.model_dump()})
    torch.manual_seed(0)
    twin = FocusPoolPolicy(cfg).eval()
    enc, smp = macs_per_chunk(twin)
    precision = (m.get("precision") or {}).get("encoder", "float32")
    return twin, enc + smp, f"{m['name']} ({m['sampler']['kind']}-{m['sampler']['steps']}, encoder {precision})"


def best_torch(policy: FocusPoolPolicy, threads: list[int], calls: int, warmup: int) -> tuple[int, dict]:
    """torch eager at each thread count; the fastest count (by p50) and all timings."""
    by_threads = {}
    for n in threads:
        torch.set_num_threads(n)
        by_threads[n] = bench_torch(policy, calls, warmup)
    return min(by_threads, key=lambda n: np.percentile(by_threads[n], 50)), by_threads


def bench_torch(policy: FocusPoolPolicy, calls: int, warmup: int) -> list[float]:
    rng = np.random.default_rng(1)
    window = [frame(rng), frame(rng)]
    ms = []
    for i in range(warmup + calls):
        window = [window[-1], frame(rng)]
        obs = torch_window(window)
        t0 = time.perf_counter()
        policy.predict_action(obs)
        if i >= warmup:
            ms.append((time.perf_counter() - t0) * 1e3)
    return ms


def bench_runtime(runtime: PolicyRuntime, calls: int, warmup: int, reencode: bool = False,
                  parts: dict[str, list[float]] | None = None) -> list[float]:
    """Whole-call latency; ``parts`` collects the runtime's own encode / sample timings."""
    rng = np.random.default_rng(1)
    ms = []
    for i in range(warmup + calls):
        images, state = frame(rng)
        t0 = time.perf_counter()
        if reencode:  # what a runtime without the frame cache would do: both frames every call
            runtime.reset("bench")
            runtime.act("bench", images, state, frame_id=2 * i)
        res = runtime.act("bench", images, state, frame_id=2 * i + 1)
        if i >= warmup:
            ms.append((time.perf_counter() - t0) * 1e3)
            if parts is not None:
                for key in ("encode_ms", "sample_ms"):
                    parts.setdefault(key, []).append(res.timing[key])
    return ms


def bench_step_loop(policy: FocusPoolPolicy, workdir: Path, calls: int, threads: int) -> list[float]:
    """The alternative to one unrolled sampler graph: export one denoiser step and loop in numpy."""
    import onnxruntime as ort

    from model.samplers import DiffusionSampler

    cfg = policy.cfg
    path = workdir / "denoiser_step.onnx"
    cond_dim = cfg.n_obs_steps * policy.encoder.feature_dim
    x, t, c = torch.zeros(2, cfg.horizon, cfg.action_dim), torch.tensor([10.0]), torch.zeros(2, cond_dim)
    batch = torch.export.Dim("batch", min=1, max=64)
    torch.onnx.export(
        policy.denoiser,
        (x, t, c),
        str(path),
        input_names=["sample", "timestep", "global_cond"],
        output_names=["eps"],
        dynamic_shapes=({0: batch}, None, {0: batch}),
        dynamo=True,
        verbose=False,
    )
    sess = ort.InferenceSession(str(path), make_session_options(threads), providers=["CPUExecutionProvider"])
    sampler: DiffusionSampler = policy.sampler
    abars = sampler.alphas_cumprod.numpy()
    ts = sampler.ddim_timesteps(cfg.head.inference_steps)
    cond = np.zeros((1, cond_dim), np.float32)
    ms = []
    for i in range(calls + 5):
        xk = np.random.standard_normal((1, cfg.horizon, cfg.action_dim)).astype(np.float32)
        t0 = time.perf_counter()
        for j, tt in enumerate(ts):
            eps = sess.run(["eps"], {"sample": xk, "timestep": np.array([tt], np.float32), "global_cond": cond})[0]
            x0 = np.clip((xk - math.sqrt(1 - abars[tt]) * eps) / math.sqrt(abars[tt]), -1, 1)
            if j + 1 < len(ts):
                eps = (xk - math.sqrt(abars[tt]) * x0) / math.sqrt(1 - abars[tt])
                xk = (math.sqrt(abars[ts[j + 1]]) * x0 + math.sqrt(1 - abars[ts[j + 1]]) * eps).astype(np.float32)
        if i >= 5:
            ms.append((time.perf_counter() - t0) * 1e3)
    return ms


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["cpu"], choices=["cpu", "paper", "smoke"])
    ap.add_argument("--calls", type=int, default=300, help="timed calls per measurement")
    ap.add_argument("--paper-calls", type=int, default=30, help="timed calls for the paper preset (~1-3 s a call)")
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--steps", type=int, default=10, help="DDIM steps")
    ap.add_argument("--threads", type=int, default=1,
                    help="onnxruntime intra-op threads (the runtime's default, 1: with spinning off, a second "
                         "thread costs more in wake-ups than it gains on this model)")
    ap.add_argument("--torch-threads", type=int, nargs="+", default=[1, 2],
                    help="torch thread counts to time; the fastest is the baseline for the speed-up")
    ap.add_argument("--no-alternatives", action="store_true", help="skip the design-alternative rows")
    ap.add_argument("--bundles", type=Path, nargs="*", default=[],
                    help="exported bundles to time as well, each against the cpu preset's torch baseline")
    args = ap.parse_args()
    import os

    load0 = os.getloadavg()
    peak = single_core_peak()
    rows = []
    bundle_rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets:
            calls = args.paper_calls if preset == "paper" else args.calls
            policy = make_policy(preset, args.steps)
            enc_macs, smp_macs = macs_per_chunk(policy)
            bundle = export_bundle(policy, Path(tmp) / preset, name=f"latency-{preset}", trained=False)
            runtime = PolicyRuntime(bundle, intra_op_threads=args.threads, allow_spinning=False)
            runtime.warmup(3)
            parts: dict[str, list[float]] = {}
            t_ort = bench_runtime(runtime, calls, args.warmup, parts=parts)
            best, torch_by_threads = best_torch(policy, args.torch_threads, calls, args.warmup)
            t_torch = torch_by_threads[best]
            chunk_macs = enc_macs + smp_macs  # one new frame encoded + the sampling loop
            result = {
                "preset": preset,
                "calls": calls,
                "ort": p50_p99(t_ort),
                "torch": p50_p99(t_torch),
                "macs": chunk_macs,
                "torch_macs": 2 * enc_macs + smp_macs,
                "torch_threads": best,
                "parts": {k: p50_p99(v) for k, v in parts.items()},
                "torch_all": {n: p50_p99(v) for n, v in torch_by_threads.items()},
            }
            if not args.no_alternatives:
                result["ort_reencode"] = p50_p99(bench_runtime(runtime, max(30, calls // 5), 3, reencode=True))
                result["step_loop"] = p50_p99(bench_step_loop(policy, Path(tmp), max(30, calls // 5), args.threads))
            runtime.close()
            rows.append(result)
            if preset == "cpu":
                twins: dict[str, tuple[int, list[float]]] = {}  # architecture + steps -> torch timing
                for b in args.bundles:
                    rt = PolicyRuntime(b, intra_op_threads=args.threads, allow_spinning=False)
                    rt.warmup(3)
                    bparts: dict[str, list[float]] = {}
                    t_b = bench_runtime(rt, calls, args.warmup, parts=bparts)
                    rt.close()
                    twin, macs, label = bundle_twin(b)
                    key = twin.cfg.model_dump_json()
                    if key not in twins:
                        n, by = best_torch(twin, args.torch_threads, calls, args.warmup)
                        twins[key] = (n, by[n])
                    bundle_rows.append(
                        {
                            "label": label,
                            "ort": p50_p99(t_b),
                            "macs": macs,
                            "torch": p50_p99(twins[key][1]),
                            "torch_threads": twins[key][0],
                            "parts": {k: p50_p99(v) for k, v in bparts.items()},
                        }
                    )

    load1 = os.getloadavg()
    print(f"\nsingle-core peak (onnxruntime, 1 thread, 1024^3 MatMul): float32 {peak['float32']:.1f} GFLOP/s, "
          f"int8 {peak['int8']:.1f} GOP/s; load average {load0[0]:.2f} before, {load1[0]:.2f} after")
    print(f"\nbatch 1, 2 views x 2 observation steps, DDIM {args.steps} steps, onnxruntime {args.threads} thread(s); "
          f"torch row = its fastest of {args.torch_threads} threads")
    print(f"{'preset':<7} {'calls':>5} {'torch p50':>10} {'torch p99':>10} {'ort p50':>9} {'ort p99':>9} "
          f"{'speed-up':>8} {'GMAC/chunk':>10} {'ort GFLOP/s':>11}")
    for r in rows:
        tp50, tp99 = r["torch"]
        op50, op99 = r["ort"]
        gflops = 2 * r["macs"] / (op50 / 1e3) / 1e9
        print(f"{r['preset']:<7} {r['calls']:>5} {tp50:>8.1f}ms {tp99:>8.1f}ms {op50:>7.1f}ms {op99:>7.1f}ms "
              f"{tp50 / op50:>7.2f}x {r['macs'] / 1e9:>10.3f} {gflops:>11.1f}  "
              f"({100 * gflops / peak['float32']:.0f}% of the float32 peak)")
        print(f"        onnxruntime parts: encode one frame p50 {r['parts']['encode_ms'][0]:.1f} ms, "
              f"sampling loop p50 {r['parts']['sample_ms'][0]:.1f} ms")
        print(
            "        torch by threads: "
            + ", ".join(f"{n}: p50 {a:.1f} / p99 {b:.1f} ms" for n, (a, b) in r["torch_all"].items())
        )
    if not args.no_alternatives:
        print("\ndesign alternatives (onnxruntime p50 / p99 per chunk):")
        for r in rows:
            print(f"  {r['preset']}: bundle as shipped (new frame only, unrolled sampler) {r['ort'][0]:.1f} / "
                  f"{r['ort'][1]:.1f} ms; "
                  f"re-encoding both frames {r['ort_reencode'][0]:.1f} / {r['ort_reencode'][1]:.1f} ms")
            print(f"  {r['preset']}: sampling only: unrolled graph {r['parts']['sample_ms'][0]:.1f} / "
                  f"{r['parts']['sample_ms'][1]:.1f} ms; numpy loop over a 1-step graph "
                  f"{r['step_loop'][0]:.1f} / {r['step_loop'][1]:.1f} ms")
    if bundle_rows:
        print("\nexported bundles, timed the same way (runtime defaults), each against torch eager running its "
              "architecture with its sampler steps:")
        for r in bundle_rows:
            op50, op99 = r["ort"]
            gflops = 2 * r["macs"] / (op50 / 1e3) / 1e9
            print(f"  {r['label']}: p50 {op50:.1f} ms, p99 {op99:.1f} ms (encode {r['parts']['encode_ms'][0]:.1f}, "
                  f"sample {r['parts']['sample_ms'][0]:.1f}), {r['torch'][0] / op50:.2f}x torch "
                  f"({r['torch'][0]:.1f} ms at {r['torch_threads']} threads), "
                  f"{r['macs'] / 1e9:.3f} GMAC, {gflops:.1f} GFLOP/s")
    checked = [(r["preset"], r) for r in rows if r["preset"] == "cpu"] + [(b["label"], b) for b in bundle_rows]
    for label, r in checked:
        p50 = r["ort"][0]
        ok = p50 <= 12 and r["torch"][0] / p50 >= 3
        print(f"target (chunk p50 <= 12 ms and >= 3x torch eager) for {label}: {'MET' if ok else 'NOT MET'} "
              f"({p50:.1f} ms, {r['torch'][0] / p50:.2f}x); moonshot 8 ms: {'MET' if p50 <= 8 else 'NOT MET'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
