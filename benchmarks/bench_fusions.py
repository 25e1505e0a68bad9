"""onnxruntime's SkipLayerNormalization fusion on CPU: fused vs the Add + LayerNormalization it replaces.

Why the runtime turns ``runtime.pipeline.session.CPU_SLOW_FUSIONS`` off for CPU sessions: this
script times one residual Add + LayerNormalization at SOFI's encoder and decoder
sizes, once as onnxruntime fuses it (SkipLayerNormalization) and once with the
fusion disabled, interleaved, for 1 and 2 threads, and prints both times, the
ratio and the largest output difference. ``sofi-edge bench`` shows the effect on
whole models (variant ``…/all-ort-fusions``).

    python -m benchmarks.bench_fusions [--repeats 50]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper


from runtime.pipeline.session import CPU, disabled_optimizers  # noqa: E402

SIZES = {"SOFI encoder": (5120, 256), "SOFI decoder": (515, 256)}     # name: (tokens, channels)


def residual_norm_model(channels: int, seed: int = 0) -> bytes:
    """y = LayerNorm(x + skip) over the last axis of [B, T, C], with random gain and bias."""
    rng = np.random.default_rng(seed)
    gain = numpy_helper.from_array(rng.standard_normal(channels).astype(np.float32), "gain")
    bias = numpy_helper.from_array(rng.standard_normal(channels).astype(np.float32), "bias")
    shape = ["B", "T", channels]
    graph = helper.make_graph(
        [helper.make_node("Add", ["x", "skip"], ["sum"]),
         helper.make_node("LayerNormalization", ["sum", "gain", "bias"], ["y"], axis=-1, epsilon=1e-5)],
        "residual_norm",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape),
         helper.make_tensor_value_info("skip", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, shape)], [gain, bias])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]).SerializeToString()


def session(model: bytes, threads: int, disabled: list[str], optimized_path: str | None = None):
    so = ort.SessionOptions()
    so.log_severity_level = 3          # not the warning about hardware-specific optimised graphs
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    if optimized_path:
        so.optimized_model_filepath = optimized_path
    return ort.InferenceSession(model, so, providers=[CPU], disabled_optimizers=disabled)


def optimized_op_types(model: bytes, disabled: list[str]) -> list[str]:
    """The op types of the graph onnxruntime runs after its CPU optimisations."""
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "optimized.onnx")
        session(model, 1, disabled, path)
        return [n.op_type for n in onnx.load(path).graph.node]


def bench(tokens: int, channels: int, threads: int, repeats: int) -> dict[str, float]:
    model = residual_norm_model(channels)
    rng = np.random.default_rng(1)
    feed = {k: rng.standard_normal((1, tokens, channels)).astype(np.float32) for k in ("x", "skip")}
    sessions = {"fused": session(model, threads, []), "unfused": session(model, threads, disabled_optimizers([CPU]))}
    outs = {k: s.run(None, feed)[0] for k, s in sessions.items()}
    times: dict[str, list[float]] = {k: [] for k in sessions}
    for _ in range(repeats):
        for k, s in sessions.items():
            start = time.perf_counter()
            s.run(None, feed)
            times[k].append(time.perf_counter() - start)
    return {**{k: statistics.median(v) for k, v in times.items()},
            "diff": float(np.abs(outs["fused"] - outs["unfused"]).max())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50, help="timed calls of each session per case")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args(argv)
    model = residual_norm_model(8)
    print(f"onnxruntime {ort.__version__}; disabled on CPU: {', '.join(disabled_optimizers([CPU]))}")
    print(f"graph run: fused {optimized_op_types(model, [])}, unfused {optimized_op_types(model, disabled_optimizers([CPU]))}")
    print("median ms per call; ratio = fused / unfused")
    print(f"{'size':14s} {'threads':>7s} {'fused ms':>9s} {'unfused ms':>10s} {'ratio':>6s} {'max |diff|':>10s}")
    for name, (tokens, channels) in SIZES.items():
        for threads in args.threads:
            r = bench(tokens, channels, threads, args.repeats)
            print(f"{name:14s} {threads:7d} {r['fused'] * 1e3:9.2f} {r['unfused'] * 1e3:10.2f} "
                  f"{r['fused'] / r['unfused']:5.2f}x {r['diff']:10.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
