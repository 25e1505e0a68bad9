"""Test support for the runtime: exact camera geometry and small hand-built ONNX models.

``perfect_outputs`` gives what a perfect network would output for a known camera,
built with the official ground-truth formulas (sofi.md §3.1, ctrlc-mscc.md §1.9).
``toy_model`` writes a real ONNX graph with the exported models' inputs, outputs and
metadata: constant camera heads and line logits computed from the ``lines`` input
(near-vertical lines → "vertical", near-horizontal → "horizontal", else "other").
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from runtime import constants as C
from runtime.archs import ARCH_SPECS
from runtime.pipeline.metadata import OUTPUT_SEMANTICS, ModelSpec

INPUTS = {name: spec.input_names for name, spec in ARCH_SPECS.items()}
LINE_OUTPUTS = {name: tuple(t.name for t in spec.line_heads) for name, spec in ARCH_SPECS.items()}
INPUT_SHAPES = {t.name: list(t.shape[1:]) for spec in ARCH_SPECS.values() for t in spec.inputs}


def csv_up(pitch_deg: float, roll_csv_deg: float) -> np.ndarray:
    """The official ground-truth up vector ``(−sin r cos p, −cos r cos p, sin p)`` from GSV CSV angles."""
    p, r = math.radians(pitch_deg), math.radians(roll_csv_deg)
    return np.array([-math.sin(r) * math.cos(p), -math.cos(r) * math.cos(p), math.sin(p)])


def perfect_outputs(arch: str, pitch: float, roll_csv: float, focal_px: float, width: int, height: int,
                    protocol: str = "crop", scale: float = 1.0, line_class: np.ndarray | None = None) -> dict:
    """Batched ``[1, ...]`` outputs a perfect ``arch`` model gives for this camera and image.

    ``scale`` multiplies the homogeneous heads (sign and scale are free for SOFI's raw
    heads); ``line_class`` ``[K]`` (0/1/2) sets confident line logits for the first slots.
    """
    up = csv_up(pitch, roll_csv)
    f_n = focal_px / (min(width, height) / 2)
    zvp = np.array([f_n * up[0], f_n * up[1], up[2]])        # ∝ (f_n·ux/uz, f_n·uy/uz, 1), finite at uz = 0
    hl = np.array([up[0], up[1], f_n * up[2]])
    ref = min(width, height) if protocol == "crop" else height
    fovy = 2 * math.atan(ref / (2 * focal_px))
    if OUTPUT_SEMANTICS[arch]["zvp"] == "unit_homogeneous":
        zvp, hl = zvp / np.linalg.norm(zvp), hl / np.linalg.norm(hl)
    out = {"pred_zvp": (scale * zvp)[None].astype(np.float64), "pred_fovy": np.array([[fovy]]),
           "pred_hl": (scale * hl)[None].astype(np.float64)}
    cls = np.zeros(C.NUM_LINES, np.int64)
    if line_class is not None:
        cls[:len(line_class)] = line_class
    onehot = np.eye(3)[cls]
    logits = np.where(onehot > 0, 8.0, -8.0)
    if arch == "sofi":
        out["pred_line_class_logits"] = logits[None]
        out["pred_line_score_logits"] = np.where(cls > 0, 8.0, -8.0)[None, :, None]
    else:
        out["pred_vline_logits"] = logits[None, :, 1:2]
        out["pred_hline_logits"] = logits[None, :, 2:3]
    return out


def _const(name: str, value) -> onnx.NodeProto:
    return helper.make_node("Constant", [], [name], value=numpy_helper.from_array(np.asarray(value, np.float32), name))


def toy_model(path: Path, arch: str = "ctrlc", *, camera: dict | None = None, batch: int | None = None,
              metadata: bool = True, custom_node: bool = False) -> Path:
    """Write a small real ONNX model with ``arch``'s inputs/outputs (see the module docstring).

    ``camera``: ``{"pred_zvp": [3], "pred_fovy": [1], "pred_hl": [3]}`` constants (default: a
    fixed camera); ``batch``: a fixed batch size (None: dynamic); ``metadata=False`` leaves
    out the sofi-edge metadata; ``custom_node`` adds a ``sofi_edge:MSDeformAttn`` node.
    """
    cam = camera or {k: v[0] for k, v in perfect_outputs(arch, 7.0, -4.0, 500.0, 640, 640).items()
                     if k in ("pred_zvp", "pred_fovy", "pred_hl")}
    b = batch if batch is not None else "batch"
    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [b] + INPUT_SHAPES[n]) for n in INPUTS[arch]]
    nodes = [
        helper.make_node("Constant", [], ["axes_img"], value=numpy_helper.from_array(np.array([1, 2, 3], np.int64))),
        helper.make_node("ReduceMean", ["image", "axes_img"], ["img_mean"], keepdims=0),   # [B]
        helper.make_node("Constant", [], ["axis1"], value=numpy_helper.from_array(np.array([1], np.int64))),
        helper.make_node("Unsqueeze", ["img_mean", "axis1"], ["img_mean1"]),                # [B, 1]
        _const("zero", 0.0), helper.make_node("Mul", ["img_mean1", "zero"], ["zeros_b1"]),
    ]
    for key in ("pred_zvp", "pred_fovy", "pred_hl"):
        nodes += [_const(f"{key}_c", np.asarray(cam[key], np.float32).reshape(1, -1)),
                  helper.make_node("Add", ["zeros_b1", f"{key}_c"], [key])]
    for name, start in (("a", 0), ("b", 1)):
        nodes += [helper.make_node("Constant", [], [f"{name}_s"], value=numpy_helper.from_array(np.array([start], np.int64))),
                  helper.make_node("Constant", [], [f"{name}_e"], value=numpy_helper.from_array(np.array([start + 1], np.int64))),
                  helper.make_node("Constant", [], [f"{name}_ax"], value=numpy_helper.from_array(np.array([2], np.int64))),
                  helper.make_node("Slice", ["lines", f"{name}_s", f"{name}_e", f"{name}_ax"], [name]),
                  helper.make_node("Mul", [name, name], [f"{name}2"])]
    nodes += [helper.make_node("Sub", ["a2", "b2"], ["d"]), helper.make_node("Add", ["a2", "b2"], ["s0"]),
              _const("eps", 1e-12), helper.make_node("Add", ["s0", "eps"], ["s"]),
              helper.make_node("Div", ["d", "s"], ["r"]),                               # [B, L, 1] in [-1, 1]
              _const("ten", 10.0), _const("mten", -10.0), _const("five", 5.0),
              helper.make_node("Mul", ["r", "ten"], ["r10"]), helper.make_node("Sub", ["r10", "five"], ["v"]),
              helper.make_node("Mul", ["r", "mten"], ["rm10"]), helper.make_node("Sub", ["rm10", "five"], ["h"])]
    if arch == "sofi":
        nodes += [helper.make_node("Mul", ["r", "zero"], ["o"]),       # "other" wins unless v or h > 0
                  helper.make_node("Concat", ["o", "v", "h"], ["pred_line_class_logits"], axis=2),
                  helper.make_node("Max", ["v", "h"], ["pred_line_score_logits"])]
    else:
        nodes += [helper.make_node("Identity", ["v"], ["pred_vline_logits"]),
                  helper.make_node("Identity", ["h"], ["pred_hline_logits"])]
    outputs = [helper.make_tensor_value_info("pred_zvp", TensorProto.FLOAT, [b, 3]),
               helper.make_tensor_value_info("pred_fovy", TensorProto.FLOAT, [b, 1]),
               helper.make_tensor_value_info("pred_hl", TensorProto.FLOAT, [b, 3])]
    width = 3 if arch == "sofi" else 1
    outputs += [helper.make_tensor_value_info(LINE_OUTPUTS[arch][0], TensorProto.FLOAT, [b, C.NUM_LINES, 1]),
                helper.make_tensor_value_info(LINE_OUTPUTS[arch][1], TensorProto.FLOAT, [b, C.NUM_LINES, width])]
    opsets = [helper.make_opsetid("", C.DEFAULT_OPSET)]
    if custom_node:
        nodes.append(helper.make_node(C.MSDA_OP, ["pred_zvp"], ["msda_out"], domain=C.MSDA_DOMAIN))
        outputs.append(helper.make_tensor_value_info("msda_out", TensorProto.FLOAT, [b, 3]))
        opsets.append(helper.make_opsetid(C.MSDA_DOMAIN, 1))
    graph = helper.make_graph(nodes, f"toy_{arch}", inputs, outputs)
    model = helper.make_model(graph, opset_imports=opsets, producer_name="sofi-edge-tests")
    model.ir_version = 10
    if metadata:
        spec = ModelSpec(arch=arch, inputs=INPUTS[arch], outputs=tuple(o.name for o in outputs),
                         msda="custom" if custom_node else ("grid_sample" if arch == "sofi" else "none"),
                         output_semantics=OUTPUT_SEMANTICS[arch], random_weights=True)
        for key, value in spec.to_props().items():
            model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))
    return Path(path)


def model_with_head_sliced(path: Path, head: str, keep: int, axis: int) -> Path:
    """A toy CTRL-C model whose output ``head`` keeps only ``keep`` entries along ``axis`` (shape undeclared)."""
    model = onnx.load(str(toy_model(path, "ctrlc")))
    g = model.graph
    for node in g.node:
        if node.output and node.output[0] == head:
            node.output[0] = head + "_full"
    g.initializer.extend([numpy_helper.from_array(np.array([0], np.int64), "cut_start"),
                          numpy_helper.from_array(np.array([keep], np.int64), "cut_end"),
                          numpy_helper.from_array(np.array([axis], np.int64), "cut_axis")])
    g.node.append(helper.make_node("Slice", [head + "_full", "cut_start", "cut_end", "cut_axis"], [head]))
    for out in g.output:
        if out.name == head:
            out.type.tensor_type.ClearField("shape")
    onnx.save(model, str(path))
    return path
