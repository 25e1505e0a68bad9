"""Fuzz the model-metadata parser and the graph check (atheris).

Random ``sofi_edge.*`` props (known keys with mutated JSON, unknown keys, odd lengths)
must give a ModelSpec that passes the schema again, or a one-line ModelMetadataError
naming a key; ``check_graph`` must accept or raise ModelLoadError. Any other
exception is a bug. Usage (from the checkout's root): python -m tests.sanitize.fuzz_metadata -max_total_time=60
"""
from __future__ import annotations

import json
import sys

import atheris

with atheris.instrument_imports():
    from runtime.errors import ModelLoadError, ModelMetadataError
    from runtime.pipeline.metadata import OUTPUT_SEMANTICS, ModelSpec
    from runtime.pipeline.metadata_schema import SCHEMA

GOOD = ModelSpec(arch="sofi", inputs=("image", "lines", "line_mask", "segs"),
                 outputs=("pred_zvp", "pred_fovy", "pred_hl", "pred_line_score_logits", "pred_line_class_logits"),
                 output_semantics=OUTPUT_SEMANTICS["sofi"]).to_props()
KEYS = sorted(SCHEMA)
FRAGMENTS = ['"', "[", "]", "{", "}", ",", ":", "-", "1e999", "NaN", "null", "true", "0", "4096", "-5", "0.5",
             '"image"', "\\u0000", "\n", "9" * 30]


@atheris.instrument_func
def one_input(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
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


if __name__ == "__main__":
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()
