"""A/B: a bundle's graphs on onnxruntime's CPU execution provider against the
OpenVINO execution provider, in one process, on the same inputs.

The OpenVINO provider ships as its own wheel, ``onnxruntime-openvino``, which replaces
the ``onnxruntime`` package, so this script needs nothing of the project: run it from
a separate virtualenv (docs/results.md, "The OpenVINO execution provider"):

    python3 -m venv /tmp/ov && /tmp/ov/bin/pip install onnxruntime-openvino numpy
    /tmp/ov/bin/python benchmarks/openvino_ab.py service/default_bundle --calls 300

For each graph (the encoder on one frame, the unrolled sampler) and provider, at one
thread: p50 and p99 per call, and the largest difference of the outputs from the CPU
provider's. OpenVINO runs at float32 (``precision=FP32``) unless ``--ov-precision``
says otherwise: its CPU plugin would pick bfloat16 by itself on a CPU with native
bfloat16, which changes what the policy computes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort


def inputs_for(spec: dict[str, list[int]], rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Batch-1 inputs of a graph's manifest entry: images in [0, 1], the rest standard
    normal, prefix weights zero (a plain request)."""
    feeds = {}
    for name, dims in spec.items():
        shape = [1 if d == -1 else d for d in dims]
        if name.startswith("image_"):
            feeds[name] = rng.random(shape, dtype=np.float32)
        elif name == "prefix_weight":
            feeds[name] = np.zeros(shape, np.float32)
        else:
            feeds[name] = rng.standard_normal(shape, dtype=np.float32)
    return feeds


def session(path: Path, provider: str, precision: str) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    if provider == "OpenVINOExecutionProvider":
        options = {"device_type": "CPU", "precision": precision, "num_of_threads": "1"}
        return ort.InferenceSession(str(path), so, providers=[(provider, options)])
    return ort.InferenceSession(str(path), so, providers=[provider])


def timed(sess: ort.InferenceSession, feeds: dict, calls: int, warmup: int) -> tuple[list[np.ndarray], float, float]:
    for _ in range(warmup):
        sess.run(None, feeds)
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        out = sess.run(None, feeds)
        times.append(time.perf_counter() - t0)
    return out, float(np.percentile(times, 50) * 1e3), float(np.percentile(times, 99) * 1e3)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bundle", help="bundle directory (manifest.json, encoder.onnx, sampler.onnx)")
    p.add_argument("--calls", type=int, default=300)
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument("--ov-precision", default="FP32", choices=["FP32", "FP16", "BF16", "ACCURACY"])
    args = p.parse_args()
    bundle = Path(args.bundle)
    manifest = json.loads((bundle / "manifest.json").read_text())
    providers = [p for p in ("CPUExecutionProvider", "OpenVINOExecutionProvider") if p in ort.get_available_providers()]
    print(f"onnxruntime {ort.__version__}, providers {providers}; {platform.processor() or platform.machine()}, "
          f"load average {os.getloadavg()[0]:.2f}")
    if "OpenVINOExecutionProvider" not in providers:
        print("the OpenVINO execution provider is not installed here (pip install onnxruntime-openvino, in its own "
              "virtualenv): only the CPU provider is timed")
    rng = np.random.default_rng(0)
    for role in ("encoder", "sampler"):
        graph = manifest["graphs"][role]
        feeds = inputs_for(graph["inputs"], rng)
        reference = None
        for provider in providers:
            sess = session(bundle / graph["file"], provider, args.ov_precision)
            out, p50, p99 = timed(sess, feeds, args.calls, args.warmup)
            reference = reference or out
            diff = max(float(np.abs(a - b).max()) for a, b in zip(out, reference))
            print(f"openvino a/b: bundle={manifest['name']} graph={role} provider={provider} "
                  f"p50_ms={p50:.2f} p99_ms={p99:.2f} max_abs_diff_vs_cpu={diff:.2e}", flush=True)
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
