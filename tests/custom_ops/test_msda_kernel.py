"""Native sofi_edge::MSDeformAttn kernel in onnxruntime (issue 4).

The op runs in a real onnxruntime session through the built library and is
compared with the numpy reference and with torch's grid_sample formulation.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from custom_ops import msda as custom_ops
from custom_ops.build import build_library, build_msda, nvcc_path
from custom_ops.msda.graphs import level_table, msda_model
from custom_ops.headers import REQUIRED_HEADERS, debian_archive, fetch_debian_headers, ort_include_dir
from custom_ops.msda.reference import ms_deform_attn
from runtime.errors import CustomOpBuildError, CustomOpLibraryError
from runtime.pipeline.session import open_session
from tests.support import REPO

from tests.support.msda_cases import CASES, TOL, make_case, run_op


@pytest.fixture(scope="session")
def msda_library() -> Path:
    """The cached build of the current sources (never a stale artefact)."""
    return build_msda()


def torch_grid_sample_msda(inputs: dict) -> np.ndarray:
    """The pure-PyTorch formulation (per-level F.grid_sample, zeros, align_corners=False)."""
    torch = pytest.importorskip("torch", reason="compares with PyTorch's grid_sample: pip install -e '.[export,test]'")
    F = torch.nn.functional
    value = torch.from_numpy(inputs["value"])
    grids = 2 * torch.from_numpy(inputs["sampling_locations"]) - 1
    attn = torch.from_numpy(inputs["attention_weights"])
    N, _, M, D = value.shape
    _, Lq, _, L, P, _ = grids.shape
    samples = []
    for level, ((H, W), start) in enumerate(zip(inputs["spatial_shapes"], inputs["level_start_index"])):
        v = value[:, start:start + H * W].flatten(2).transpose(1, 2).reshape(N * M, D, int(H), int(W))
        g = grids[:, :, :, level].transpose(1, 2).flatten(0, 1)                  # [N*M, Lq, P, 2]
        samples.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False))
    a = attn.transpose(1, 2).reshape(N * M, 1, Lq, L * P)
    out = (torch.stack(samples, dim=-2).flatten(-2) * a).sum(-1).view(N, M * D, Lq)
    return out.transpose(1, 2).numpy()


@pytest.mark.parametrize("name", sorted(CASES))
def test_kernel_matches_numpy_reference(name, msda_library):
    inputs = make_case(sum(map(ord, name)), *CASES[name])
    got = run_op(inputs)
    want = ms_deform_attn(**inputs)
    N, Lq, M, D = inputs["value"].shape[0], inputs["sampling_locations"].shape[1], *inputs["value"].shape[2:]
    assert got.shape == (N, Lq, M * D) and got.dtype == np.float32
    assert np.abs(got - want).max() <= TOL
    assert np.abs(want).max() > 0.1  # the case really samples values


@pytest.mark.parametrize("name", sorted(CASES))
def test_kernel_matches_torch_grid_sample(name, msda_library):
    inputs = make_case(7 + sum(map(ord, name)), *CASES[name])
    got = run_op(inputs, threads=2)
    want = torch_grid_sample_msda(inputs)
    assert np.abs(got - want).max() <= TOL


def test_reference_matches_torch_grid_sample():
    inputs = make_case(3, *CASES["batch3_nonsquare"])
    assert np.abs(ms_deform_attn(**inputs) - torch_grid_sample_msda(inputs)).max() <= TOL


def test_exact_borders_and_outside_points(msda_library):
    # One level with H=3, W=4 and value 1 + h·W + w, one point per query.
    value = (1.0 + np.arange(12, dtype=np.float32)).reshape(1, 12, 1, 1)
    table, starts = level_table([(3, 4)])
    points = [  # (x, y) -> expected sample
        ((0.0, 0.0), 1 / 4),                     # map corner: pixel (0, 0) with weight 1/4
        ((1.0, 1.0), 12 / 4),                    # opposite corner: pixel (2, 3) with 1/4
        ((0.5 / 4, 0.5 / 3), 1.0),               # first pixel centre
        ((3.5 / 4, 2.5 / 3), 12.0),              # last pixel centre
        ((-0.5 / 4, 0.5 / 3), 0.0),              # x pixel coordinate exactly -1
        ((1 + 0.5 / 4, 0.5 / 3), 0.0),           # x exactly W
        ((0.5 / 4, -0.5 / 3), 0.0),              # y exactly -1
        ((0.5 / 4, 1 + 0.5 / 3), 0.0),           # y exactly H
        ((2.0 / 4, 1.5 / 3), (6 + 7) / 2),       # halfway between pixels (1, 1) and (1, 2)
        ((-5.0, 0.5), 0.0), ((7.0, 0.5), 0.0),   # far outside
        ((np.nan, 0.5), 0.0),                    # NaN samples nothing
    ]
    loc = np.array([p for p, _ in points], np.float32).reshape(1, -1, 1, 1, 1, 2)
    want = np.array([w for _, w in points], np.float32)
    attn = np.ones((1, len(points), 1, 1, 1), np.float32)
    inputs = {"value": value, "spatial_shapes": table, "level_start_index": starts,
              "sampling_locations": loc, "attention_weights": attn}
    np.testing.assert_allclose(run_op(inputs)[0, :, 0], want, atol=TOL)
    np.testing.assert_allclose(ms_deform_attn(**inputs)[0, :, 0], want, atol=TOL)
    finite = {**inputs, "sampling_locations": np.nan_to_num(loc, nan=9.0)}
    np.testing.assert_allclose(torch_grid_sample_msda(finite)[0, :, 0], want, atol=TOL)


def test_one_and_two_threads_identical(msda_library):
    for shape in [(1, 300, 8, 32, [(16, 16), (8, 8)], 4), (2, 200, 3, 7, [(9, 5), (4, 3)], 3)]:
        inputs = make_case(11, *shape)
        one, two = run_op(inputs, threads=1), run_op(inputs, threads=2)
        assert np.array_equal(one, two)
        assert np.abs(one - ms_deform_attn(**inputs)).max() <= TOL


def test_level_table_as_initializers(msda_library):
    shapes = [(6, 5), (3, 3)]
    inputs = make_case(5, 2, 21, 2, 8, shapes, 3)
    assert np.abs(run_op(inputs, baked_shapes=shapes) - ms_deform_attn(**inputs)).max() <= TOL


def test_empty_queries_give_empty_output(msda_library):
    inputs = make_case(1, 2, 4, 2, 8, [(4, 4)], 2)
    inputs["sampling_locations"] = inputs["sampling_locations"][:, :0]
    inputs["attention_weights"] = inputs["attention_weights"][:, :0]
    assert run_op(inputs).shape == (2, 0, 16)


def test_inconsistent_inputs_raise_clear_errors(msda_library):
    inputs = make_case(2, 1, 5, 2, 4, [(4, 4), (2, 2)], 2)
    bad = {**inputs, "level_start_index": np.array([0, 17], np.int64)}    # 17 + 4 > S = 20
    with pytest.raises(Exception, match="level 1 .* does not fit in value's S = 20"):
        run_op(bad)
    bad = {**inputs, "attention_weights": inputs["attention_weights"][..., :1].copy()}
    with pytest.raises(Exception, match=r"attention_weights \[1, 5, 2, 2, 1\] must equal sampling_locations"):
        run_op(bad, symbolic=True)
    bad = {**inputs, "value": np.zeros((1, 20, 3, 4), np.float32)}
    with pytest.raises(Exception, match=r"does not match value \[1, 20, 3, 4\]"):
        run_op(bad, symbolic=True)
    assert np.abs(run_op(inputs, symbolic=True) - ms_deform_attn(**inputs)).max() <= TOL


def test_missing_library_error_names_build_command(msda_library, tmp_path, monkeypatch):
    monkeypatch.setenv("SOFI_EDGE_CACHE", str(tmp_path))      # an empty cache: nothing built there
    with pytest.raises(CustomOpLibraryError, match=r"python -m custom_ops\.build"):
        custom_ops.library_path()
    with pytest.raises(CustomOpLibraryError, match=r"uses the custom node sofi_edge:MSDeformAttn.*python -m custom_ops\.build"):
        open_session(msda_model(2, 4, 1, 1))
    monkeypatch.delenv("SOFI_EDGE_CACHE")
    assert open_session(msda_model(2, 4, 1, 1)).get_outputs()[0].name == "output"


def test_importing_custom_ops_does_not_import_torch():
    code = ("import sys, custom_ops, custom_ops.build, custom_ops.msda.reference, custom_ops.headers;"
            "assert 'torch' not in sys.modules and 'onnxruntime' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True)


def test_build_library_is_generic_and_cached(tmp_path):
    src = tmp_path / "add.cc"
    src.write_text('extern "C" int sofi_add(int a, int b) { return a + b; }\n')
    out = tmp_path / "out"
    first = build_library("toy", [src], ort_headers=False, out_dir=out)
    stamp = first.stat().st_mtime_ns
    assert build_library("toy", [src], ort_headers=False, out_dir=out) == first
    assert first.stat().st_mtime_ns == stamp                     # unchanged sources: no rebuild
    src.write_text('extern "C" int sofi_add(int a, int b) { return a + b + 1; }\n')
    import ctypes
    lib = ctypes.CDLL(str(build_library("toy", [src], ort_headers=False, out_dir=out)))
    assert lib.sofi_add(2, 3) == 6                               # changed sources: rebuilt
    src.write_text("this is not C++\n")
    with pytest.raises(CustomOpBuildError, match="building library `toy` failed"):
        build_library("toy", [src], ort_headers=False, out_dir=out)


def test_python_m_custom_ops_build_reports_libraries(msda_library):
    proc = subprocess.run([sys.executable, "-m", "custom_ops.build", "msda"], cwd=REPO,
                          capture_output=True, text=True, check=True)
    assert proc.stdout.strip() == f"msda: {msda_library}"
    proc = subprocess.run([sys.executable, "-m", "custom_ops.build", "nosuchlib"], cwd=REPO,
                          capture_output=True, text=True)
    assert proc.returncode == 1 and "no sources for library nosuchlib" in proc.stderr


def test_include_dir_from_environment(msda_library, tmp_path, monkeypatch):
    real = ort_include_dir()
    assert all((real / h).is_file() for h in REQUIRED_HEADERS)
    monkeypatch.setenv("ONNXRUNTIME_INCLUDE_DIR", str(real))
    assert ort_include_dir() == real
    monkeypatch.setenv("ONNXRUNTIME_INCLUDE_DIR", str(tmp_path))
    with pytest.raises(CustomOpBuildError, match="ONNXRUNTIME_INCLUDE_DIR"):
        ort_include_dir()


def _apt_state() -> dict[str, bytes | list[str]]:
    """The system's APT sources and package-list names, to check they are left alone."""
    state: dict[str, bytes | list[str]] = {}
    for path in sorted(Path("/etc/apt").rglob("*")):
        if path.is_file():
            state[str(path)] = path.read_bytes()
    lists = Path("/var/lib/apt/lists")
    state["lists"] = sorted(p.name for p in lists.iterdir()) if lists.is_dir() else []
    return state


@pytest.mark.skipif(shutil.which("apt-get") is None, reason="no apt-get: headers come from ONNXRUNTIME_INCLUDE_DIR")
def test_fetch_debian_headers_leaves_system_apt_alone(tmp_path):
    before = _apt_state()
    folder = fetch_debian_headers(tmp_path / "headers")
    assert folder == tmp_path / "headers" / "onnxruntime"
    assert all((folder / h).is_file() for h in REQUIRED_HEADERS)
    assert "#define ORT_API_VERSION" in (folder / "onnxruntime_c_api.h").read_text()
    assert _apt_state() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["headers"]   # temporary files are gone


def test_debian_archive_from_apt_sources(tmp_path):
    (tmp_path / "sources.list.d").mkdir()
    (tmp_path / "sources.list.d" / "debian.sources").write_text(
        "Types: deb\nURIs: http://mirror.example/debian-security\nSuites: bookworm-security\n"
        "Components: main\nSigned-By: /k/security.gpg\n\n"
        "Types: deb\nURIs: http://mirror.example/debian/\nSuites: bookworm\nComponents: main\n"
        "Signed-By: /k/archive.gpg\n")
    assert debian_archive(tmp_path) == ("http://mirror.example/debian", Path("/k/archive.gpg"))
    (tmp_path / "sources.list").write_text("# comment\ndeb [arch=amd64 signed-by=/k/one.gpg] "
                                           "http://one.example/debian bookworm main\n")
    assert debian_archive(tmp_path) == ("http://one.example/debian", Path("/k/one.gpg"))
    assert debian_archive(tmp_path / "absent")[0] == "http://deb.debian.org/debian"


@pytest.mark.gpu
@pytest.mark.skipif(nvcc_path() is None, reason="no nvcc: the CUDA kernel cannot be compiled here")
def test_cuda_variant_compiles_and_loads_for_cpu(tmp_path):
    # No GPU here: this checks that kernel_cuda.cu compiles and links, and that the
    # library with both registrations still serves the CPU execution provider.
    path = build_msda(out_dir=tmp_path, cuda=True)
    inputs = make_case(4, 1, 9, 2, 8, [(4, 3)], 2)
    so = ort.SessionOptions()
    so.register_custom_ops_library(str(path))
    sess = ort.InferenceSession(msda_model(2, 8, 1, 2), so, providers=["CPUExecutionProvider"])
    assert np.abs(sess.run(None, inputs)[0] - ms_deform_attn(**inputs)).max() <= TOL


# --------------------------------------------------------------------------- crafted files (issue 13)
INT64_MAX = 2**63 - 1

# Level tables a crafted .onnx can carry as initializers: (shapes, starts, S of value). Each
# product or sum on them wraps in int64 (H*W = 2^64 -> 0, 2^64 -> 0, start + 64 < 0), or is
# negative, or simply lies past S; the op must refuse every one of them.
CRAFTED_TABLES = {
    "hw_2^32_squared_wraps_to_0": ([(2**32, 2**32)], None, 16),
    "hw_2^62_times_4_wraps": ([(2**62, 4)], None, 16),
    "start_int64_max_minus_63": ([(1, 64)], [INT64_MAX - 63], 64),
    "start_int64_max": ([(1, 1)], [INT64_MAX], 64),
    "negative_h": ([(-4, 4)], None, 16),
    "negative_w": ([(4, -4)], None, 16),
    "negative_start": ([(4, 4)], [-1], 16),
    "second_level_wraps": ([(4, 4), (2**33, 2**31)], [0, 16], 32),
    "one_past_s": ([(4, 4)], [1], 16),
}


def _crafted_feed(S: int, Lq: int = 64, L: int = 1) -> dict:
    return {"value": np.ones((1, S, 1, 1), np.float32),
            "sampling_locations": np.full((1, Lq, 1, L, 1, 2), 0.5, np.float32),
            "attention_weights": np.ones((1, Lq, 1, L, 1), np.float32)}


def _session(model: bytes) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.log_severity_level = 4
    custom_ops.register(so)
    return ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("name", sorted(CRAFTED_TABLES))
def test_crafted_level_tables_baked_as_initializers_are_refused(name, msda_library):
    shapes, starts, S = CRAFTED_TABLES[name]
    sess = _session(msda_model(1, 1, len(shapes), 1, shapes, starts=starts))
    bad_level = 1 if name == "second_level_wraps" else 0
    with pytest.raises(Exception, match=rf"INVALID_ARGUMENT.*MSDeformAttn: level {bad_level} .*does not fit in "
                                        rf"value's S = {S}"):
        sess.run(None, _crafted_feed(S, L=len(shapes)))


def test_largest_fitting_level_table_still_runs(msda_library):
    # The bounds are exact: a level ending on S's last row is valid, sampled like any other.
    shapes, starts = [(4, 4), (1, 1)], [0, 15]          # level 1 overlaps level 0's last pixel
    inputs = make_case(9, 1, 6, 1, 2, [(4, 4), (1, 1)], 2)
    inputs["level_start_index"] = np.array(starts, np.int64)
    got = _session(msda_model(1, 2, 2, 2, shapes, starts=starts)).run(None, {
        k: inputs[k] for k in ("value", "sampling_locations", "attention_weights")})[0]
    assert np.abs(got - ms_deform_attn(**inputs)).max() <= TOL


def _crafted_graph(table: np.ndarray, starts: np.ndarray, n_inputs: int = 5, omit: int | None = None,
                   outputs: tuple[str, ...] = ("output",)) -> bytes:
    """One MSDeformAttn node with exactly these initializers (any shape) and undeclared input shapes; ``omit``
    leaves that input out (""), ``outputs`` are the node's (the graph's output is an Identity of value
    when the node gives none)."""
    from onnx import TensorProto, helper, numpy_helper

    from runtime.constants import DEFAULT_OPSET, MSDA_DOMAIN, MSDA_OP

    f = TensorProto.FLOAT
    # No declared shapes at all (not even ranks): onnxruntime then leaves every check to the op.
    inputs = [helper.make_tensor_value_info(name, f, None)
              for name in ("value", "sampling_locations", "attention_weights")]
    inits = [numpy_helper.from_array(np.asarray(table, np.int64), "spatial_shapes"),
             numpy_helper.from_array(np.asarray(starts, np.int64), "level_start_index")]
    names = ["value", "spatial_shapes", "level_start_index", "sampling_locations", "attention_weights"][:n_inputs]
    if omit is not None:
        names[omit] = ""
    nodes = [helper.make_node(MSDA_OP, names, list(outputs), domain=MSDA_DOMAIN)]
    out = "output"
    if "output" not in outputs:
        nodes.append(helper.make_node("Identity", ["value"], ["copy"]))
        out = "copy"
    graph = helper.make_graph(nodes, "crafted", inputs, [helper.make_tensor_value_info(out, f, None)],
                              initializer=inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", DEFAULT_OPSET),
                                                   helper.make_opsetid(MSDA_DOMAIN, 1)]).SerializeToString()


@pytest.mark.parametrize("table, starts, feed, message", [
    (np.array([4, 4]), np.array([0]), {}, r"spatial_shapes must be \[L, 2\], got \[2\]"),
    (np.array([[4, 4, 1]]), np.array([0]), {}, r"spatial_shapes must be \[L, 2\], got \[1, 3\]"),
    (np.array([[4, 4]]), np.array([0, 0]), {}, r"level_start_index must be \[L\] with L = 1, got \[2\]"),
    (np.array([[4, 4]]), np.array([[0]]), {}, r"level_start_index must be \[L\] with L = 1, got \[1, 1\]"),
    (np.array([[4, 4], [2, 2]]), np.array([0, 16]), {}, r"sampling_locations .* does not match value .* in N, M or L"),
    (np.array([[4, 4]]), np.array([0]), {"value": np.ones((16, 1, 1), np.float32)},
     r"value must be \[N, S, M, D\], got \[16, 1, 1\]"),
    (np.array([[4, 4]]), np.array([0]), {"sampling_locations": np.ones((1, 3, 1, 1, 1, 3), np.float32)},
     r"sampling_locations must be \[N, Lq, M, L, P, 2\], got \[1, 3, 1, 1, 1, 3\]"),
    (np.array([[4, 4]]), np.array([0]), {"attention_weights": np.ones((1, 3, 1, 1), np.float32)},
     r"attention_weights must be \[N, Lq, M, L, P\], got \[1, 3, 1, 1\]"),
    (np.array([[4, 4]]), np.array([0]), {"value": np.ones((1, 16, 1, 4097), np.float32)},
     r"channels per head D = 4097 exceeds the supported 4096"),
])
def test_crafted_shape_mismatches_are_refused(table, starts, feed, message, msda_library):
    sess = _session(_crafted_graph(table, starts))
    base = {"value": np.ones((1, 16, 1, 1), np.float32),
            "sampling_locations": np.full((1, 3, 1, 1, 1, 2), 0.5, np.float32),
            "attention_weights": np.ones((1, 3, 1, 1, 1), np.float32)}
    with pytest.raises(Exception, match="INVALID_ARGUMENT.*MSDeformAttn: " + message):
        sess.run(None, base | feed)


def test_zero_sized_axis_cannot_make_the_output_size_overflow(msda_library):
    # With L = 0 sampling_locations holds no element whatever Lq is; an output [1, 2^59, 4]
    # has 2^61 elements, 2^63 bytes: the op refuses it before allocating anything.
    sess = _session(_crafted_graph(np.zeros((0, 2)), np.zeros(0)))
    feed = {"value": np.ones((1, 16, 1, 4), np.float32),
            "sampling_locations": np.zeros((1, 2**59, 1, 0, 1, 2), np.float32),
            "attention_weights": np.zeros((1, 2**59, 1, 0, 1), np.float32)}
    with pytest.raises(Exception, match="MSDeformAttn: sizes too large"):
        sess.run(None, feed)
    # No level at all with a sane Lq is valid: nothing to sample, zeros.
    feed = {k: v[:, :5] if k != "value" else v for k, v in feed.items()}
    assert np.array_equal(sess.run(None, feed)[0], np.zeros((1, 5, 4), np.float32))


@pytest.mark.parametrize("n_inputs", [0, 3, 4])
def test_node_with_too_few_inputs_is_refused_at_load(n_inputs, msda_library):
    # All five inputs required: onnxruntime's schema check refuses the node (the op's own shape
    # inference refused it before that, and still would).
    with pytest.raises(Exception, match=rf"MSDeformAttn:1\) has input size {n_inputs} not in range \[min=5, max=5\]"):
        _session(_crafted_graph(np.array([[4, 4]]), np.array([0]), n_inputs=n_inputs))


@pytest.mark.parametrize("omit, outputs", [(0, ("output",)), (1, ("output",)), (2, ("output",)), (3, ("output",)),
                                           (4, ("output",)), (None, ()), (None, ("",))])
def test_node_with_an_input_or_output_left_out_is_refused_at_load(omit, outputs, msda_library):
    # The op's inputs and output are all required: such a node loaded, and its first run read a null tensor
    # (a segfault).
    with pytest.raises(ort.capi.onnxruntime_pybind11_state.InvalidGraph,
                       match=r"is marked single but has an empty string|output size 0 not in range \[min=1"):
        _session(_crafted_graph(np.array([[4, 4]]), np.array([0]), omit=omit, outputs=outputs))


def test_sanitize_mode_builds_instrumented_libraries_into_their_own_folder(tmp_path, monkeypatch):
    from custom_ops.paths import build_dir

    monkeypatch.delenv("SOFI_EDGE_SANITIZE", raising=False)       # tests/sanitize/run.sh sets it
    monkeypatch.setenv("SOFI_EDGE_CACHE", str(tmp_path))
    assert build_dir() == tmp_path / "build"
    monkeypatch.setenv("SOFI_EDGE_SANITIZE", "1")
    assert build_dir() == tmp_path / "build-sanitize"
    src = tmp_path / "add.cc"
    src.write_text('extern "C" int sofi_add(int a, int b) { return a + b; }\n')
    lib = build_library("toy", [src], ort_headers=False)
    assert lib.parent == tmp_path / "build-sanitize"
    assert b"libasan.so" in lib.read_bytes() and b"libubsan.so" in lib.read_bytes()    # linked against both
    monkeypatch.delenv("SOFI_EDGE_SANITIZE")
    plain = build_library("toy", [src], ort_headers=False)
    assert plain.parent == tmp_path / "build" and b"libasan.so" not in plain.read_bytes()
