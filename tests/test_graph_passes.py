"""The exact graph rewrite applied at export (training/graph_passes.py)."""

import shutil

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from torch import nn

from training.export import _export
from training.graph_passes import drop_shape_reshapes


class GroupNormBlock(nn.Module):
    """The sampler's pattern: Conv1d -> GroupNorm -> Mish, dynamic batch."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv1d(8, 16, 3, padding=1)
        self.norm = nn.GroupNorm(4, 16)
        self.out = nn.Conv1d(16, 8, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(nn.functional.mish(self.norm(self.conv(x))))


def run(path, x):
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]


@pytest.mark.slow  # over 1.5 s: a real server or a long real-time loop
def test_group_norm_reshapes_lose_their_shape_nodes_and_compute_the_same_bits(tmp_path):
    torch.manual_seed(0)
    block = GroupNormBlock().eval()
    orig = tmp_path / "orig" / "g.onnx"
    orig.parent.mkdir()
    _export(block, (torch.randn(2, 8, 12),), orig, ["x"], ["y"])
    before = onnx.load(str(orig), load_external_data=False).graph
    assert any(n.op_type == "Shape" for n in before.node)  # the exporter's pattern, or the test proves nothing

    new_dir = tmp_path / "new"
    shutil.copytree(orig.parent, new_dir)
    assert drop_shape_reshapes(new_dir / "g.onnx") >= 1
    after = onnx.load(str(new_dir / "g.onnx"), load_external_data=False).graph
    assert not any(n.op_type == "Shape" for n in after.node)
    assert len(after.node) < len(before.node)

    rng = np.random.default_rng(0)
    for batch in (1, 3, 7):  # the batch entry 0 copies the dynamic dimension, whatever it is
        x = rng.standard_normal((batch, 8, 12)).astype(np.float32)
        want = run(orig, x)
        np.testing.assert_array_equal(run(new_dir / "g.onnx", x), want)
        with torch.no_grad():
            np.testing.assert_allclose(want, block(torch.from_numpy(x)).numpy(), atol=1e-5)


def test_a_reshape_to_a_dynamic_shape_is_left_alone(tmp_path):
    # Reshape(flat, Shape(x)) where x's last dim is dynamic: a constant target would be
    # wrong for other lengths, so the pass must not touch it.
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", 3, "length"])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", 3, "length"])
    flat = helper.make_tensor("flat_shape", TensorProto.INT64, [2], [0, -1])
    graph = helper.make_graph(
        [helper.make_node("Reshape", ["x", "flat_shape"], ["flat"]), helper.make_node("Shape", ["x"], ["shape"]),
         helper.make_node("Relu", ["flat"], ["act"]), helper.make_node("Reshape", ["act", "shape"], ["y"])],
        "dynamic", [x], [y], [flat])
    path = tmp_path / "d.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)]), str(path))
    assert drop_shape_reshapes(path) == 0
    assert [n.op_type for n in onnx.load(str(path)).graph.node] == ["Reshape", "Shape", "Relu", "Reshape"]
    for length in (4, 9):
        v = np.random.default_rng(length).standard_normal((2, 3, length)).astype(np.float32)
        np.testing.assert_array_equal(run(path, v), np.maximum(v, 0))
