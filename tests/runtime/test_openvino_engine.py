"""The OpenVINO engine and the MSDeformAttn OpenVINO extension (issue 16).

The op runs in a real OpenVINO CPU compile through the built extension and is
compared with the numpy reference and with the onnxruntime op; the engine runs the
small real models of runtime_models.toy_model beside onnxruntime. Skipped only
where openvino is not installed (CI installs the extra).
"""
from __future__ import annotations

import json
import sys

import numpy as np
import onnxruntime as ort
import pytest

from custom_ops.msda.graphs import level_table, msda_model
from custom_ops.msda.reference import ms_deform_attn
from runtime import Calibrator
from runtime.pipeline.engines import open_engine
from runtime.pipeline.engines.choice import openvino_installed
from runtime.errors import CustomOpLibraryError, EngineError, ModelMetadataError, PrecisionError

from tests.support.msda_cases import CASES, TOL, make_case, run_op
from tests.support.photos import photo
from tests.support.runtime_models import perfect_outputs, toy_model

pytestmark = pytest.mark.skipif(not openvino_installed(),
                                reason="openvino is not installed (pip install 'sofi-edge[openvino]')")
CAMERA = {k: v[0] for k, v in perfect_outputs("sofi", 4.0, -7.0, 450.0, 640, 640).items()
          if k in ("pred_zvp", "pred_fovy", "pred_hl")}


@pytest.fixture(scope="session")
def ov_extension(openvino_extension):
    return openvino_extension


def ov_op(inputs: dict, extension, tmp_path, threads: int = 1, baked_shapes=None, symbolic: bool = False,
          static: bool = False):
    """One MSDeformAttn node read by OpenVINO's ONNX frontend with the extension, compiled for the CPU."""
    import openvino as ov

    _, _, M, D = inputs["value"].shape
    _, _, _, L, P, _ = inputs["sampling_locations"].shape
    path = tmp_path / "msda.onnx"
    path.write_bytes(msda_model(M, D, L, P, baked_shapes, symbolic=symbolic))
    core = ov.Core()
    core.add_extension(str(extension))
    model = core.read_model(str(path))
    if static:                                 # fix every input shape, as a batch-1 deployment would
        model.reshape({p.get_any_name(): list(inputs[p.get_any_name()].shape) for p in model.inputs})
    compiled = core.compile_model(model, "CPU",
                                  {"INFERENCE_NUM_THREADS": threads, "INFERENCE_PRECISION_HINT": "f32"})
    request = compiled.create_infer_request()
    for p in compiled.inputs:
        request.set_tensor(p, ov.Tensor(np.ascontiguousarray(inputs[p.get_any_name()])))
    # Asynchronously, as the engine does: OpenVINO's synchronous infer() with one thread drops an
    # exception thrown by a custom op's evaluate (see OpenVINOEngine.run).
    request.start_async()
    request.wait()
    return np.array(request.get_output_tensor(0).data, copy=True)


@pytest.mark.parametrize("name", sorted(CASES))
def test_openvino_op_matches_reference_and_onnxruntime_op(name, ov_extension, msda_library, tmp_path):
    inputs = make_case(sum(map(ord, name)), *CASES[name])
    got = ov_op(inputs, ov_extension, tmp_path, threads=2)
    N, Lq, M, D = inputs["value"].shape[0], inputs["sampling_locations"].shape[1], *inputs["value"].shape[2:]
    assert got.shape == (N, Lq, M * D) and got.dtype == np.float32
    assert np.abs(got - ms_deform_attn(**inputs)).max() <= TOL
    # The same kernel code as the onnxruntime op: the same floats.
    assert np.array_equal(got, run_op(inputs, threads=2))


def test_openvino_op_threads_and_baked_level_table(ov_extension, tmp_path):
    shapes = [(16, 16), (8, 8)]
    inputs = make_case(11, 1, 300, 8, 32, shapes, 4)
    one = ov_op(inputs, ov_extension, tmp_path, threads=1)
    assert np.array_equal(one, ov_op(inputs, ov_extension, tmp_path, threads=2))
    # The level table as initializers, as in an export (OpenVINO may lower them to i32).
    baked = ov_op(inputs, ov_extension, tmp_path, threads=2, baked_shapes=shapes)
    assert np.array_equal(one, baked) and np.abs(one - ms_deform_attn(**inputs)).max() <= TOL


def test_openvino_op_empty_queries(ov_extension, tmp_path):
    inputs = make_case(1, 2, 4, 2, 8, [(4, 4)], 2)
    inputs["sampling_locations"] = inputs["sampling_locations"][:, :0]
    inputs["attention_weights"] = inputs["attention_weights"][:, :0]
    assert ov_op(inputs, ov_extension, tmp_path, symbolic=True).shape == (2, 0, 16)


def test_openvino_op_rejects_inconsistent_inputs_with_the_kernels_message(ov_extension, tmp_path):
    inputs = make_case(2, 1, 5, 2, 4, [(4, 4), (2, 2)], 2)
    bad = {**inputs, "level_start_index": np.array([0, 17], np.int64)}    # 17 + 4 > S = 20
    with pytest.raises(Exception, match="level 1 .* does not fit in value's S = 20"):
        ov_op(bad, ov_extension, tmp_path)
    bad = {**inputs, "level_start_index": np.array([0, -1], np.int64)}
    with pytest.raises(Exception, match="level 1 .* does not fit"):
        ov_op(bad, ov_extension, tmp_path)
    bad = {**inputs, "attention_weights": inputs["attention_weights"][..., :1].copy()}
    with pytest.raises(Exception, match=r"attention_weights \[1, 5, 2, 2, 1\] must equal sampling_locations"):
        ov_op(bad, ov_extension, tmp_path, symbolic=True)
    assert np.abs(ov_op(inputs, ov_extension, tmp_path, symbolic=True) - ms_deform_attn(**inputs)).max() <= TOL
    # A level table baked in as constants (as an export has it) is checked when the model compiles.
    with pytest.raises(Exception, match=r"level 1 \(H=2, W=2, start=20\) does not fit in value's S = 20"):
        ov_op({**inputs, "value": inputs["value"][:, :20]}, ov_extension, tmp_path,
              baked_shapes=[(5, 4), (2, 2)], static=True)


def test_toy_model_on_openvino_equals_onnxruntime(tmp_path):
    path = toy_model(tmp_path / "sofi.onnx", "sofi", camera=CAMERA)
    ov_engine = open_engine(path, "openvino", threads=1).engine
    ort_engine = open_engine(path, "onnxruntime", threads=1).engine
    assert (ov_engine.name, ort_engine.name) == ("openvino", "onnxruntime")
    assert ov_engine.spec == ort_engine.spec and ov_engine.precision == "f32"
    assert sorted(ov_engine.output_names) == sorted(ort_engine.output_names) and ov_engine.batch_size is None
    rng = np.random.default_rng(0)
    feeds = {"image": rng.standard_normal((2, 3, 512, 512), dtype=np.float32),
             "lines": rng.standard_normal((2, 512, 3), dtype=np.float32),
             "line_mask": np.ones((2, 512, 1), np.float32), "segs": np.zeros((2, 512, 4), np.float32)}
    a, b = ov_engine.run(feeds), ort_engine.run(feeds)
    assert set(a) == set(b)
    for key in a:
        np.testing.assert_allclose(a[key], b[key], rtol=0, atol=1e-6, err_msg=key)
    # Outputs are copies: the next call does not overwrite them.
    before = {k: v.copy() for k, v in a.items()}
    ov_engine.run({**feeds, "lines": -feeds["lines"]})
    assert all(np.array_equal(before[k], a[k]) for k in a)



def test_each_batch_size_runs_a_static_compile_until_the_dynamic_graph_takes_over(tmp_path):
    from runtime.pipeline.engines import openvino_engine as OVE

    assert OVE.MAX_STATIC_BATCHES == 3
    path = toy_model(tmp_path / "ctrlc.onnx", "ctrlc", camera=CAMERA)
    engine = open_engine(path, "openvino", threads=1).engine
    ort_engine = open_engine(path, "onnxruntime", threads=1).engine
    assert engine.batch_size is None                        # the file's batch axis stays dynamic ...
    assert list(engine._by_batch) == [1]                    # ... and batch 1 is compiled with it fixed
    assert engine.compiled.inputs[0].get_partial_shape()[0].get_length() == 1
    rng = np.random.default_rng(1)

    def feeds(n):
        return {"image": rng.standard_normal((n, 3, 512, 512), dtype=np.float32),
                "lines": rng.standard_normal((n, 512, 3), dtype=np.float32), "line_mask": np.ones((n, 512, 1), np.float32)}

    for n, keys in ((2, [1, 2]), (1, [2, 1]), (3, [2, 1, 3]), (4, [2, 1, 3, None]), (5, [2, 1, 3, None])):
        f = feeds(n)
        out, ref = engine.run(f), ort_engine.run(f)
        assert list(engine._by_batch) == keys, n
        for key in out:
            assert out[key].shape[0] == n
            np.testing.assert_allclose(out[key], ref[key], rtol=0, atol=1e-5, err_msg=f"{key} batch {n}")
    assert not engine.compiled.inputs[0].get_partial_shape()[0].is_static   # 4 and 5 share the dynamic graph
    with pytest.raises(EngineError, match="empty batch"):                    # and an empty batch takes no slot
        engine.run(feeds(0))
    assert list(engine._by_batch) == [2, 1, 3, None]


def test_calibrator_engines_agree_and_say_which_ran(tmp_path):
    path = toy_model(tmp_path / "ctrlc.onnx", "ctrlc", camera=CAMERA)
    img = photo("rocket")
    by_engine = {e: Calibrator(path, threads=1, engine=e) for e in ("openvino", "onnxruntime")}
    cals = {e: c.calibrate(img) for e, c in by_engine.items()}
    for key in ("pitch", "roll", "vfov"):
        assert getattr(cals["openvino"], key) == pytest.approx(getattr(cals["onnxruntime"], key), abs=1e-5)
    np.testing.assert_array_equal(cals["openvino"].line_class, cals["onnxruntime"].line_class)
    assert cals["openvino"].to_dict()["model"]["engine"] == "openvino"
    assert by_engine["openvino"].providers == ["openvino:CPU"]
    auto = Calibrator(path, threads=1)
    assert auto.engine == "openvino" and auto.engine_reason.startswith("auto: OpenVINO")
    assert auto.calibrate(img).to_dict()["model"]["engine"] == "openvino"


def test_cli_engine_flag(tmp_path, capsys):
    import cv2

    from runtime.cli.main import main

    path = toy_model(tmp_path / "mscc.onnx", "mscc", camera=CAMERA)
    image = tmp_path / "rocket.png"
    cv2.imwrite(str(image), photo("rocket"))
    for engine in ("openvino", "onnxruntime"):
        assert main(["calibrate", str(image), "--model", str(path), "--json", "--engine", engine]) == 0
        out, err = capsys.readouterr()
        assert json.loads(out)["model"]["engine"] == engine and f"engine {engine} (requested)" in err


def test_custom_node_without_the_extension_names_the_build_command(tmp_path):
    path = toy_model(tmp_path / "custom.onnx", "sofi", custom_node=True)
    with pytest.raises(CustomOpLibraryError, match=r"sofi_edge:MSDeformAttn.*python -m custom_ops\.build msda_openvino"):
        open_engine(path, "openvino", custom_ops=None)
    # auto then falls back to onnxruntime, whose own error names its library's build.
    with pytest.raises(CustomOpLibraryError, match=r"did not|is not registered.*python -m custom_ops\.build"):
        open_engine(path, "auto", providers="cpu", custom_ops=None)


def test_auto_falls_back_to_onnxruntime_and_says_why(tmp_path):
    plain = toy_model(tmp_path / "sofi.onnx", "sofi", camera=CAMERA)
    opened = open_engine(plain, "auto", providers="cpu", threads=1)
    assert opened.engine.name == "openvino" and "faster" in opened.reason
    with pytest.raises(EngineError, match="unknown engine"):
        open_engine(plain, "tensorrt")
    nometa = toy_model(tmp_path / "nometa.onnx", "sofi", metadata=False)
    with pytest.raises(ModelMetadataError):
        open_engine(nometa, "openvino")


def test_without_openvino_the_runtime_is_unchanged(tmp_path, monkeypatch):
    path = toy_model(tmp_path / "ctrlc.onnx", "ctrlc", camera=CAMERA)
    monkeypatch.setitem(sys.modules, "openvino", None)          # `import openvino` now fails
    assert not openvino_installed()
    with pytest.raises(EngineError, match=r"pip install 'sofi-edge\[openvino\]'"):
        open_engine(path, "openvino")
    opened = open_engine(path, "auto", threads=1)
    assert opened.engine.name == "onnxruntime" and "not installed" in opened.reason
    assert isinstance(opened.engine.session, ort.InferenceSession)


def test_bf16_is_what_the_cpu_runs_or_refused(tmp_path):
    from runtime.pipeline.engines.openvino_engine import cpu_precisions

    path = toy_model(tmp_path / "ctrlc.onnx", "ctrlc", camera=CAMERA)
    if "bf16" in cpu_precisions():
        engine = open_engine(path, "openvino", precision="bf16").engine
        assert engine.precision == "bf16"
        assert "bf16" in str(engine.compiled.get_property("INFERENCE_PRECISION_HINT")).replace("bfloat16", "bf16")
    else:
        with pytest.raises(PrecisionError, match="no native bf16"):
            open_engine(path, "openvino", precision="bf16")
    with pytest.raises(PrecisionError, match="not available on onnxruntime"):
        open_engine(path, "onnxruntime", precision="bf16")
    # f32 is asked for explicitly: on an AMX CPU OpenVINO's default would be bf16.
    assert open_engine(path, "openvino").engine.precision == "f32"


def test_build_without_openvino_skips_with_a_message(monkeypatch, capsys):
    from custom_ops import build

    monkeypatch.setitem(sys.modules, "openvino", None)
    with pytest.raises(build.OpenVINONotInstalled, match=r"sofi-edge\[openvino\]"):
        build.build_msda_openvino()
    built = build.build_all(cuda=False)
    assert "msda" in built and build.OPENVINO_LIB not in built
    assert "skipped msda_openvino: openvino is not installed" in capsys.readouterr().err
    with pytest.raises(build.CustomOpBuildError, match="openvino is not installed"):
        build.build_all(cuda=False, names=[build.OPENVINO_LIB])


def test_an_openvino_install_that_does_not_load_is_an_engine_error(tmp_path):
    # A package whose shared library is missing raises OSError on import: that was a traceback (exit 1).
    import os
    import subprocess

    import cv2

    from tests.support import REPO

    fake = tmp_path / "site" / "openvino"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise OSError('libopenvino.so.2550: cannot open shared object file')\n")
    model = toy_model(tmp_path / "ctrlc.onnx", "ctrlc", camera=CAMERA)
    image = tmp_path / "photo.png"
    assert cv2.imwrite(str(image), photo("rocket"))
    env = {**os.environ, "PYTHONPATH": f"{tmp_path / 'site'}{os.pathsep}{REPO}"}

    def calibrate(engine: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "runtime.cli", "calibrate", str(image), "--model", str(model),
                               "--engine", engine, "--json"], capture_output=True, text=True, cwd=REPO, env=env,
                              timeout=300)

    res = calibrate("openvino")
    assert res.returncode == 2 and res.stdout == "", res.stderr
    assert res.stderr.strip().splitlines() == [
        "sofi-edge calibrate: error: the openvino package is installed but does not load (libopenvino.so.2550: "
        "cannot open shared object file); reinstall it with `pip install 'sofi-edge[openvino]'`, or use --engine "
        "onnxruntime."]
    res = calibrate("auto")                              # auto goes on with onnxruntime, and says why
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["model"]["engine"] == "onnxruntime"
