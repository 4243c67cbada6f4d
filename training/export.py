"""Export a checkpoint's EMA policy as a self-describing ONNX bundle (docs/bundle.md)."""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from clients import layout
from clients.cli_support import add_debug_flag, run_cli
from clients.hashing import sha256_file
from model.policy import FocusPoolPolicy
from service.bundle import write_manifest

from .checkpoint import load_policy
from .graph_passes import drop_shape_reshapes

STATE_LAYOUT = layout.manifest_layout(layout.STATE_LAYOUT)
ACTION_LAYOUT = layout.manifest_layout(layout.ACTION_LAYOUT)


class EncoderGraph(nn.Module):
    """One observation frame -> (features, attention per camera)."""

    def __init__(self, policy: FocusPoolPolicy) -> None:
        super().__init__()
        self.policy = policy
        self.cameras = policy.cfg.encoder.cameras

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        images = dict(zip(self.cameras, inputs[:-1]))
        enc = self.policy.encoder(images, self.policy.state_normalizer.normalize(inputs[-1]))
        return (enc.features, *[enc.attention[c] for c in self.cameras if c in enc.attention])


class SamplerGraph(nn.Module):
    """(features of To frames, initial noise[, prefix, prefix weight]) -> raw action
    sequence; the loop is unrolled. With ``prefix`` the graph takes committed actions
    (raw units, at their chunk rows) and per-row weights, and inpaints them
    (``model.samplers``); all-zero weights compute exactly the plain sampler."""

    def __init__(self, policy: FocusPoolPolicy, prefix: bool = True) -> None:
        super().__init__()
        self.policy = policy
        self.prefix = prefix
        # Computed here, outside tracing, so the graph holds them as constants.
        with torch.no_grad():
            self.step_terms = [[t.detach().clone() for t in step] for step in policy.step_terms()]

    def forward(self, features: torch.Tensor, noise: torch.Tensor, prefix: torch.Tensor | None = None,
                prefix_weight: torch.Tensor | None = None) -> torch.Tensor:
        cond = self.policy.condition_from_features(features)
        guide = self.policy.prefix_guide(prefix, prefix_weight) if self.prefix else None
        sample = self.policy.sample_normalized(cond, noise, step_terms=self.step_terms, guide=guide)
        return self.policy.action_normalizer.unnormalize(sample)



class _NoTorchvisionNotes(logging.Filter):
    """torch.onnx logs "torchvision is not installed. Skipping ..." for each torchvision
    operator it could not register, on every export; the policies use none of them."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "torchvision is not installed" not in record.getMessage()


logging.getLogger("torch.onnx._internal.exporter._registration").addFilter(_NoTorchvisionNotes())


def _export(module: nn.Module, args: tuple, path: Path, inputs: list[str], outputs: list[str]) -> None:
    batch = torch.export.Dim("batch", min=1, max=64)
    shapes: tuple = tuple({0: batch} for _ in args)
    if isinstance(module, EncoderGraph):  # its forward takes *inputs: one nested spec
        shapes = (shapes,)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            args,
            str(path),
            input_names=inputs,
            output_names=outputs,
            dynamic_shapes=shapes,
            dynamo=True,
            external_data=True,
            verbose=False,
        )


def _graph_io(path: Path) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
    import onnx

    graph = onnx.load(str(path), load_external_data=False).graph

    def dims(v: Any) -> list[int]:
        return [d.dim_value if d.HasField("dim_value") else -1 for d in v.type.tensor_type.shape.dim]

    return {v.name: dims(v) for v in graph.input}, {v.name: dims(v) for v in graph.output}


def export_bundle(
    policy: FocusPoolPolicy,
    out: str | Path,
    *,
    name: str,
    trained: bool,
    image_hw: tuple[int, int] = (84, 84),
    provenance: dict[str, Any] | None = None,
    normalizer_stats: dict[str, Any] | None = None,
    int8_calibration: list[dict[str, np.ndarray]] | None = None,
    int8_ops: tuple[str, ...] | None = None,
    prefix: bool = True,
    embodiment: dict[str, Any] | None = None,
) -> Path:
    """Writes the bundle under a temporary name, checks onnxruntime against torch on a
    random frame, then renames it into place. With ``int8_calibration`` (encoder
    inputs, ``training.quantize.calibration_feeds``) the encoder is then quantized to
    int8 (``training.quantize``), and its difference from torch on the calibration
    frames is recorded in the manifest instead of being held to float tolerance."""
    if policy.cfg.head.sampler == "ddpm":
        # The unrolled sampler graph takes all its noise up front; DDPM draws fresh noise
        # at every step. The same weights serve with DDIM.
        raise ValueError("DDPM sampling draws new noise every step and cannot be exported; use --sampler ddim")
    policy = policy.eval()
    out = Path(out)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        _write_bundle(policy, tmp, name=name, trained=trained, image_hw=image_hw, provenance=provenance,
                      normalizer_stats=normalizer_stats, int8_calibration=int8_calibration, int8_ops=int8_ops,
                      prefix=prefix, embodiment=embodiment)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # a failed export leaves nothing behind
        raise
    # Two renames, not delete-then-rename: a server reading `out` meanwhile finds the old
    # bundle whole, the new one whole, or (between the renames, microseconds) none, never a
    # directory half deleted; one that reads across the swap is refused by its re-hash
    # (service.bundle.load_bundle)
    old = out.with_name(f".{out.name}.old-{os.getpid()}")
    shutil.rmtree(old, ignore_errors=True)  # left by an export that died while deleting it
    if out.exists():
        out.rename(old)
    try:
        tmp.rename(out)
    except BaseException:
        if old.exists() and not out.exists():
            old.rename(out)  # the old bundle stays served
        raise
    shutil.rmtree(old, ignore_errors=True)
    return out


def _write_bundle(policy: FocusPoolPolicy, tmp: Path, *, name: str, trained: bool, image_hw: tuple[int, int],
                  provenance: dict[str, Any] | None, normalizer_stats: dict[str, Any] | None,
                  int8_calibration: list[dict[str, np.ndarray]] | None,
                  int8_ops: tuple[str, ...] | None = None, prefix: bool = True,
                  embodiment: dict[str, Any] | None = None) -> None:
    """Everything of :func:`export_bundle` that writes into the temporary directory."""
    cfg = policy.cfg
    cams = cfg.encoder.cameras
    crop_h, crop_w = cfg.encoder.image_hw
    g = torch.Generator().manual_seed(0)
    frame = tuple(torch.rand(2, 3, crop_h, crop_w, generator=g) for _ in cams) + (
        torch.randn(2, cfg.state_dim, generator=g),
    )
    encoder = EncoderGraph(policy)
    with torch.no_grad():
        enc_out = encoder(*frame)
    attn_cams = (
        [c for c in cams if c in policy.encoder(dict(zip(cams, frame[:-1])), frame[-1]).attention]
        if len(enc_out) > 1
        else []
    )
    enc_inputs = [f"image_{c}" for c in cams] + ["state"]
    enc_outputs = ["features"] + [f"attention_{c}" for c in attn_cams]
    _export(encoder, frame, tmp / "encoder.onnx", enc_inputs, enc_outputs)

    sampler = SamplerGraph(policy, prefix)
    feats = torch.randn(2, cfg.n_obs_steps, policy.encoder.feature_dim, generator=g)
    noise = torch.randn(2, cfg.horizon, cfg.action_dim, generator=g)
    smp_args: tuple = (feats, noise)
    smp_inputs = ["features", "noise"]
    if prefix:  # a guided example, so that the parity check below covers the guidance
        rows = policy.action_normalizer.unnormalize(torch.rand(2, cfg.horizon, cfg.action_dim, generator=g) * 2 - 1)
        weight = torch.rand(2, cfg.horizon, generator=g)
        weight[:, :2], weight[:, -4:] = 1.0, 0.0
        smp_args, smp_inputs = (feats, noise, rows, weight), [*smp_inputs, "prefix", "prefix_weight"]
    _export(sampler, smp_args, tmp / "sampler.onnx", smp_inputs, ["action"])
    for graph in ("encoder.onnx", "sampler.onnx"):  # exact; the parity check below runs the rewritten graphs
        drop_shape_reshapes(tmp / graph)

    parity = _check_parity(tmp, encoder, sampler, frame, enc_inputs, enc_outputs, dict(zip(smp_inputs, smp_args)))
    precision: dict[str, Any] = {"encoder": "float32", "sampler": "float32"}
    if int8_calibration:
        from .quantize import QUANTIZED_OPS, quantize_encoder

        precision = quantize_encoder(tmp / "encoder.onnx", tmp / "encoder.int8.onnx", int8_calibration,
                                     ops=int8_ops or QUANTIZED_OPS)
        (tmp / "encoder.onnx.data").unlink()
        (tmp / "encoder.int8.onnx").replace(tmp / "encoder.onnx")
        precision["features_vs_float32"] = _int8_difference(tmp / "encoder.onnx", encoder, enc_inputs,
                                                            int8_calibration[:32])
    graphs = {}
    for key in ("encoder", "sampler"):
        ins, outs = _graph_io(tmp / f"{key}.onnx")
        graphs[key] = {"file": f"{key}.onnx", "inputs": ins, "outputs": outs}
    attention_hw = list(enc_out[1].shape[-2:]) if attn_cams else None
    write_manifest(tmp, {
        "name": name,
        "trained": trained,
        "cameras": [{"name": c, "image_hw": list(image_hw), "crop_hw": [crop_h, crop_w]} for c in cams],
        "state": STATE_LAYOUT,
        "n_obs_steps": cfg.n_obs_steps,
        "horizon": cfg.horizon,
        "n_action_steps": cfg.n_action_steps,
        "action": {"dim": cfg.action_dim, "layout": ACTION_LAYOUT, "gripper": "-1 open, +1 closed",
                   **action_embodiment(embodiment)},
        "sampler": {"kind": cfg.head.sampler, "steps": cfg.head.inference_steps,
                    **({"start": cfg.head.ddim_start} if cfg.head.ddim_start is not None else {}),
                    **({"prefix": policy.prefix_kind} if prefix else {})},
        "precision": precision,
        "model": {
            "pooling": cfg.encoder.pooling.method,
            "stage": cfg.encoder.stage,
            "feature_dim": policy.encoder.feature_dim,
            "attention_hw": attention_hw,
            "policy_config": cfg.model_dump(mode="json"),
        },
        "normalizer": {**_normalizer_stats(policy, normalizer_stats), "folded_into_graphs": True},
        "graphs": graphs,
        "provenance": {**(provenance or {}), "export_parity_max_abs": parity},
    })


def action_embodiment(embodiment: dict[str, Any] | None) -> dict[str, Any]:
    """The manifest's ``action.frame``, ``action.robot`` and ``action.rate_hz`` from a
    checkpoint's ``embodiment`` (``training.data.reader.embodiment``); a checkpoint from
    before it was recorded gives the world frame and no robot or rate."""
    emb = embodiment or {}
    out: dict[str, Any] = {"frame": emb.get("frame") or "world"}
    out.update({k: emb[k] for k in ("robot", "rate_hz") if emb.get(k) is not None})
    return out


def _normalizer_stats(policy: FocusPoolPolicy, given: dict[str, Any] | None) -> dict[str, Any]:
    if given is not None:
        return {k: {kk: np.asarray(vv).tolist() for kk, vv in v.items()} for k, v in given.items()}

    def from_buffers(norm: torch.nn.Module) -> dict[str, list]:
        scale, offset = norm.scale.numpy(), norm.offset.numpy()
        return {"scale": scale.tolist(), "offset": offset.tolist()}

    return {"state": from_buffers(policy.state_normalizer), "action": from_buffers(policy.action_normalizer)}


def _check_parity(tmp, encoder, sampler, frame, enc_inputs, enc_outputs, smp_feed: dict[str, torch.Tensor]) -> float:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    enc = ort.InferenceSession(str(tmp / "encoder.onnx"), opts, providers=["CPUExecutionProvider"])
    smp = ort.InferenceSession(str(tmp / "sampler.onnx"), opts, providers=["CPUExecutionProvider"])
    with torch.no_grad():
        want_enc = encoder(*frame)
        want_act = sampler(*smp_feed.values())
    got_enc = enc.run(enc_outputs, {n: t.numpy() for n, t in zip(enc_inputs, frame)})
    got_act = smp.run(["action"], {n: t.numpy() for n, t in smp_feed.items()})[0]
    diffs = [float(np.abs(g - w.numpy()).max()) for g, w in zip(got_enc, want_enc)]
    diffs.append(float(np.abs(got_act - want_act.numpy()).max()))
    worst = max(diffs)
    if worst > 1e-3:
        raise RuntimeError(f"exported graphs disagree with torch by {worst:.2e}; refusing to write the bundle")
    return worst


def _int8_difference(path: Path, encoder: nn.Module, inputs: list[str], feeds: list[dict]) -> dict[str, float]:
    """How far the int8 encoder's features are from torch's float32 ones."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    rel = []
    for feed in feeds:
        got = sess.run(["features"], feed)[0]
        with torch.no_grad():
            want = encoder(*[torch.from_numpy(feed[n]) for n in inputs])[0].numpy()
        rel.append(float(np.abs(got - want).max() / max(float(np.abs(want).max()), 1e-12)))
    return {"frames": len(feeds), "max_rel_p50": float(np.median(rel)), "max_rel_max": float(max(rel))}


def annotate_bundle(bundle: str | Path, closed_loop: dict[str, Any]) -> Path:
    """Set ``provenance.closed_loop`` in a bundle's manifest, atomically. The graph files
    and their hashes are untouched (the bundle's version, the manifest's hash, changes)."""
    path = Path(bundle) / "manifest.json"
    manifest = json.loads(path.read_text())
    if manifest.get("format") != "focuspool-bundle":
        raise ValueError(f"{path} is not a focuspool bundle manifest")
    manifest.setdefault("provenance", {})["closed_loop"] = closed_loop
    # written beside the bundle, not in it: a leftover would be an unlisted file
    tmp = path.parent.parent / f".{path.parent.name}.manifest.json.tmp-{os.getpid()}"
    tmp.write_text(json.dumps(manifest, indent=2))
    os.replace(tmp, path)
    return path


def _dataset_record(path: str, expected_sha: str | None) -> dict[str, Any]:
    """File name, sha256 and demo count of the demonstration file."""
    import h5py


    digest = sha256_file(path)
    if expected_sha and digest != expected_sha:
        raise ValueError(f"--data {path} has sha256 {digest[:16]}..., the checkpoint was trained on "
                         f"{expected_sha[:16]}...")
    with h5py.File(path, "r") as f:
        demos = len([k for k in f["data"].keys() if k.startswith("demo_")])
    return {"file": Path(path).name, "sha256": digest, "demos": demos}


def _evaluation_record(path: str) -> dict[str, Any]:
    """The closed-loop results of a summary.json or parity.json, without per-seed rows."""
    obj = json.loads(Path(path).read_text())

    def compact(s: dict) -> dict:
        seeds = s.get("seeds") or ([s["per_seed"][0]["seed"], s["per_seed"][-1]["seed"]] if s.get("per_seed") else None)
        return {k: s.get(k) for k in ("successes", "episodes", "success_rate", "ci95")} | {"seeds": seeds}

    if "free_noise" in obj:  # python -m training.parity
        return {"kind": "parity", "task": obj.get("task"), "robot": obj.get("robot"),
                "noise_stream": obj.get("noise_stream"),
                "like_for_like": {w: compact(r) | {k: r[k] for k in ("same_as_torch",) if k in r}
                                  for w, r in obj["like_for_like"].items()},
                "free_noise": {w: compact(r) for w, r in obj["free_noise"].items()}}
    if "successes" in obj:
        return {"kind": "summary", "task": obj.get("task"), "robot": obj.get("robot"),
                "transport": obj.get("transport", "torch"), **compact(obj)}
    if obj.get("kind") == "focuspool-xarm run" and "successes" in obj.get("totals", {}):
        t = obj["totals"]
        return {"kind": "xarm_run", "task": obj.get("task"), "robot": "XArm7", "backend": obj.get("backend"),
                "rate_hz": obj.get("rate_hz"), "duration_s": obj.get("duration_s"), **compact(t),
                **{k: t[k] for k in ("stopped", "clipped", "rate_limited", "max_tracking_error_m")}}
    raise ValueError(f"{path} is neither a summary.json, a parity.json nor a focuspool-xarm run --out file of "
                     "a simulated run")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="focuspool-export",
        description="Export a training checkpoint's EMA policy as an ONNX bundle that the torch-free server loads.",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--ckpt", help="checkpoint directory (e.g. runs/NAME/best)")
    source.add_argument("--annotate", metavar="BUNDLE",
                        help="record --evaluation in an exported bundle's manifest (provenance.closed_loop), "
                             "leaving its graphs as they are: the results were measured on those very files")
    source.add_argument("--untrained", metavar="PRESET", choices=["paper", "cpu", "smoke"],
                        help="export a randomly initialised policy of a preset's architecture, marked "
                             "untrained in its manifest (for tests and wiring checks)")
    parser.add_argument("--out", help="bundle directory to write (replaced if it exists)")
    parser.add_argument("--sampler", choices=["ddim", "flow"], help="inference sampler (default: the checkpoint's; "
                        "a DDPM checkpoint, as the paper preset trains, needs --sampler ddim)")
    parser.add_argument("--steps", type=int, help="sampling steps unrolled into sampler.onnx (default: the "
                                                  "checkpoint's)")
    parser.add_argument("--ddim-start", type=int, metavar="T",
                        help="DDIM's first timestep, the steps spaced evenly below it (2 from 80: 80, 40); default: "
                        "the checkpoint's, else the leading spacing (5 of 100: 80, 60, 40, 20, 0). For 1-3 steps; "
                        "check the result closed-loop (docs/training.md, \"Few steps\")")
    parser.add_argument("--name", help="bundle name (default: the output directory's name)")
    parser.add_argument("--data", help="the demonstration file the checkpoint was trained on: its demo count is "
                        "recorded (its sha256 must match the checkpoint's)")
    parser.add_argument("--evaluation", help="closed-loop results to record in the manifest: a focuspool-sim or "
                        "focuspool-eval summary.json, or the parity.json of python -m training.parity")
    parser.add_argument("--training-commit", help="the source commit the checkpoint was trained with")
    parser.add_argument("--int8-encoder", action="store_true",
                        help="quantize the encoder to int8 (static, QDQ), calibrated on frames of --data; check the "
                        "result closed-loop before serving it (benchmarks/bundle_variants.py)")
    parser.add_argument("--int8-ops", nargs="+", choices=["Conv", "Gemm", "MatMul"], default=["Conv"],
                        help="encoder ops that --int8-encoder quantizes (default: Conv; Conv Gemm also takes the "
                        "refinement's FiLM layers, docs/results.md)")
    parser.add_argument("--no-prefix", action="store_true",
                        help="leave out the sampler's prefix inputs (prefix-conditioned sampling, docs/bundle.md)")
    parser.add_argument("--calibration-frames", type=int, default=200, help="frames for --int8-encoder (200)")
    add_debug_flag(parser)
    args = parser.parse_args(argv)
    if not args.annotate and not args.out:
        parser.error("--out is required")
    return run_cli("focuspool-export", lambda: _export_cli(args), args.debug)


def _export_cli(args: argparse.Namespace) -> int:
    if args.annotate:
        if not args.evaluation:
            raise ValueError("--annotate needs --evaluation FILE")
        annotate_bundle(args.annotate, _evaluation_record(args.evaluation))
        print(f"recorded {args.evaluation} in {Path(args.annotate) / 'manifest.json'}")
        return 0
    if args.untrained:
        from .config import build_config

        torch.manual_seed(0)
        policy, meta = FocusPoolPolicy(build_config(args.untrained).policy), {"step": 0}
    else:
        policy, meta = load_policy(args.ckpt)
    policy.use_sampler(args.sampler, args.steps, "keep" if args.ddim_start is None else args.ddim_start)
    calibration = None
    if args.int8_encoder:
        if not args.data:
            raise ValueError("--int8-encoder needs --data, the demonstrations to calibrate on")
        from .quantize import calibration_feeds

        calibration = calibration_feeds(args.data, policy.cfg.encoder.cameras, tuple(policy.cfg.encoder.image_hw),
                                        frames=args.calibration_frames)
    out = export_bundle(
        policy,
        args.out,
        name=args.name or Path(args.out).name,
        trained=int(meta.get("step", 0)) > 0,
        image_hw=tuple(meta.get("image_hw", (84, 84))),
        provenance={
            "checkpoint": str(args.ckpt) if args.ckpt else f"untrained {args.untrained} preset",
            "dataset_sha256": meta.get("dataset_sha256"),
            "dataset": _dataset_record(args.data, meta.get("dataset_sha256")) if args.data else None,
            "training_config": meta.get("train_config"),
            "training_commit": args.training_commit,
            "step": meta.get("step"),
            # a fine-tuned run: the checkpoint it started from (focuspool-train --init-from)
            "fine_tuned_from": meta.get("init_from"),
            # a distilled student (focuspool-distill): its teacher, settings and teacher-student gap
            "distilled": meta.get("distilled"),
            "evaluation": meta.get("evaluation"),
            "closed_loop": _evaluation_record(args.evaluation) if args.evaluation else None,
        },
        normalizer_stats=meta.get("normalizer_stats"),
        int8_calibration=calibration,
        int8_ops=tuple(args.int8_ops),
        prefix=not args.no_prefix,
        embodiment=meta.get("embodiment"),
    )
    print(f"wrote bundle {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
