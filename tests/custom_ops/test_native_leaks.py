"""Valid and crafted inputs leave the heap as they found them: no native code path leaks.

glibc's ``mallinfo2`` counts the bytes in use on the heap (every arena), which is where the native LSD,
the MSDeformAttn op (onnxruntime and OpenVINO) and their callers allocate. Each path runs in six windows
of hundreds or thousands of calls after a warm-up (``tests.support.heap.heap_growth``); a leak raises the
floor of every window (its lowest reading), the allocator's churn only single readings. The least rise of
the floor must stay below about one byte per call where only our C code runs (LSD, a valid op run) and
about ten where every call raises (a refused input: onnxruntime's error path through Python lifts single
readings by up to ±1 MB). A planted leak of 40 bytes per call, and one of 64 bytes per refusal, show.
(OpenVINO's own allocations through TBB's allocator are not glibc's and not seen; the extension's are.)
"""
from __future__ import annotations

import ctypes
from typing import Callable

import numpy as np
import onnxruntime as ort
import pytest

from custom_ops import lsd
from custom_ops import msda as custom_ops
from custom_ops.msda.graphs import msda_model
from runtime.errors import LineDetectorError
from runtime.pipeline.engines.choice import openvino_installed
from tests.support.heap import HEAP_MEASURED, heap_growth, refused
from tests.support.msda_cases import make_case
from tests.support.photos import photo

pytestmark = pytest.mark.skipif(not HEAP_MEASURED, reason="the heap is measured with glibc's mallinfo2 (glibc 2.33+)")


def test_the_heap_measure_sees_a_leak_of_forty_bytes():
    libc = ctypes.CDLL(None)
    libc.malloc.restype = ctypes.c_void_p
    kept: list[int] = []
    grown = heap_growth(lambda: kept.append(libc.malloc(40)), 1000, warmup=0)
    assert 40_000 <= grown <= 64_000                  # 40 bytes and the chunk header, each, in every window
    for p in kept:
        libc.free(ctypes.c_void_p(p))


def test_native_lsd_frees_what_it_allocates_on_every_path():
    gray = photo("camera")[:256, :256].astype(np.float64)
    assert len(lsd.detect(gray)) > 50
    assert heap_growth(lambda: lsd.detect(gray), 400) <= 256            # segments found and returned
    assert heap_growth(lambda: lsd.detect(np.zeros((64, 64))), 1000) <= 256      # none found
    with pytest.raises(LineDetectorError, match="ang_th"):
        lsd.detect(gray, ang_th=0.0)
    # The C entry point's own refusals (an argument the binding would not pass, a size too large) return
    # before allocating; checked for their codes, and that they stay so.
    lib, params = lsd._library(), lsd._Params(0.8, 0.6, 2.0, 22.5, 0.0, 0.7, 1024, 255.0)
    bad_params = lsd._Params(0.8, 0.6, 2.0, 0.0, 0.0, 0.7, 1024, 255.0)

    def c_call(width: int, height: int, p: lsd._Params, expected: int) -> Callable[[], None]:
        def call() -> None:
            out, count = ctypes.POINTER(ctypes.c_double)(), ctypes.c_int64()
            code = lib.lsd_detect(gray.ctypes.data, width, height, ctypes.byref(p), ctypes.byref(out),
                                  ctypes.byref(count))
            assert code == expected, lib.lsd_error_string(code)
        return call
    assert heap_growth(c_call(256, 256, bad_params, 1), 1000) <= 256         # LSD_INVALID_ARGUMENT
    assert heap_growth(c_call(1 << 40, 1 << 40, params, 3), 1000) <= 256     # LSD_TOO_LARGE


def _msda_session(model: bytes) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.log_severity_level = 4
    so.intra_op_num_threads = 2
    custom_ops.register(so)
    return ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])


def test_msda_op_runs_and_refusals_leave_nothing_behind(msda_library):
    inputs = make_case(2, 1, 5, 2, 4, [(4, 4), (2, 2)], 2)
    feed = {k: inputs[k] for k in ("value", "sampling_locations", "attention_weights")}
    dynamic = _msda_session(msda_model(2, 4, 2, 2, [(4, 4), (2, 2)]))
    assert heap_growth(lambda: dynamic.run(None, feed), 1000) <= 1024
    symbolic = _msda_session(msda_model(2, 4, 2, 2, None, symbolic=True))
    full = {**feed, "spatial_shapes": inputs["spatial_shapes"], "level_start_index": inputs["level_start_index"]}
    baked = _msda_session(msda_model(1, 1, 1, 1, [(4, 4)], starts=[-1]))     # a crafted table, as a file has it
    crafted = [
        (baked, {"value": np.ones((1, 16, 1, 1), np.float32),
                 "sampling_locations": np.full((1, 64, 1, 1, 1, 2), 0.5, np.float32),
                 "attention_weights": np.ones((1, 64, 1, 1, 1), np.float32)}, "does not fit in value's S = 16"),
        (symbolic, {**full, "value": np.zeros((1, 20, 3, 4), np.float32)}, "does not match value [1, 20, 3, 4]"),
        (symbolic, {**full, "level_start_index": np.array([0, 17], np.int64)}, "does not fit in value's S = 20"),
        (symbolic, {**full, "attention_weights": inputs["attention_weights"][..., :1].copy()},
         "must equal sampling_locations"),
    ]
    for session, bad, message in crafted:
        assert heap_growth(refused(lambda: session.run(None, bad), message), 3000) <= 32 * 1024, message
    # Through that path's churn the measure still sees a leak of 64 bytes per refusal (an OrtStatus and its
    # message are about that size).
    libc = ctypes.CDLL(None)
    libc.malloc.restype = ctypes.c_void_p
    kept: list[int] = []
    refuse = refused(lambda: symbolic.run(None, crafted[2][1]), crafted[2][2])
    assert heap_growth(lambda: (refuse(), kept.append(libc.malloc(64))), 3000) > 32 * 1024
    for p in kept:
        libc.free(ctypes.c_void_p(p))


@pytest.mark.skipif(not openvino_installed(), reason="openvino is not installed (pip install 'sofi-edge[openvino]')")
def test_openvino_extension_refusals_leave_nothing_behind(openvino_extension, tmp_path):
    import openvino as ov

    inputs = make_case(2, 1, 5, 2, 4, [(4, 4), (2, 2)], 2)
    path = tmp_path / "msda.onnx"
    path.write_bytes(msda_model(2, 4, 2, 2, None, symbolic=True))
    core = ov.Core()
    core.add_extension(str(openvino_extension))
    compiled = core.compile_model(core.read_model(str(path)), "CPU",
                                  {"INFERENCE_NUM_THREADS": 2, "INFERENCE_PRECISION_HINT": "f32"})
    request = compiled.create_infer_request()

    def infer(feed: dict) -> Callable[[], None]:
        def call() -> None:
            for port in compiled.inputs:
                request.set_tensor(port, ov.Tensor(np.ascontiguousarray(feed[port.get_any_name()])))
            request.start_async()                     # as the engine runs it (a synchronous infer() on one
            request.wait()                            # thread can drop a custom op's exception)
        return call
    assert heap_growth(infer(inputs), 500) <= 1024
    bad = {**inputs, "level_start_index": np.array([0, 17], np.int64)}
    assert heap_growth(refused(infer(bad), "does not fit in value's S = 20"), 2000) <= 8 * 1024
