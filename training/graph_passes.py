"""Exact rewrites of exported ONNX graphs that onnxruntime does not do itself.

The sampler is a 1D UNet on 16-step sequences, unrolled over the DDIM steps: about
300 small nodes a step, so onnxruntime's cost there is per node, not per multiply
(docs/results.md, issue 14). The torch exporter writes each GroupNorm as
``Reshape -> InstanceNormalization -> Reshape(x, Shape(input)) -> Mul -> Add``. The
``Shape`` node is there only because the batch dimension is dynamic; a constant
target shape whose batch entry is 0 ("copy this dimension", ONNX Reshape with
``allowzero=0``) says the same thing without a node. The rewrite changes no number
the graph computes, so it needs no closed-loop check; tests/test_export.py runs the
rewritten graphs against torch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _static_tail(value_info) -> list[int] | None:
    """The dims after the first of a tensor's inferred shape, when all are static."""
    dims = value_info.type.tensor_type.shape.dim
    if len(dims) < 2:
        return None
    tail = []
    for d in dims[1:]:
        if not d.HasField("dim_value"):
            return None
        tail.append(int(d.dim_value))
    return tail


def drop_shape_reshapes(path: str | Path) -> int:
    """Replace every ``Reshape(x, Shape(y))`` whose ``y`` has static dims after the
    batch with ``Reshape(x, [0, d1, d2, ...])``, and drop ``Shape`` nodes left unused.

    The batch entry 0 copies x's first dim, which equals y's when the Reshape
    restores a shape (x and y hold the same number of elements per batch item, which
    is checked here). Rewrites the model file in place (weights stay in their
    external data file); returns how many Reshapes were rewritten.
    """
    import onnx
    from onnx import numpy_helper

    path = Path(path)
    model = onnx.load(str(path), load_external_data=False)
    inferred = onnx.shape_inference.infer_shapes(model)
    infos = {v.name: v for v in list(inferred.graph.value_info) + list(inferred.graph.input)
             + list(inferred.graph.output)}
    graph = model.graph
    if any(a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS) for n in graph.node
           for a in n.attribute):
        return 0  # uses inside If/Loop bodies are not tracked here: leave such graphs alone

    def whole_shape(node) -> bool:  # Shape without slicing: start absent or 0, end absent
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        return attrs.get("start", 0) == 0 and "end" not in attrs

    shape_of = {n.output[0]: n for n in graph.node if n.op_type == "Shape" and whole_shape(n)}
    rewritten = 0
    for node in graph.node:
        if node.op_type != "Reshape" or node.input[1] not in shape_of:
            continue
        if any(a.name == "allowzero" and onnx.helper.get_attribute_value(a) for a in node.attribute):
            continue
        source = shape_of[node.input[1]].input[0]
        src_tail = _static_tail(infos[source]) if source in infos else None
        x_tail = _static_tail(infos[node.input[0]]) if node.input[0] in infos else None
        if src_tail is None or x_tail is None or int(np.prod(src_tail)) != int(np.prod(x_tail)):
            continue
        if 0 in src_tail:  # a 0 would mean "copy" in the target, and empty items say nothing of dim 0
            continue
        const_name = f"{node.output[0]}__static_shape"
        graph.initializer.append(numpy_helper.from_array(np.array([0, *src_tail], np.int64), const_name))
        node.input[1] = const_name
        rewritten += 1
    used = {i for n in graph.node for i in n.input} | {o.name for o in graph.output}
    keep = [n for n in graph.node if not (n.op_type == "Shape" and n.output[0] not in used)]
    del graph.node[:]
    graph.node.extend(keep)
    tmp = path.with_suffix(path.suffix + ".tmp")
    onnx.save(model, str(tmp))
    onnx.checker.check_model(str(tmp))  # by path: the weights resolve next to it
    tmp.replace(path)
    return rewritten
