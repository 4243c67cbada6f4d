"""Synthetic policy bundles: small real ONNX graphs that honour docs/bundle.md, built
with ``onnx.helper`` (no torch, no training), for tests and benchmarks of the server. The graphs are simple enough
that their outputs can be recomputed in numpy:

encoder.onnx, per frame:
    m_c          = mean over (H, W) of image_<c>              (N, 3) per camera
    x            = concat(m_<cam0>, m_<cam1>, ..., state)     (N, 3 * n_cams + state_dim)
    features     = x @ W_enc + b_enc                          (N, feature_dim)
    attention_c  = softmax(mean(m_c) * w_att_c) over the grid (N, grid_h, grid_w)

sampler.onnx:
    action = reshape(flatten(features) @ W_smp + b_smp, (N, H, A)) + noise_scale * noise

``realistic=True`` adds convolutions to the encoder and an unrolled MLP loop to the
sampler so that a call costs a few milliseconds like a small real policy; its
outputs are then not recomputed in numpy (the light graphs are for checking).

Used by the service tests and by ``benchmarks/`` (installed with the project, so neither
edits ``sys.path``); needs the ``onnx`` package (the ``train`` and ``dev`` extras).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from clients import layout
from clients.hashing import sha256_file
from service import bundle as bundle_format

DEFAULT_CAMERAS = (
    ("agentview", (84, 84), (76, 76)),
    ("robot0_eye_in_hand", (84, 84), (76, 76)),
)
DEFAULT_STATE = layout.STATE_LAYOUT


@dataclass
class TestBundle:
    """What was written, plus numpy re-implementations of both graphs."""

    __test__ = False  # not a pytest test class

    path: Path
    cameras: tuple
    state: tuple
    n_obs_steps: int
    horizon: int
    action_dim: int
    feature_dim: int
    attention_hw: tuple | None
    weights: dict = field(repr=False)
    realistic: bool = False

    @property
    def state_dim(self) -> int:
        return sum(d for _, d in self.state)

    def crop(self, name: str, image: np.ndarray) -> np.ndarray:
        """Centre crop + /255 + HWC->CHW, the way training does it."""
        for cam, (ih, iw), (ch, cw) in self.cameras:
            if cam == name:
                top, left = (ih - ch) // 2, (iw - cw) // 2
                crop = image[top:top + ch, left:left + cw].astype(np.float32) / 255.0
                return crop.transpose(2, 0, 1)
        raise KeyError(name)

    def features(self, images: dict, state: np.ndarray) -> np.ndarray:
        """Expected `features` (feature_dim,) of one frame."""
        assert not self.realistic
        means = [self.crop(cam, images[cam]).mean(axis=(1, 2)) for cam, _, _ in self.cameras]
        x = np.concatenate(means + [np.asarray(state, np.float32)])
        return x @ self.weights["W_enc"] + self.weights["b_enc"]

    def attention(self, name: str, image: np.ndarray) -> np.ndarray:
        assert not self.realistic and self.attention_hw is not None
        m = self.crop(name, image).mean()
        logits = m * self.weights[f"w_att_{name}"]
        e = np.exp(logits - logits.max())
        return (e / e.sum()).reshape(self.attention_hw)

    def action(self, features_history: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """Expected `action` (horizon, action_dim) from (n_obs_steps, feature_dim) features."""
        assert not self.realistic
        flat = np.asarray(features_history, np.float32).reshape(-1)
        out = flat @ self.weights["W_smp"] + self.weights["b_smp"]
        return out.reshape(self.horizon, self.action_dim) + self.weights["noise_scale"] * noise


def _save(model, path: Path, external_data: bool) -> list[str]:
    import onnx

    onnx.checker.check_model(model)
    if external_data:
        location = path.name + ".data"
        onnx.save_model(model, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                        location=location, size_threshold=1024)
        assert (path.parent / location).exists()
        return [path.name, location]
    onnx.save_model(model, str(path))
    return [path.name]


def write_test_bundle(
    path,
    *,
    cameras=DEFAULT_CAMERAS,
    state=DEFAULT_STATE,
    n_obs_steps: int = 2,
    horizon: int = 16,
    action_dim: int = 10,
    feature_dim: int = 32,
    attention_hw=(10, 10),
    external_data: bool = False,
    trained: bool = False,
    name: str = "service_test_bundle",
    seed: int = 0,
    realistic: bool = False,
    realistic_steps: int = 10,
    robot: str | None = None,
    frame: str = "world",
    rate_hz: float | None = None,
) -> TestBundle:
    """Write a complete bundle directory (graphs + manifest.json) and describe it."""
    from onnx import TensorProto, helper, numpy_helper

    path = Path(path)
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    cameras = tuple((c, tuple(ihw), tuple(chw)) for c, ihw, chw in cameras)
    state = tuple((k, int(d)) for k, d in state)
    state_dim = sum(d for _, d in state)
    n_cams = len(cameras)
    grid = None if attention_hw is None else tuple(attention_hw)
    opset = [helper.make_opsetid("", 17)]
    f32 = TensorProto.FLOAT

    weights = {
        "W_enc": rng.normal(0, 0.5, (3 * n_cams + state_dim, feature_dim)).astype(np.float32),
        "b_enc": rng.normal(0, 0.1, (feature_dim,)).astype(np.float32),
        "W_smp": rng.normal(0, 0.3, (n_obs_steps * feature_dim, horizon * action_dim)).astype(np.float32),
        "b_smp": rng.normal(0, 0.1, (horizon * action_dim,)).astype(np.float32),
        "noise_scale": np.float32(0.25),
    }
    if grid is not None:
        for cam, _, _ in cameras:
            weights[f"w_att_{cam}"] = rng.normal(0, 3.0, (grid[0] * grid[1],)).astype(np.float32)

    # ---- encoder -------------------------------------------------------------------
    nodes, inits = [], []
    inputs, outputs = [], []
    pooled = []
    for i, (cam, _, (ch, cw)) in enumerate(cameras):
        inp = f"image_{cam}"
        inputs.append(helper.make_tensor_value_info(inp, f32, ["batch", 3, ch, cw]))
        if realistic:
            w1 = rng.normal(0, 0.2, (16, 3, 3, 3)).astype(np.float32)
            w2 = rng.normal(0, 0.1, (32, 16, 3, 3)).astype(np.float32)
            w3 = rng.normal(0, 0.1, (64, 32, 3, 3)).astype(np.float32)
            inits += [numpy_helper.from_array(w1, f"c1_{i}"), numpy_helper.from_array(w2, f"c2_{i}"),
                      numpy_helper.from_array(w3, f"c3_{i}")]
            nodes += [
                helper.make_node("Conv", [inp, f"c1_{i}"], [f"h1_{i}"], strides=[2, 2], pads=[1, 1, 1, 1]),
                helper.make_node("Relu", [f"h1_{i}"], [f"r1_{i}"]),
                helper.make_node("Conv", [f"r1_{i}", f"c2_{i}"], [f"h2_{i}"], strides=[2, 2], pads=[1, 1, 1, 1]),
                helper.make_node("Relu", [f"h2_{i}"], [f"r2_{i}"]),
                helper.make_node("Conv", [f"r2_{i}", f"c3_{i}"], [f"h3_{i}"], strides=[1, 1], pads=[1, 1, 1, 1]),
                helper.make_node("Relu", [f"h3_{i}"], [f"r3_{i}"]),
                helper.make_node("ReduceMean", [f"r3_{i}"], [f"conv_pool_{i}"], axes=[2, 3], keepdims=0),
                # keep the checkable 3-channel mean as well, so W_enc keeps its shape
                helper.make_node("ReduceMean", [inp], [f"mean_{i}"], axes=[2, 3], keepdims=0),
                helper.make_node("ReduceSum", [f"conv_pool_{i}", "axis1"], [f"conv_sum_{i}"], keepdims=1),
                helper.make_node("Mul", [f"conv_sum_{i}", "zero_scale"], [f"conv_zero_{i}"]),
                helper.make_node("Add", [f"mean_{i}", f"conv_zero_{i}"], [f"m_{i}"]),
            ]
        else:
            nodes.append(helper.make_node("ReduceMean", [inp], [f"m_{i}"], axes=[2, 3], keepdims=0))
        pooled.append(f"m_{i}")
        if grid is not None:
            inits.append(numpy_helper.from_array(weights[f"w_att_{cam}"].reshape(1, -1), f"watt_{i}"))
            inits.append(numpy_helper.from_array(np.array([-1, grid[0], grid[1]], np.int64), f"att_shape_{i}"))
            nodes += [
                helper.make_node("ReduceMean", [f"m_{i}"], [f"mm_{i}"], axes=[1], keepdims=1),
                helper.make_node("Mul", [f"mm_{i}", f"watt_{i}"], [f"logit_{i}"]),
                helper.make_node("Softmax", [f"logit_{i}"], [f"soft_{i}"], axis=-1),
                helper.make_node("Reshape", [f"soft_{i}", f"att_shape_{i}"], [f"attention_{cam}"]),
            ]
            outputs.append(helper.make_tensor_value_info(f"attention_{cam}", f32, ["batch", grid[0], grid[1]]))
    if realistic:
        inits.append(numpy_helper.from_array(np.array(0.0, np.float32), "zero_scale"))
        inits.append(numpy_helper.from_array(np.array([1], np.int64), "axis1"))
    inputs.append(helper.make_tensor_value_info("state", f32, ["batch", state_dim]))
    inits += [numpy_helper.from_array(weights["W_enc"], "W_enc"), numpy_helper.from_array(weights["b_enc"], "b_enc")]
    nodes += [
        helper.make_node("Concat", pooled + ["state"], ["x"], axis=1),
        helper.make_node("MatMul", ["x", "W_enc"], ["xw"]),
        helper.make_node("Add", ["xw", "b_enc"], ["features"]),
    ]
    outputs.insert(0, helper.make_tensor_value_info("features", f32, ["batch", feature_dim]))
    enc = helper.make_model(helper.make_graph(nodes, "encoder", inputs, outputs, inits), opset_imports=opset)
    enc.ir_version = 8
    _save(enc, path / "encoder.onnx", external_data)

    # ---- sampler -------------------------------------------------------------------
    ha = horizon * action_dim
    nodes, inits = [], []
    inits += [
        numpy_helper.from_array(np.array([-1, n_obs_steps * feature_dim], np.int64), "flat_shape"),
        numpy_helper.from_array(np.array([-1, horizon, action_dim], np.int64), "act_shape"),
        numpy_helper.from_array(weights["W_smp"], "W_smp"),
        numpy_helper.from_array(weights["b_smp"], "b_smp"),
        numpy_helper.from_array(np.array(weights["noise_scale"], np.float32), "noise_scale"),
    ]
    nodes += [
        helper.make_node("Reshape", ["features", "flat_shape"], ["flat"]),
        helper.make_node("MatMul", ["flat", "W_smp"], ["fw"]),
        helper.make_node("Add", ["fw", "b_smp"], ["mean_flat"]),
        helper.make_node("Reshape", ["mean_flat", "act_shape"], ["mean_act"]),
        helper.make_node("Mul", ["noise", "noise_scale"], ["scaled_noise"]),
    ]
    last = "mean_act"
    if realistic:
        # An unrolled loop of MLP "denoising steps" whose contribution is multiplied by 0,
        # so the output stays checkable while the cost resembles a small sampler.
        hidden = 512
        inits.append(numpy_helper.from_array(np.array([-1, ha], np.int64), "ha_shape"))
        inits.append(numpy_helper.from_array(np.array(0.0, np.float32), "zero"))
        nodes.append(helper.make_node("Reshape", ["scaled_noise", "ha_shape"], ["z0"]))
        prev = "z0"
        for s in range(realistic_steps):
            w1 = rng.normal(0, 0.05, (ha + n_obs_steps * feature_dim, hidden)).astype(np.float32)
            w2 = rng.normal(0, 0.05, (hidden, hidden)).astype(np.float32)
            w3 = rng.normal(0, 0.05, (hidden, ha)).astype(np.float32)
            inits += [numpy_helper.from_array(w1, f"s{s}_w1"), numpy_helper.from_array(w2, f"s{s}_w2"),
                      numpy_helper.from_array(w3, f"s{s}_w3")]
            nodes += [
                helper.make_node("Concat", [prev, "flat"], [f"s{s}_in"], axis=1),
                helper.make_node("MatMul", [f"s{s}_in", f"s{s}_w1"], [f"s{s}_h1"]),
                helper.make_node("Relu", [f"s{s}_h1"], [f"s{s}_a1"]),
                helper.make_node("MatMul", [f"s{s}_a1", f"s{s}_w2"], [f"s{s}_h2"]),
                helper.make_node("Relu", [f"s{s}_h2"], [f"s{s}_a2"]),
                helper.make_node("MatMul", [f"s{s}_a2", f"s{s}_w3"], [f"s{s}_out"]),
                helper.make_node("Tanh", [f"s{s}_out"], [f"s{s}_z"]),
            ]
            prev = f"s{s}_z"
        nodes += [
            helper.make_node("Mul", [prev, "zero"], ["loop_zero"]),
            helper.make_node("Reshape", ["loop_zero", "act_shape"], ["loop_zero_act"]),
            helper.make_node("Add", ["mean_act", "loop_zero_act"], ["mean_act2"]),
        ]
        last = "mean_act2"
    nodes.append(helper.make_node("Add", [last, "scaled_noise"], ["action"]))
    smp = helper.make_model(
        helper.make_graph(
            nodes, "sampler",
            [helper.make_tensor_value_info("features", f32, ["batch", n_obs_steps, feature_dim]),
             helper.make_tensor_value_info("noise", f32, ["batch", horizon, action_dim])],
            [helper.make_tensor_value_info("action", f32, ["batch", horizon, action_dim])],
            inits,
        ),
        opset_imports=opset,
    )
    smp.ir_version = 8
    _save(smp, path / "sampler.onnx", external_data)

    # ---- manifest ------------------------------------------------------------------
    layout = [{"key": "pos", "dim": 3}, {"key": "rot6d", "dim": 6}, {"key": "gripper", "dim": 1}]
    if action_dim != 10:
        layout = [{"key": "a", "dim": action_dim}]
    enc_outputs = {"features": [-1, feature_dim]}
    if grid is not None:
        enc_outputs.update({f"attention_{c}": [-1, grid[0], grid[1]] for c, _, _ in cameras})
    bundle_format.write_manifest(path, {
        "name": name,
        "trained": trained,
        "cameras": [{"name": c, "image_hw": list(ihw), "crop_hw": list(chw)} for c, ihw, chw in cameras],
        "state": [{"key": k, "dim": d} for k, d in state],
        "n_obs_steps": n_obs_steps,
        "horizon": horizon,
        "n_action_steps": min(8, horizon),
        "action": {"dim": action_dim, "layout": layout, "frame": frame, "gripper": "-1 open, +1 closed",
                   **({"robot": robot} if robot else {}), **({"rate_hz": rate_hz} if rate_hz else {})},
        "sampler": {"kind": "ddim", "steps": realistic_steps if realistic else 1},
        "model": {"pooling": "test-linear", "stage": "none", "feature_dim": feature_dim,
                  "attention_hw": list(grid) if grid is not None else None},
        "normalizer": {
            "state": {"min": [-1.0] * state_dim, "max": [1.0] * state_dim, "identity": [False] * state_dim},
            "action": {"min": [-1.0] * action_dim, "max": [1.0] * action_dim, "identity": [False] * action_dim},
            "folded_into_graphs": True,
        },
        "graphs": {
            "encoder": {
                "file": "encoder.onnx",
                "inputs": {**{f"image_{c}": [-1, 3, chw[0], chw[1]] for c, _, chw in cameras},
                           "state": [-1, state_dim]},
                "outputs": enc_outputs,
            },
            "sampler": {
                "file": "sampler.onnx",
                "inputs": {"features": [-1, n_obs_steps, feature_dim], "noise": [-1, horizon, action_dim]},
                "outputs": {"action": [-1, horizon, action_dim]},
            },
        },
        "provenance": {"dataset_sha256": None, "training_config": {}, "step": 0, "evaluation": None},
    }, created="2026-12-15T03:00:00Z")  # fixed, so that two builds of one bundle are identical
    return TestBundle(path=path, cameras=cameras, state=state, n_obs_steps=n_obs_steps, horizon=horizon,
                      action_dim=action_dim, feature_dim=feature_dim, attention_hw=grid, weights=weights,
                      realistic=realistic)


def read_manifest(path) -> dict:
    return json.loads((Path(path) / "manifest.json").read_text())


def write_manifest(path, manifest: dict) -> None:
    (Path(path) / "manifest.json").write_text(json.dumps(manifest, indent=2))


def rehash(path) -> None:
    """Recompute `files` after a test edited a graph on purpose."""
    m = read_manifest(path)
    m["files"] = {f: sha256_file(Path(path) / f) for f in m["files"]}
    write_manifest(path, m)


def random_images(bundle: TestBundle, rng: np.random.Generator) -> dict:
    return {cam: rng.integers(0, 256, (ih, iw, 3), dtype=np.uint8) for cam, (ih, iw), _ in bundle.cameras}


def random_state(bundle: TestBundle, rng: np.random.Generator) -> dict:
    return {k: rng.normal(0, 1, d).astype(np.float32) for k, d in bundle.state}
