"""int8 encoder graphs: static post-training quantization with onnxruntime.

The encoder's convolutions (the ResNet-18 trunk) are quantized to int8 in QDQ form:
weights per output channel, activations per tensor with MinMax ranges measured on
frames of the training demonstrations. onnxruntime runs such a graph with its int8
kernels (VNNI / AMX on x86). The pooling attention and the projections stay in
float32: quantizing their MatMuls too was measured at 1.6% median relative error
on the features, ten times the convolutions' alone (docs/results.md). The sampler
stays float32: its one-dimensional UNet runs on 16-step sequences, where the cost
is per node, not per multiply, and Q/DQ nodes would add to it.

A quantized bundle computes different numbers from its float32 twin, so it is
accepted only with a closed-loop check (benchmarks/bundle_variants.py).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from service.runtime import crop_chw

#: which ops are quantized (see the module docstring)
QUANTIZED_OPS = ("Conv",)


def calibration_feeds(data: str | Path, cameras: Sequence[str], crop_hw: tuple[int, int], *, frames: int = 200,
                      seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Encoder inputs (batch 1) from ``frames`` frames spread over the training split
    of a demonstration file: centre-cropped images in [0, 1], CHW, and the state."""
    import h5py

    from training.data.reader import demo_names, policy_state

    rng = np.random.default_rng(seed)
    with h5py.File(data, "r") as f:
        names = demo_names(f, "train" if "mask" in f else None)
        picks = sorted(str(names[i]) for i in rng.integers(0, len(names), frames))
        feeds = []
        for name in picks:
            obs = f["data"][name]["obs"]
            t = int(rng.integers(0, obs[f"{cameras[0]}_image"].shape[0]))
            feed = {}
            for cam in cameras:
                feed[f"image_{cam}"] = crop_chw(obs[f"{cam}_image"][t], crop_hw)[None]  # as the server does
            feed["state"] = policy_state(obs["robot0_eef_pos"][t:t + 1], obs["robot0_eef_quat"][t:t + 1],
                                         obs["robot0_gripper_qpos"][t:t + 1])
            feeds.append(feed)
    return feeds


def quantize_encoder(src: Path, dst: Path, feeds: Iterable[dict[str, np.ndarray]],
                     ops: Sequence[str] = QUANTIZED_OPS) -> dict:
    """Write the int8 (QDQ) form of the encoder graph ``src`` to ``dst`` (one file,
    no external data). Returns what was done, for the manifest."""
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    feeds = list(feeds)

    class Reader(CalibrationDataReader):
        def __init__(self):
            self._it = iter(feeds)

        def get_next(self):
            return next(self._it, None)

    with tempfile.TemporaryDirectory() as tmp:
        whole = Path(tmp) / "encoder_fp32.onnx"
        onnx.save(onnx.load(str(src)), str(whole))  # external data pulled in: the tools want one file
        pre = Path(tmp) / "encoder_pre.onnx"
        quant_pre_process(str(whole), str(pre), skip_symbolic_shape=True)
        quantize_static(str(pre), str(dst), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        op_types_to_quantize=list(ops), calibrate_method=CalibrationMethod.MinMax)
    return {"encoder": "int8", "format": "QDQ", "ops": list(ops), "weights": "int8 per channel",
            "activations": "uint8 per tensor, MinMax", "calibration_frames": len(feeds), "sampler": "float32"}
