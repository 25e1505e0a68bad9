"""``sofi-edge bench`` and its helpers (issue 6): FLOP counting, timing statistics, profiles, the report.

The command itself runs once on CTRL-C with tiny iteration counts (no timing is
asserted, only that every part ran and wrote well-formed output); a second run,
in a subprocess where torch cannot be imported, reuses the cached export and
leaves out the PyTorch column.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from tests.support import REPO

from benchmarks.common import Budget, Stats, measure_interleaved  # noqa: E402
from benchmarks.flops import count_flops  # noqa: E402
from benchmarks.profile import summarise_trace  # noqa: E402
from benchmarks.report import chart, markdown  # noqa: E402
from runtime.cli import main as cli  # noqa: E402
from runtime.constants import MSDA_DOMAIN, MSDA_OP  # noqa: E402
from runtime.errors import SofiEdgeError  # noqa: E402
from runtime.pipeline.engines.choice import openvino_installed  # noqa: E402

TINY = ["--runs", "1", "--warmup", "0", "--min-time", "0", "--batches", "1", "--threads", "1"]


def _init(name: str, shape: tuple[int, ...]) -> onnx.TensorProto:
    return numpy_helper.from_array(np.zeros(shape, np.float32), name)


def test_flops_of_each_counted_op_at_two_batch_sizes(tmp_path):
    """Conv, 3-D MatMul, Gemm, GridSample and MSDeformAttn, with a dynamic batch fixed at count time."""
    nodes = [
        helper.make_node("Conv", ["x", "w"], ["c"], strides=[2, 2], pads=[1, 1, 1, 1], group=2),   # [B,8,16,16]
        helper.make_node("Reshape", ["c", "flat"], ["seq"]),                                         # [B,256,8]
        helper.make_node("MatMul", ["seq", "m"], ["mm"]),                                            # [B,256,32]
        helper.make_node("GridSample", ["c", "grid"], ["gs"]),                                       # [B,8,5,7]
        helper.make_node("Reshape", ["gs", "two_d"], ["g2"]),                                        # [B*8,35]
        helper.make_node("Gemm", ["g2", "gw"], ["gemm"], transB=1),                                  # [B*8,3]
        helper.make_node(MSDA_OP, ["value", "shapes", "starts", "loc", "attn"], ["msda"], domain=MSDA_DOMAIN),
        helper.make_node("MatMul", ["msda", "after"], ["out2"]),                                     # [B,10,4]
    ]
    inputs = [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", 4, 32, 32]),
              helper.make_tensor_value_info("grid", TensorProto.FLOAT, ["batch", 5, 7, 2]),
              helper.make_tensor_value_info("value", TensorProto.FLOAT, ["batch", 20, 2, 3]),
              helper.make_tensor_value_info("loc", TensorProto.FLOAT, ["batch", 10, 2, 2, 4, 2]),
              helper.make_tensor_value_info("attn", TensorProto.FLOAT, ["batch", 10, 2, 2, 4])]
    inits = [_init("w", (8, 2, 3, 3)), _init("m", (8, 32)), _init("gw", (3, 35)), _init("after", (6, 4)),
             numpy_helper.from_array(np.array([0, 256, 8], np.int64), "flat"),
             numpy_helper.from_array(np.array([-1, 35], np.int64), "two_d"),
             numpy_helper.from_array(np.array([[4, 4], [2, 2]], np.int64), "shapes"),
             numpy_helper.from_array(np.array([0, 16], np.int64), "starts")]
    outputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, None) for n in ("mm", "gemm", "out2")]
    model = helper.make_model(helper.make_graph(nodes, "g", inputs, outputs, inits),
                              opset_imports=[helper.make_opsetid("", 18), helper.make_opsetid(MSDA_DOMAIN, 1)])
    path = tmp_path / "toy.onnx"
    onnx.save(model, str(path))
    for batch in (1, 3):
        count = count_flops(path, batch)
        assert count.unknown == []
        assert count.macs == {
            "Conv": batch * 8 * 16 * 16 * (2 * 3 * 3),
            "MatMul": batch * 256 * 32 * 8 + batch * 10 * 4 * 6,
            "GridSample": 4 * batch * 8 * 5 * 7,
            "Gemm": batch * 8 * 3 * 35,
            MSDA_OP: 4 * batch * 10 * 2 * 4 * (2 * 3),      # 4 taps · N·Lq·L·P · M·D
        }
        assert count.nodes == {"Conv": 1, "MatMul": 2, "GridSample": 1, "Gemm": 1, MSDA_OP: 1}
        assert count.gflops == pytest.approx(2 * sum(count.macs.values()) / 1e9)


def test_stats_median_and_p90():
    s = Stats.from_seconds([0.010, 0.030, 0.020, 0.040, 0.100])
    assert (s.median_ms, s.min_ms, s.runs) == (pytest.approx(30.0), pytest.approx(10.0), 5)
    assert s.p90_ms == pytest.approx(76.0)          # numpy's linear interpolation between 40 and 100
    assert s.mean_ms == pytest.approx(40.0)


def test_interleaved_rounds_call_each_function_alike():
    calls: list[str] = []
    fns = {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}
    stats = measure_interleaved(fns, Budget(warmup=2, min_runs=3, min_time=0.0, max_runs=10), settle=0.0)
    assert calls[:4] == ["a", "b"] * 2                         # two warm-up rounds in order
    assert [sorted(calls[i:i + 2]) for i in (4, 6, 8)] == [["a", "b"]] * 3   # then one call of each per round
    assert stats["a"].runs == stats["b"].runs == 3
    calls.clear()
    measure_interleaved(fns, Budget(warmup=0, min_runs=2, min_time=100.0), settle=0.0)
    assert sorted(calls) == ["a", "a", "b", "b"]               # no warm-up: min_runs exactly
    assert Budget(1, 2, 1.0, 50).rounds(0.1) == 10 and Budget(1, 2, 1.0, 5).rounds(0.1) == 5
    assert Budget(1, 4, 1.0, 50).rounds(2.0) == 4


def test_no_variant_keeps_one_predecessor():
    calls: list[str] = []
    names = ["a", "b", "c", "d"]
    fns = {n: (lambda n=n: calls.append(n)) for n in names}
    measure_interleaved(fns, Budget(warmup=0, min_runs=40, min_time=0.0), settle=0.0)
    rounds = [calls[i:i + 4] for i in range(0, len(calls), 4)]
    assert len(rounds) == 40 and all(sorted(r) == names for r in rounds)   # each round: every variant once
    pairs = {(p, q) for p, q in zip(calls, calls[1:]) if p != q}
    assert pairs == {(p, q) for p in names for q in names if p != q}     # each one follows each other one
    calls.clear()
    measure_interleaved(fns, Budget(warmup=0, min_runs=40, min_time=0.0), settle=0.0)
    assert [calls[i:i + 4] for i in range(0, len(calls), 4)] == rounds   # seeded: a rerun times alike


def test_each_timed_call_follows_the_settle_pause():
    import time

    spans: list[tuple[float, float]] = []

    def work():
        start = time.perf_counter()
        time.sleep(0.002)
        spans.append((start, time.perf_counter()))

    stats = measure_interleaved({"a": work, "b": work}, Budget(warmup=0, min_runs=3, min_time=0.0), settle=0.03)
    gaps = [nxt[0] - prev[1] for prev, nxt in zip(spans, spans[1:])]
    assert len(spans) == 6 and min(gaps) >= 0.03            # each call waited for the threads to settle
    assert all(s.median_ms < 25 for s in stats.values())    # and the pause is not part of the timing


def test_profile_summary_per_op_type():
    trace = [{"cat": "Session", "name": "model_run", "dur": 5000, "ts": 0},
             {"cat": "Node", "name": "a_kernel_time", "dur": 3000, "ts": 1, "args": {"op_name": "MatMul"}},
             {"cat": "Node", "name": "b_kernel_time", "dur": 1000, "ts": 2, "args": {"op_name": "Add"}},
             {"cat": "Node", "name": "c_kernel_time", "dur": 2000, "ts": 3, "args": {"op_name": "MatMul"}},
             {"cat": "Node", "name": "c_fence_before", "dur": 999, "ts": 3, "args": {"op_name": "MatMul"}}]
    s = summarise_trace(trace, runs=1)
    assert s["run_ms"] == 5.0 and s["node_ms"] == 6.0
    assert s["ops"] == [{"op": "MatMul", "ms": 5.0, "share": round(5 / 6, 4)},
                        {"op": "Add", "ms": 1.0, "share": round(1 / 6, 4)}]


def test_gemm_limit_probes_and_the_fresh_interpreter_fallback():
    from benchmarks import gemm, suite

    assert gemm.set_blas_threads(1)                 # numpy's bundled OpenBLAS: the limit is sampled in-round
    assert suite.fallback_peaks((1, 2)) is None
    peak = gemm.measure_peak(1, n=256, repeats=3)   # the fallback: OPENBLAS_NUM_THREADS in a fresh interpreter
    assert peak["threads"] == 1 and peak["n"] == 256
    assert len(peak["numpy"]) == len(peak["onnxruntime"]) == 3
    assert all(0.1 < v < 1e5 for v in peak["numpy"] + peak["onnxruntime"])    # GFLOP/s of a 256³ product
    probes = gemm.reference_callables(1, n=64)
    assert set(probes) == {gemm.NUMPY, gemm.ORT}
    assert probes[gemm.NUMPY]().shape == (64, 64) and gemm.gemm_flops(64) == 2 * 64 ** 3


def test_inputs_are_the_fixtures_or_synthetic_scenes(tmp_path, monkeypatch):
    from benchmarks import inputs
    from benchmarks.inputs import batch_feeds, load_cases

    fixture = load_cases()
    assert [(c.name, c.size, c.source) for c in fixture] == [("street", (640, 480), "fixture"),
                                                            ("mosaic", (1200, 900), "fixture")]
    # A folder the user names must hold the cases (it fell back to renders silently); a file of another
    # layout is named (it was a KeyError traceback).
    with pytest.raises(SofiEdgeError, match=r"holds none of the cases sofi.street.npz, sofi.mosaic.npz"):
        load_cases(tmp_path)
    np.savez(tmp_path / "sofi.street.npz", other=np.zeros(3))
    with pytest.raises(SofiEdgeError, match=r"sofi.street.npz is not an official fixture case"):
        load_cases(tmp_path)
    (tmp_path / "sofi.street.npz").unlink()
    monkeypatch.setattr(inputs, "FIXTURES", tmp_path)   # a checkout without its fixtures (an installed wheel)
    cases = load_cases()                            # no fixtures there: two rendered street scenes
    assert [(c.name, c.size, c.source) for c in cases] == [("synth0", (640, 480), "synth"),
                                                          ("synth1", (640, 480), "synth")]
    for c in cases:
        n = int(c.feeds["line_mask"].sum())
        assert n == len(c.segments) > 50            # a street has many LSD segments
        assert c.feeds["image"].shape == (1, 3, 512, 512) and c.feeds["segs"].shape == (1, 512, 4)
    feeds = batch_feeds(cases, 3)                   # cycles through the cases
    assert feeds["lines"].shape == (3, 512, 3)
    np.testing.assert_array_equal(feeds["lines"][2], cases[0].feeds["lines"][0])


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory, msda_library):
    """One tiny ``sofi-edge bench`` run on CTRL-C: (results dict, output folder, cache folder)."""
    pytest.importorskip("torch", reason="the bench exports its models with PyTorch: pip install -e '.[export,test]'")
    out, cache = tmp_path_factory.mktemp("bench_out"), tmp_path_factory.mktemp("bench_cache")
    code = cli.main(["bench", "--arch", "ctrlc", *TINY, "--out", str(out), "--cache", str(cache), "--quiet"])
    assert code == 0
    return json.loads((out / "bench.json").read_text()), out, cache


def test_bench_writes_every_part(bench_run):
    res, out, _ = bench_run
    assert res["schema"] == 1 and res["settings"]["archs"] == ["ctrlc"] and res["settings"]["pytorch"] is True
    assert res["exports"]["weights"]["ctrlc"].startswith("random")
    assert res["flops"]["ctrlc"]["gflops"] > 50 and res["flops"]["ctrlc"]["unknown_nodes"] == []
    backends = {r["backend"] for r in res["models"]}
    # CTRL-C has no deformable attention: no custom column; OpenVINO's beside onnxruntime's where installed.
    assert backends == {"pytorch", "ort-decomposed"} | ({"ov-decomposed"} if openvino_installed() else set())
    for r in res["models"]:
        assert r["runs"] == 1 and r["median_ms"] > 0 and r["fps"] == pytest.approx(1e3 / r["median_ms"], rel=1e-3)
        assert r["gflops_per_s"] == pytest.approx(res["flops"]["ctrlc"]["gflops"] / (r["median_ms"] / 1e3), rel=1e-3)
        assert 0 < r["peak_fraction"]
    assert {g["backend"] for g in res["gemm"]} == {"gemm-numpy", "gemm-ort"}
    assert res["profiles"][0]["ops"][0]["op"] in {"Conv", "FusedConv", "MatMul"}
    stages = res["e2e"][0]["stages"]
    assert list(stages) == ["decode", "lsd", "queries", "preprocess", "model", "postprocess"]
    assert res["e2e"][0]["outside_fraction"] == pytest.approx(res["e2e"][0]["outside_model_ms"]
                                                              / stages["model"]["median_ms"], rel=1e-3)
    variants = {v["variant"]: v for v in res["variants"]}
    assert set(variants) == {"decomposed/disable", "decomposed/basic", "decomposed/extended", "decomposed/all",
                             "decomposed/all-ort-fusions", "decomposed/int8", "decomposed/fp16"}
    assert variants["decomposed/all"]["max_abs_deviation_deg"] == {"pitch": 0.0, "roll": 0.0, "vfov": 0.0}
    assert variants["decomposed/disable"]["max_abs_deviation_deg"]["pitch"] < 1e-3
    assert variants["decomposed/all-ort-fusions"]["max_abs_deviation_deg"]["pitch"] < 1e-3
    engines = {r["variant"]: r for r in res["engines"]}
    ref = engines["onnxruntime/decomposed/f32"]
    assert ref["speedup_vs_reference"] == 1.0 and ref["max_abs_deviation_deg"] == {"pitch": 0.0, "roll": 0.0, "vfov": 0.0}
    if openvino_installed():
        ov32 = engines["openvino/decomposed/f32"]
        assert ov32["precision"] == "f32" and set(ov32["exec_precisions"]) == {"f32"}
        assert max(ov32["max_abs_deviation_deg"].values()) < 1e-3
        bf16 = engines["openvino/decomposed/bf16"]       # bf16 where it really runs, else why not
        assert (bf16["available"] and bf16["exec_precisions"].get("bf16", 0) > 0) or "bf16" in bf16["reason"]
    assert {g["id"] for g in res["goals"]} == {"ort_faster_than_pytorch.ctrlc", "best_engine_f32.ctrlc",
                                               "best_engine_any_precision.ctrlc"}
    text = (out / "bench.md").read_text()
    assert "| CTRL-C | PyTorch eager |" in text and "| CTRL-C | onnxruntime |" in text and "CTRL-C 22.6" in text
    png = cv2.imread(str(out / "bench.png"))
    assert png is not None and png.shape[1] == 1100 and png.std() > 10


def test_report_renders_from_json_alone(bench_run):
    res, _, _ = bench_run
    again = json.loads(json.dumps(res))
    assert markdown(again) == (bench_run[1] / "bench.md").read_text()
    assert chart(again).shape == cv2.imread(str(bench_run[1] / "bench.png")).shape


def test_bench_without_torch_reuses_the_cache(bench_run, tmp_path):
    """Where torch cannot be imported: no torch at CLI import, cached exports reused, no PyTorch column."""
    _, _, cache = bench_run
    blocked = tmp_path / "no_torch"
    (blocked / "torch").mkdir(parents=True)
    marker = tmp_path / "torch_was_imported"
    (blocked / "torch" / "__init__.py").write_text(
        f"open({str(marker)!r}, 'a').write('x')\nraise ImportError('torch is blocked in this test')\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(blocked), str(REPO)]))
    probe = "import sys, runtime.cli.main as c; c.build_parser(); import benchmarks.cli"
    subprocess.run([sys.executable, "-c", probe], env=env, check=True, cwd=tmp_path)
    assert not marker.exists()
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "runtime.cli", "bench", "--arch", "ctrlc", *TINY, "--only", "models",
                           "--out", str(out), "--cache", str(cache), "--quiet"],
                          env=env, capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    res = json.loads((out / "bench.json").read_text())
    assert res["settings"]["pytorch"] is False and res["machine"]["torch"] is None
    assert {r["backend"] for r in res["models"]} == {"ort-decomposed"} | ({"ov-decomposed"} if openvino_installed() else set())
    assert "e2e" not in res and res["goals"][0]["met"] is None


def test_bench_without_torch_or_cache_says_how_to_fix(tmp_path):
    blocked = tmp_path / "no_torch"
    (blocked / "torch").mkdir(parents=True)
    (blocked / "torch" / "__init__.py").write_text("raise ImportError('torch is blocked in this test')\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(blocked), str(REPO)]))
    proc = subprocess.run([sys.executable, "-m", "runtime.cli", "bench", "--arch", "mscc", *TINY, "--only", "models",
                           "--cache", str(tmp_path / "empty"), "--out", str(tmp_path / "o"), "--quiet"],
                          env=env, capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2
    assert "no cached export of mscc" in proc.stderr and "pip install 'sofi-edge[export]'" in proc.stderr


def test_goal_ratios_and_gemm_medians_are_what_they_say():
    from benchmarks.suite import _best_ort, summarise_gemm

    # The median of two groups is their mean, not the better one (it read as "best" with two batches).
    refs = [{"backend": "numpy", "threads": 1, "gflops_per_s": g} for g in (100.0, 200.0)]
    assert summarise_gemm(refs)["numpy"]["1"] == {"median_gflops": 150.0, "best_gflops": 200.0, "groups": 2}
    # "onnxruntime faster than PyTorch" compares onnxruntime's rows only: OpenVINO's faster row no longer
    # stands in for it.
    rows = [{"arch": "ctrlc", "batch": 1, "threads": 1, "backend": b, "median_ms": ms}
            for b, ms in (("pytorch", 100.0), ("ort-decomposed", 120.0), ("ov-decomposed", 60.0))]
    assert _best_ort(rows, "ctrlc", 1, 1)["backend"] == "ort-decomposed"


@pytest.mark.parametrize("script, cause", [("bench_lsd", "the native LSD library cannot be built"),
                                           ("bench_msda", "the MSDeformAttn library cannot be built")])
def test_a_benchmark_without_its_native_library_says_so(script, cause, tmp_path):
    # No compiler and an empty build cache: one line naming the cause, not a CustomOpBuildError traceback.
    res = subprocess.run([sys.executable, "-m", f"benchmarks.{script}", "--repeats", "1"], capture_output=True,
                         text=True, cwd=REPO, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(REPO), "CXX": "/nonexistent",
                              "SOFI_EDGE_CACHE": str(tmp_path)})
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    assert res.stderr.startswith(f"error: {cause} (C++ compiler `/nonexistent` not found")


def test_bench_refuses_what_it_would_not_read_or_could_not_write_before_any_work(tmp_path, capsys):
    """Each of these ran the whole benchmark and then raised a traceback, wrote through a link, hung on a
    FIFO, or let one of two contradicting options win silently; each is now one line and exit 2, before
    any export (the cache below stays empty)."""
    cache, out = tmp_path / "cache", tmp_path / "out"
    (tmp_path / "a-file").write_text("x")
    os.mkfifo(tmp_path / "fifo.pth")
    base = ["bench", "--arch", "ctrlc", *TINY, "--quiet", "--cache", str(cache), "--out", str(out)]
    refused = [
        (["--out", str(tmp_path / "a-file")], "--out"),
        (["--cache", str(tmp_path / "a-file")], "--cache"),
        (["--checkpoint", f"ctrlc={tmp_path / 'nope.pth'}"], "nope.pth: no such file"),
        (["--checkpoint", f"ctrlc={tmp_path / 'fifo.pth'}"], "fifo.pth: not a regular file"),
        (["--checkpoint", f"ctrlc={tmp_path / 'a-file'}", "--checkpoint", f"ctrlc={tmp_path / 'a-file'}"],
         "names ctrlc more than once"),
        (["--checkpoint", f"sofi={tmp_path / 'a-file'}"], "is for an arch this run leaves out"),
        (["--runs", "3", "--max-runs", "1"], "--max-runs 1 is below --runs 3"),
        (["--min-time", "30"], "--warmup 0 runs none"),
        (["--warmup", "1", "--min-time", "nan"], "--min-time must be a finite number"),
        (["--threads", "100000"], "threads must be between 1 and"),
        (["--threads", "0"], "--threads, --batches and --runs must be >= 1"),   # torch.set_num_threads(0) raised
        (["--fixtures", str(tmp_path / "no-such-folder")], "no such folder"),
    ]
    for args, cause in refused:
        assert cli.main(base + args) == 2, args
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("sofi-edge bench: error: ") and cause in err, (args, err)
    assert not cache.exists() or not any(cache.iterdir())
    # A default the user did not type refuses nothing: --runs 60 raises the default --max-runs with it.
    from benchmarks import cli as bench_cli
    from runtime.cli.main import build_parser

    args = build_parser().parse_args(base + ["--runs", "60"])
    assert bench_cli._refused(args) is None and args.max_runs is None


def test_bench_results_replace_links_and_fifos_at_their_names(bench_run, tmp_path):
    """A symlink at bench.json was written through (a file outside --out overwritten) and a FIFO at
    bench.md hung the run: each result is now written under a temporary name and renamed over the name."""
    from benchmarks.report import write_outputs

    res, _, _ = bench_run
    out, precious = tmp_path / "out", tmp_path / "precious.txt"
    out.mkdir()
    precious.write_text("keep me")
    (out / "bench.json").symlink_to(precious)
    os.mkfifo(out / "bench.md")
    paths = write_outputs(res, out)
    assert precious.read_text() == "keep me"
    assert json.loads(paths["json"].read_text()) == json.loads(json.dumps(res))
    assert not paths["json"].is_symlink() and paths["md"].is_file() and paths["md"].read_text() == markdown(res)
    assert sorted(p.name for p in out.iterdir()) == ["bench.json", "bench.md", "bench.png"]
