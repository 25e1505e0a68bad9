"""Fuzz the model-metadata parser and the graph check (atheris).

Random ``sofi_edge.*`` props (known keys with mutated JSON, unknown keys, odd lengths)
must give a ModelSpec that passes the schema again, or a one-line ModelMetadataError
naming a key; ``check_graph`` and ``check_input_shapes`` must accept or raise
ModelLoadError. The protobuf reader of metadata_props (``model_props``) is run on
mutated serialised models: where the onnx package parses the bytes, it must find the
same entries. Any other exception is a bug. Usage (from the checkout's root): python -m tests.sanitize.fuzz_metadata -max_total_time=60
"""
from __future__ import annotations

import json
import os
import sys

import atheris
import onnx
from onnx import helper

with atheris.instrument_imports():
    from runtime.errors import ModelLoadError, ModelMetadataError
    from runtime.pipeline.metadata import OUTPUT_SEMANTICS, ModelSpec
    from runtime.pipeline.metadata_schema import SCHEMA
    from runtime.pipeline.model_props import read_metadata_props

GOOD = ModelSpec(arch="sofi", inputs=("image", "lines", "line_mask", "segs"),
                 outputs=("pred_zvp", "pred_fovy", "pred_hl", "pred_line_score_logits", "pred_line_class_logits"),
                 output_semantics=OUTPUT_SEMANTICS["sofi"]).to_props()
KEYS = sorted(SCHEMA)
FRAGMENTS = ['"', "[", "]", "{", "}", ",", ":", "-", "1e999", "NaN", "null", "true", "0", "4096", "-5", "0.5",
             '"image"', "\\u0000", "\n", "9" * 30]


_MODEL = helper.make_model(helper.make_graph(
    [helper.make_node("Identity", ["image"], ["pred_zvp"])], "g",
    [helper.make_tensor_value_info("image", onnx.TensorProto.FLOAT, ["batch", 3, 512, 512])],
    [helper.make_tensor_value_info("pred_zvp", onnx.TensorProto.FLOAT, ["batch", 3])]))
_SCRATCH = os.memfd_create("fuzz_model") if hasattr(os, "memfd_create") else None


def _props_of(fdp: atheris.FuzzedDataProvider) -> None:
    """A model with fuzzed metadata entries, serialised and then mutated: model_props must read what onnx
    reads, wherever onnx can parse it, and never raise."""
    model = onnx.ModelProto()
    model.CopyFrom(_MODEL)
    for _ in range(fdp.ConsumeIntInRange(0, 3)):
        model.metadata_props.add(key=fdp.ConsumeUnicodeNoSurrogates(6), value=fdp.ConsumeUnicodeNoSurrogates(20))
    raw = bytearray(model.SerializeToString())
    for _ in range(fdp.ConsumeIntInRange(0, 3)):
        if raw:
            raw[fdp.ConsumeIntInRange(0, len(raw) - 1)] = fdp.ConsumeIntInRange(0, 255)
    if fdp.ConsumeBool():
        raw = raw[:fdp.ConsumeIntInRange(0, len(raw))]
    os.ftruncate(_SCRATCH, 0)
    os.pwrite(_SCRATCH, bytes(raw), 0)
    found = read_metadata_props(f"/proc/self/fd/{_SCRATCH}")
    try:
        parsed = onnx.load_model_from_string(bytes(raw))
    except Exception:                              # noqa: BLE001 — not a ModelProto: nothing to compare
        return
    # protobuf keeps a key or value that is not UTF-8 as bytes; the reader gives None for it.
    want = [tuple(t if isinstance(t, str) else None for t in (p.key, p.value)) for p in parsed.metadata_props]
    assert found == want, (found, want)


def _input_shapes(spec: ModelSpec, fdp: atheris.FuzzedDataProvider) -> None:
    dims = [None, 0, 1, 3, 4, 512, 1024, 1025, -1, 2**40]
    shapes = {}
    for name in spec.inputs:
        rank = fdp.ConsumeIntInRange(0, 6)
        shape = None if rank == 6 else tuple(dims[fdp.ConsumeIntInRange(0, len(dims) - 1)] for _ in range(rank))
        shapes[name] = (("float32", "float64", "int64")[fdp.ConsumeIntInRange(0, 2)], shape)
    try:
        spec.check_input_shapes(shapes, "fuzz.onnx")
    except ModelLoadError as exc:
        assert "\n" not in str(exc), str(exc)


@atheris.instrument_func
def one_input(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    if _SCRATCH is not None and fdp.ConsumeIntInRange(0, 3) == 0:
        _props_of(fdp)
        return
    props = dict(GOOD)
    for _ in range(fdp.ConsumeIntInRange(0, 4)):
        key = "sofi_edge." + (KEYS[fdp.ConsumeIntInRange(0, len(KEYS) - 1)] if fdp.ConsumeBool()
                              else fdp.ConsumeUnicodeNoSurrogates(8))
        how = fdp.ConsumeIntInRange(0, 3)
        if how == 0:
            props[key] = fdp.ConsumeUnicodeNoSurrogates(40)
        elif how == 1:
            props[key] = "".join(FRAGMENTS[fdp.ConsumeIntInRange(0, len(FRAGMENTS) - 1)]
                                 for _ in range(fdp.ConsumeIntInRange(0, 12)))
        elif how == 2 and key in props:
            raw = props[key]
            at = fdp.ConsumeIntInRange(0, len(raw))
            props[key] = raw[:at] + FRAGMENTS[fdp.ConsumeIntInRange(0, len(FRAGMENTS) - 1)] + raw[at + 1:]
        else:
            props.pop(key, None)
    try:
        spec = ModelSpec.from_props(props, source="fuzz.onnx")
    except ModelMetadataError as exc:
        assert "\n" not in str(exc), str(exc)
        return
    assert ModelSpec.from_props(spec.to_props()) == spec          # what it accepts, it writes back the same
    json.dumps(spec.to_props())
    outputs = [fdp.ConsumeUnicodeNoSurrogates(12) for _ in range(fdp.ConsumeIntInRange(0, 3))]
    try:
        spec.check_graph(list(spec.inputs), list(spec.outputs) + outputs, "fuzz.onnx")
        spec.check_graph(outputs, outputs, "fuzz.onnx")
    except ModelLoadError:
        pass
    _input_shapes(spec, fdp)


if __name__ == "__main__":
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()
