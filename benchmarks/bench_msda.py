"""Native MSDeformAttn kernel vs the GridSample decomposition, both in onnxruntime.

Runs the two single-op models side by side on the same inputs, at SOFI's
encoder size (Lq = S = 5120 over 64x64 + 32x32, M=8, D=32, P=32) and decoder
size (Lq = 515, P = 8), for 1 and 2 intra-op threads, and prints per-call
times and the speed-up. Calls of the two models are interleaved so that load
from other processes hits both alike.

    python -m benchmarks.bench_msda [--repeats 5] [--pattern deformable|local|uniform]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort


from custom_ops import msda as custom_ops  # noqa: E402
from custom_ops.build import CustomOpBuildError, build_msda  # noqa: E402
from custom_ops.msda.graphs import grid_sample_model, level_table, msda_model  # noqa: E402
from runtime.pipeline.session import open_session  # noqa: E402

LEVELS = [(64, 64), (32, 32)]     # SOFI at 512x512: strides 8 and 16
M, D = 8, 32
SIZES = {"encoder": (5120, 32), "decoder": (515, 8)}   # name: (Lq, P)
GOAL = 10.0


def reference_points(Lq: int, rng: np.random.Generator) -> np.ndarray:
    """[Lq, 2] (x, y): encoder tokens sit on their own pixel centre; decoder queries anywhere."""
    if Lq != sum(h * w for h, w in LEVELS):
        return rng.uniform(0, 1, (Lq, 2))
    return np.concatenate([np.stack(np.meshgrid((np.arange(w) + 0.5) / w, (np.arange(h) + 0.5) / h), -1)
                           .reshape(-1, 2) for h, w in LEVELS])


def pixel_offsets(Lq: int, P: int, pattern: str, rng: np.random.Generator) -> np.ndarray:
    """[1, Lq, M, L, P, 2] sampling offsets in pixels of each level.

    ``deformable``: Deformable DETR's initialisation, which SOFI's layers start
    from: head m looks along direction 2πm/M and point p sits p+1 pixels out
    (up to 32 px for the encoder), jittered by 0.5 px. ``local``: Gaussian
    offsets of 2 px around the reference point.
    """
    L = len(LEVELS)
    if pattern == "local":
        return rng.normal(0, 2.0, (1, Lq, M, L, P, 2))
    theta = 2 * np.pi * np.arange(M) / M
    direction = np.stack([np.cos(theta), np.sin(theta)], -1)
    direction /= np.abs(direction).max(-1, keepdims=True)                 # [M, 2]
    steps = np.arange(1, P + 1, dtype=np.float64)                          # [P]
    base = direction[:, None, None, :] * steps[None, None, :, None]        # [M, 1, P, 2]
    return base[None, None] + rng.normal(0, 0.5, (1, Lq, M, L, P, 2))


def make_inputs(Lq: int, P: int, pattern: str, seed: int = 0) -> dict[str, np.ndarray]:
    """value [1, S, M, D], sampling_locations [1, Lq, M, L, P, 2], attention_weights [1, Lq, M, L, P].

    ``uniform`` puts locations anywhere in the map (the cache-unfriendly worst
    case); the other patterns are reference point + :func:`pixel_offsets`.
    """
    rng = np.random.default_rng(seed)
    table, _ = level_table(LEVELS)
    S = int((table[:, 0] * table[:, 1]).sum())
    L = len(LEVELS)
    if pattern == "uniform":
        loc = rng.uniform(0, 1, (1, Lq, M, L, P, 2))
    else:
        wh = table[:, ::-1].astype(np.float64)                             # (W, H) per level
        loc = reference_points(Lq, rng)[None, :, None, None, None, :] + \
            pixel_offsets(Lq, P, pattern, rng) / wh[None, None, None, :, None, :]
    logits = rng.standard_normal((1, Lq, M, L * P))
    attn = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    return {"value": rng.standard_normal((1, S, M, D)).astype(np.float32),
            "sampling_locations": loc.astype(np.float32),
            "attention_weights": attn.reshape(1, Lq, M, L, P).astype(np.float32)}


def session(model: bytes, threads: int, custom: bool) -> ort.InferenceSession:
    library = custom_ops.library_path() if custom else None
    return open_session(model, providers="cpu", threads=threads, custom_ops=library)


def timed(sess: ort.InferenceSession, feed: dict) -> float:
    start = time.perf_counter()
    sess.run(None, feed)
    return time.perf_counter() - start


def bench(name: str, threads: int, pattern: str, repeats: int) -> dict[str, float]:
    Lq, P = SIZES[name]
    feed = make_inputs(Lq, P, pattern)
    kernel = session(msda_model(M, D, len(LEVELS), P, LEVELS), threads, custom=True)
    grid = session(grid_sample_model(M, D, P, LEVELS), threads, custom=False)
    diff = float(np.abs(kernel.run(None, feed)[0] - grid.run(None, feed)[0]).max())
    inner = max(1, int(0.2 / max(timed(kernel, feed), 1e-6)))   # kernel calls per grid call, ~0.2 s
    k_times, g_times = [], []
    for _ in range(repeats):
        g_times.append(timed(grid, feed))
        k_times.extend(timed(kernel, feed) for _ in range(inner))
    return {"kernel": statistics.median(k_times), "grid": statistics.median(g_times),
            "kernel_min": min(k_times), "grid_min": min(g_times), "diff": diff}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5,
                        help="timed GridSample calls per case; times are medians over all calls")
    parser.add_argument("--pattern", choices=("deformable", "local", "uniform"), default="deformable",
                        help="where the sampling points lie (see make_inputs)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args(argv)
    load = Path("/proc/loadavg").read_text().split()[0] if Path("/proc/loadavg").exists() else "?"
    try:
        library = build_msda()
    except CustomOpBuildError as exc:
        print(f"error: the MSDeformAttn library cannot be built ({exc}); the kernel cannot be timed",
              file=sys.stderr)
        return 1
    print(f"library {library}  onnxruntime {ort.__version__}  pattern {args.pattern}  load {load}")
    print("times per call in ms, median (min) over all timed calls; speed-up of the medians (of the minima)")
    print(f"{'size':8} {'threads':>7} {'kernel ms':>16} {'GridSample ms':>16} {'speed-up':>15} {'max |diff|':>11}")
    ok = True
    for name in SIZES:
        for threads in args.threads:
            r = bench(name, threads, args.pattern, args.repeats)
            ratio = r["grid"] / r["kernel"]
            kernel = f"{r['kernel'] * 1e3:.2f} ({r['kernel_min'] * 1e3:.2f})"
            grid = f"{r['grid'] * 1e3:.1f} ({r['grid_min'] * 1e3:.1f})"
            ratios = f"{ratio:.1f}x ({r['grid_min'] / r['kernel_min']:.1f}x)"
            print(f"{name:8} {threads:>7} {kernel:>16} {grid:>16} {ratios:>15} {r['diff']:>11.2e}")
            ok &= r["diff"] <= 1e-4
            if name == "encoder" and threads == 2:
                print(f"{'':8} goal: >= {GOAL:.0f}x at encoder size on 2 threads -> "
                      f"{'met' if ratio >= GOAL else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
