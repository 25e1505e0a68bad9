"""Opening models: metadata, providers, threads, the custom-op library and clear errors."""
from __future__ import annotations


import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import numpy_helper

from runtime.errors import CustomOpLibraryError, ModelLoadError, ModelMetadataError, ProviderError
from runtime.pipeline.session import CPU, CUDA, disabled_optimizers, open_model, read_spec, resolve_providers

from tests.support.runtime_models import toy_model

from benchmarks.bench_fusions import optimized_op_types, residual_norm_model, session


def test_spec_is_read_from_the_session(tmp_path):
    model = open_model(toy_model(tmp_path / "m.onnx", "sofi"), threads=1)
    assert model.spec.arch == "sofi" and model.spec.inputs == ("image", "lines", "line_mask", "segs")
    assert model.providers[-1] == CPU and model.batch_size is None
    assert read_spec(model.path) == model.spec
    out = model.run({"image": np.zeros((2, 3, 512, 512), np.float32), "lines": np.zeros((2, 512, 3), np.float32),
                     "line_mask": np.ones((2, 512, 1), np.float32), "segs": np.zeros((2, 512, 4), np.float32),
                     "unused": np.zeros(1)})
    assert out["pred_zvp"].shape == (2, 3) and out["pred_line_class_logits"].shape == (2, 512, 3)


def test_fixed_batch_is_reported(tmp_path):
    assert open_model(toy_model(tmp_path / "m.onnx", batch=1)).batch_size == 1


def test_model_without_metadata(tmp_path):
    path = toy_model(tmp_path / "plain.onnx", metadata=False)
    with pytest.raises(ModelMetadataError, match="sofi-edge export"):
        open_model(path)


def test_missing_and_corrupt_model_files(tmp_path):
    with pytest.raises(ModelLoadError, match="not found"):
        open_model(tmp_path / "nope.onnx")
    (tmp_path / "bad.onnx").write_bytes(b"definitely not protobuf")
    with pytest.raises(ModelLoadError, match="cannot load"):
        open_model(tmp_path / "bad.onnx")


def test_custom_node_without_library(tmp_path):
    path = toy_model(tmp_path / "custom.onnx", "sofi", custom_node=True)
    with pytest.raises(CustomOpLibraryError) as info:
        open_model(path, custom_ops=None)
    message = str(info.value)
    assert "sofi_edge:MSDeformAttn" in message and "python -m custom_ops.build" in message
    assert "grid_sample" in message
    with pytest.raises(CustomOpLibraryError, match="cannot load the custom-op library"):
        open_model(path, custom_ops=tmp_path / "libmissing.so")


def test_providers():
    available = ort.get_available_providers()
    assert resolve_providers("cpu") == [CPU]
    assert resolve_providers(None) == resolve_providers("auto") == ([CUDA, CPU] if CUDA in available else [CPU])
    assert resolve_providers([CPU]) == [CPU]
    if CUDA in available:
        assert resolve_providers("cuda") == [CUDA, CPU]
    else:
        with pytest.raises(ProviderError, match="onnxruntime-gpu"):
            resolve_providers("cuda")
    with pytest.raises(ProviderError, match="unknown provider"):
        resolve_providers("tpu")



def test_explicit_provider_lists_are_checked_and_never_silently_run_elsewhere(tmp_path):
    from runtime import Calibrator

    path = toy_model(tmp_path / "m.onnx", "ctrlc")
    # A typo was onnxruntime's "Unknown Provider Type", reported as a broken model file.
    with pytest.raises(ProviderError, match=r"unknown onnxruntime provider\(s\) \['CUDAExecutinProvider'\]"):
        open_model(path, providers=["CUDAExecutinProvider"])
    # A provider this build lacks (DirectML exists on Windows only) ran on the CPU after a UserWarning.
    with pytest.raises(ProviderError, match=r"\['DmlExecutionProvider'\] were requested but this onnxruntime"):
        open_model(path, providers=[("DmlExecutionProvider", {}), CPU])
    for entry in (3, [CPU, {}]):                     # onnxruntime takes (name, options) as a tuple only
        with pytest.raises(ProviderError, match=r"a provider is a name or a \(name, options dict\) tuple"):
            resolve_providers([entry])
    assert open_model(path, providers=[(CPU, {})]).providers == [CPU]
    # A CPU-only list of names is what the OpenVINO engine runs too ("auto" chose onnxruntime, saying OpenVINO
    # refused it); one that gives onnxruntime options names onnxruntime, and auto keeps it there.
    for providers in ([CPU], ((CPU, {}),)):
        cal = Calibrator(path, providers=providers, threads=1)
        assert cal.engine == "openvino", cal.engine_reason
        assert Calibrator(path, providers=providers, threads=1, engine="openvino").engine == "openvino"
    options = [(CPU, {"arena_extend_strategy": "kSameAsRequested"})]
    cal = Calibrator(path, providers=options, threads=1)
    assert cal.engine == "onnxruntime" and "without onnxruntime's provider options" in cal.engine_reason


def test_a_relative_custom_op_library_path_is_the_file_in_the_current_folder(tmp_path, monkeypatch, msda_library):
    # Path("./lib.so") is "lib.so", which dlopen looked up on the system's library path instead.
    import shutil

    path = toy_model(tmp_path / "m.onnx", "sofi")
    (tmp_path / "libs").mkdir()
    shutil.copy(msda_library, tmp_path / "libs" / "libsofi_edge_msda.so")
    monkeypatch.chdir(tmp_path / "libs")
    assert open_model(path, custom_ops="./libsofi_edge_msda.so", threads=1).spec.arch == "sofi"   # registered
    monkeypatch.chdir(tmp_path)
    with pytest.raises(CustomOpLibraryError, match=str(tmp_path / "libsofi_edge_msda.so")):
        open_model(path, custom_ops="./libsofi_edge_msda.so")
    # A bare file name is still left to the system's library search (not taken from the current folder).
    monkeypatch.chdir(tmp_path / "libs")
    with pytest.raises(CustomOpLibraryError, match=r"library libsofi_edge_msda\.so: .*cannot open shared object"):
        open_model(path, custom_ops="libsofi_edge_msda.so")

def test_read_spec_of_a_custom_node_model_without_library(tmp_path, monkeypatch):
    # Metadata needs no kernels: without the library, read_spec reads the file's protobuf itself.
    path = toy_model(tmp_path / "custom.onnx", "sofi", custom_node=True)
    monkeypatch.setenv("SOFI_EDGE_CACHE", str(tmp_path / "empty_cache"))
    spec = read_spec(path)
    assert spec.arch == "sofi" and spec.msda == "custom" and spec.needs_custom_op


def test_cpu_sessions_leave_out_the_slow_skip_layer_norm_fusion():
    """The disabled name is one this onnxruntime knows: without it the residual Add + LayerNorm is fused."""
    assert disabled_optimizers([CPU]) == ["SkipLayerNormFusion"]
    assert disabled_optimizers([CUDA, CPU]) == []             # CUDA's fused kernel is the fast one
    assert disabled_optimizers([(CUDA, {"device_id": 0}), CPU]) == []
    model = residual_norm_model(16)
    assert optimized_op_types(model, []) == ["SkipLayerNormalization"]
    assert optimized_op_types(model, disabled_optimizers([CPU])) == ["Add", "LayerNormalization"]
    rng = np.random.default_rng(0)
    feed = {k: rng.standard_normal((2, 7, 16)).astype(np.float32) for k in ("x", "skip")}
    fused, unfused = (session(model, 1, d).run(None, feed)[0] for d in ([], disabled_optimizers([CPU])))
    gain, bias = (numpy_helper.to_array(t) for t in onnx.load_from_string(model).graph.initializer)
    x = (feed["x"] + feed["skip"]).astype(np.float64)
    by_hand = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + 1e-5) * gain + bias
    assert np.abs(unfused - by_hand).max() <= 1e-5 and np.abs(fused - by_hand).max() <= 1e-5
