"""Fuzz sofi_edge::MSDeformAttn's input validation through a real onnxruntime session (atheris).

One model whose five inputs have undeclared shapes, so onnxruntime passes whatever
is fed straight to the op: every run must either give the numpy reference's output
(for a level table that fits) or fail with the op's own INVALID_ARGUMENT message.
Level tables are drawn from values that wrap int64 products and sums. Run under the
sanitizer build (tests/sanitize/run.sh) so that an out-of-bounds access aborts.
Usage (from the checkout's root): python -m tests.sanitize.fuzz_msda -max_total_time=60
"""
from __future__ import annotations

import sys

import atheris

import numpy as np  # noqa: E402
import onnxruntime as ort  # noqa: E402
from onnx import TensorProto, helper  # noqa: E402

with atheris.instrument_imports():
    from custom_ops import msda
    from custom_ops.msda.reference import ms_deform_attn
    from runtime.constants import DEFAULT_OPSET, MSDA_DOMAIN, MSDA_OP

NAMES = ("value", "spatial_shapes", "level_start_index", "sampling_locations", "attention_weights")
EDGES = [0, 1, 2, 3, 4, 7, 16, 63, 64, -1, -2, 2**31 - 1, 2**31, 2**32, 2**32 + 1, 2**61, 2**62, 2**63 - 1,
         2**63 - 64, -(2**63), 3 * 2**61]
FLOATS = [0.0, 0.5, 1.0, -0.25, 1.25, float("nan"), float("inf"), -float("inf"), 1e30, -1e30, 1e-40]


def _session() -> ort.InferenceSession:
    types = [TensorProto.FLOAT, TensorProto.INT64, TensorProto.INT64, TensorProto.FLOAT, TensorProto.FLOAT]
    inputs = [helper.make_tensor_value_info(n, t, None) for n, t in zip(NAMES, types)]
    node = helper.make_node(MSDA_OP, list(NAMES), ["output"], domain=MSDA_DOMAIN)
    graph = helper.make_graph([node], "fuzz", inputs, [helper.make_tensor_value_info("output", TensorProto.FLOAT, None)])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", DEFAULT_OPSET),
                                                    helper.make_opsetid(MSDA_DOMAIN, 1)])
    so = ort.SessionOptions()
    so.log_severity_level = 4
    so.intra_op_num_threads = 1
    msda.register(so)
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


SESSION = _session()


def _int(fdp: atheris.FuzzedDataProvider) -> int:
    if fdp.ConsumeBool():
        return EDGES[fdp.ConsumeIntInRange(0, len(EDGES) - 1)]
    return fdp.ConsumeIntInRange(0, 40)


def _dim(fdp: atheris.FuzzedDataProvider, hi: int) -> int:
    return fdp.ConsumeIntInRange(0, hi)


def _floats(fdp: atheris.FuzzedDataProvider, shape: tuple[int, ...], lo: float, hi: float) -> np.ndarray:
    n = int(np.prod(shape))
    out = np.array([fdp.ConsumeFloatInRange(lo, hi) for _ in range(min(n, 64))], np.float32)
    out = np.resize(out, n) if n else out[:0]
    for _ in range(fdp.ConsumeIntInRange(0, 3) if n else 0):
        out[fdp.ConsumeIntInRange(0, n - 1)] = FLOATS[fdp.ConsumeIntInRange(0, len(FLOATS) - 1)]
    return out.reshape(shape)


@atheris.instrument_func
def one_input(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    N, M, D, L, P, Lq = (_dim(fdp, 2), _dim(fdp, 3), _dim(fdp, 9), _dim(fdp, 3), _dim(fdp, 3), _dim(fdp, 5))
    S = _dim(fdp, 48)
    table = np.array([[_int(fdp), _int(fdp)] for _ in range(L)], np.int64).reshape(L, 2)
    starts = np.array([_int(fdp) for _ in range(L)], np.int64)
    loc_shape = [N, Lq, M, L, P, 2]
    attn_shape = [N, Lq, M, L, P]
    value_shape = [N, S, M, D]
    if fdp.ConsumeBool():                    # one shape off by one axis or one rank
        which = fdp.ConsumeIntInRange(0, 2)
        shape = (value_shape, loc_shape, attn_shape)[which]
        if fdp.ConsumeBool() and shape:
            shape.pop(fdp.ConsumeIntInRange(0, len(shape) - 1))
        elif shape:
            shape[fdp.ConsumeIntInRange(0, len(shape) - 1)] += 1
    if fdp.ConsumeBool() and L:               # level table of the wrong shape
        table = table.reshape(-1) if fdp.ConsumeBool() else np.concatenate([table, table], 1)
    feed = {"value": _floats(fdp, tuple(value_shape), -4.0, 4.0), "spatial_shapes": table,
            "level_start_index": starts, "sampling_locations": _floats(fdp, tuple(loc_shape), -0.5, 1.5),
            "attention_weights": _floats(fdp, tuple(attn_shape), 0.0, 1.0)}
    try:
        out = SESSION.run(None, feed)[0]
    except Exception as exc:
        if "MSDeformAttn" not in str(exc) and "Invalid" not in str(exc):
            raise AssertionError(f"unexpected error: {exc}") from None
        return
    # Accepted: the inputs were consistent and every level fits, so the reference must agree.
    v, loc = feed["value"].shape, feed["sampling_locations"].shape
    assert out.shape == (loc[0], loc[1], v[2] * v[3]), (out.shape, v, loc)
    comparable = table.ndim == 2 and table.shape[1:] == (2,) and (table[:, 0] * table[:, 1] > 0).all()  # the reference needs non-empty levels
    if out.size and comparable and all(np.isfinite(feed[k]).all() for k in ("value", "sampling_locations", "attention_weights")):
        want = ms_deform_attn(**feed)
        finite = np.isfinite(want)
        assert np.allclose(out[finite], want[finite], atol=1e-3), (table, starts)


if __name__ == "__main__":
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()
