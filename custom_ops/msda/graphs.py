"""Small ONNX graphs of MSDeformAttn for tests and benchmarks (needs ``onnx``).

``msda_model`` is one ``sofi_edge::MSDeformAttn`` node; ``grid_sample_model``
is the standard per-level GridSample decomposition (what a plain export of
``ms_deform_attn_core_pytorch`` gives), with the same inputs and output.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from custom_ops.msda.constants import DOMAIN as MSDA_DOMAIN, OP as MSDA_OP

DEFAULT_OPSET = 18                  # standard-domain opset of these hand-built graphs (the exporter's default)

INPUT_NAMES: tuple[str, ...] = (
    "value", "spatial_shapes", "level_start_index", "sampling_locations", "attention_weights")


def level_table(shapes: Sequence[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """spatial_shapes [L, 2] and level_start_index [L] (int64) of contiguous levels."""
    table = np.asarray(shapes, np.int64).reshape(-1, 2)
    sizes = table[:, 0] * table[:, 1]
    return table, np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)


def _io(M: int | str, D: int | str, L: int | str, P: int | str):
    from onnx import TensorProto, helper

    f = TensorProto.FLOAT
    inputs = [
        helper.make_tensor_value_info("value", f, ["N", "S", M, D]),
        helper.make_tensor_value_info("spatial_shapes", TensorProto.INT64, [L, 2]),
        helper.make_tensor_value_info("level_start_index", TensorProto.INT64, [L]),
        helper.make_tensor_value_info("sampling_locations", f, ["N", "Lq", M, L, P, 2]),
        helper.make_tensor_value_info("attention_weights", f, ["N", "Lq", M, L, P]),
    ]
    channels = M * D if isinstance(M, int) and isinstance(D, int) else "C"
    output = helper.make_tensor_value_info("output", f, ["N", "Lq", channels])
    return inputs, output


def msda_model(M: int, D: int, L: int, P: int, shapes: Sequence[tuple[int, int]] | None = None,
               *, symbolic: bool = False, starts: Sequence[int] | None = None) -> bytes:
    """Serialized model with one MSDeformAttn node.

    With ``shapes`` the level table is baked in as initializers (as an exported
    model has it); otherwise spatial_shapes and level_start_index are inputs.
    ``starts`` overrides the baked level_start_index (default: contiguous levels),
    e.g. to write the crafted tables a hostile file may carry.
    ``symbolic`` declares M, D, L and P as named dims, so that onnxruntime
    leaves every shape check to the kernel.
    """
    from onnx import helper, numpy_helper

    inputs, output = _io(*(("M", "D", "L", "P") if symbolic else (M, D, L, P)))
    initializers = []
    if shapes is not None:
        table, contiguous = level_table(shapes)
        starts = contiguous if starts is None else np.asarray(starts, np.int64).reshape(-1)
        initializers = [numpy_helper.from_array(table, "spatial_shapes"),
                        numpy_helper.from_array(starts, "level_start_index")]
        inputs = [inputs[0], inputs[3], inputs[4]]
    node = helper.make_node(MSDA_OP, list(INPUT_NAMES), ["output"], domain=MSDA_DOMAIN)
    graph = helper.make_graph([node], "msda", inputs, [output], initializer=initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", DEFAULT_OPSET),
                                                    helper.make_opsetid(MSDA_DOMAIN, 1)])
    return model.SerializeToString()


def grid_sample_model(M: int, D: int, P: int, shapes: Sequence[tuple[int, int]]) -> bytes:
    """Serialized per-level GridSample decomposition for fixed level ``shapes``.

    Inputs value, sampling_locations, attention_weights (N and Lq dynamic);
    output [N, Lq, M·D]. Same op sequence as ``ms_deform_attn_core_pytorch``.
    """
    from onnx import helper, numpy_helper

    L = len(shapes)
    inputs, output = _io(M, D, L, P)
    mode = "linear" if DEFAULT_OPSET >= 20 else "bilinear"  # renamed in opset 20
    consts = {"split_sizes": [h * w for h, w in shapes], "neg1": [-1], "d": [D], "one_i": [1],
              "lp": [L * P], "md": [M * D], "p2": [P, 2], "axis_m2": [-2], "last_axis": [-1]}
    inits = [numpy_helper.from_array(np.asarray(v, np.int64), k) for k, v in consts.items()]
    inits += [numpy_helper.from_array(np.asarray([2.0], np.float32), "two"),
              numpy_helper.from_array(np.asarray([1.0], np.float32), "one")]
    n = helper.make_node
    nodes = [n("Split", ["value", "split_sizes"], [f"v{l}" for l in range(L)], axis=1),
             n("Mul", ["sampling_locations", "two"], ["loc2"]),
             n("Sub", ["loc2", "one"], ["grid"]),
             n("Split", ["grid"], [f"g{l}" for l in range(L)], axis=3, num_outputs=L),
             n("Shape", ["sampling_locations"], ["lq"], start=1, end=2),
             n("Shape", ["value"], ["batch"], start=0, end=1)]
    for l, (h, w) in enumerate(shapes):
        inits.append(numpy_helper.from_array(np.asarray([-1, D, h, w], np.int64), f"vshape{l}"))
        nodes += [
            # value [N, HW, M, D] -> [N, M, D, HW] -> [N*M, D, H, W]
            n("Transpose", [f"v{l}"], [f"vt{l}"], perm=[0, 2, 3, 1]),
            n("Reshape", [f"vt{l}", f"vshape{l}"], [f"vr{l}"]),
            # grid [N, Lq, M, 1, P, 2] -> [N, M, Lq, 1, P, 2] -> [N*M, Lq, P, 2]
            n("Transpose", [f"g{l}"], [f"gt{l}"], perm=[0, 2, 1, 3, 4, 5]),
            n("Concat", ["neg1", "lq", "p2"], [f"gshape{l}"], axis=0),
            n("Reshape", [f"gt{l}", f"gshape{l}"], [f"gr{l}"]),
            n("GridSample", [f"vr{l}", f"gr{l}"], [f"s{l}"], mode=mode, padding_mode="zeros", align_corners=0),
            n("Unsqueeze", [f"s{l}", "axis_m2"], [f"su{l}"]),  # [N*M, D, Lq, 1, P]
        ]
    nodes += [
        n("Concat", [f"su{l}" for l in range(L)], ["stacked"], axis=-2),  # [N*M, D, Lq, L, P]
        n("Concat", ["neg1", "d", "lq", "lp"], ["flat_shape"], axis=0),
        n("Reshape", ["stacked", "flat_shape"], ["flat"]),  # [N*M, D, Lq, L*P]
        # attention [N, Lq, M, L, P] -> [N, M, Lq, L, P] -> [N*M, 1, Lq, L*P]
        n("Transpose", ["attention_weights"], ["at"], perm=[0, 2, 1, 3, 4]),
        n("Concat", ["neg1", "one_i", "lq", "lp"], ["a_shape"], axis=0),
        n("Reshape", ["at", "a_shape"], ["ar"]),
        n("Mul", ["flat", "ar"], ["weighted"]),
        n("ReduceSum", ["weighted", "last_axis"], ["summed"], keepdims=0),  # [N*M, D, Lq]
        n("Concat", ["batch", "md", "lq"], ["o_shape"], axis=0),
        n("Reshape", ["summed", "o_shape"], ["o3"]),  # [N, M*D, Lq]
        n("Transpose", ["o3"], ["output"], perm=[0, 2, 1]),
    ]
    graph = helper.make_graph(nodes, "msda_grid_sample", [inputs[0], inputs[3], inputs[4]], [output],
                              initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", DEFAULT_OPSET)])
    return model.SerializeToString()
