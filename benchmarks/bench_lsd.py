"""Native LSD vs pylsd-nova's ``lsd(gray, scale=0.5)``, side by side on scikit-image's photos.

For each photo (gray as a user gets it: RGB -> BGR -> COLOR_BGR2GRAY) it runs
pylsd-nova and ``custom_ops.lsd.detect`` alternately, on one thread, and
prints the median time per image of each, the speed-up, the count ratio and
the fraction of pylsd's segments that the native detector finds with both
endpoints within 1 px (and within 1e-5 px: pylsd's output has 6 decimals).

    python -m benchmarks.bench_lsd [--repeats 15]
"""
from __future__ import annotations

import os

# one thread for everything numpy might parallelise; the native LSD is single-threaded
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from pylsd import lsd as pylsd_lsd  # noqa: E402
from skimage import data  # noqa: E402


from custom_ops.build import LSD_DIR, CustomOpBuildError, build_library  # noqa: E402
from custom_ops.paths import BUILD_COMMAND  # noqa: E402
from runtime import constants as C  # noqa: E402
from custom_ops import lsd as lsd_native  # noqa: E402

PHOTOS = ("rocket", "motorcycle_left", "brick", "camera", "coffee")
GOAL_SPEEDUP = 3.0
GOAL_MATCH = 0.95


def gray(name: str) -> np.ndarray:
    """A scikit-image photo as uint8 gray ``[H, W]``, converted the way a user would."""
    img = data.stereo_motorcycle()[0] if name == "motorcycle_left" else getattr(data, name)()
    if img.ndim == 2:
        return img
    return cv2.cvtColor(np.ascontiguousarray(img[:, :, ::-1]), cv2.COLOR_BGR2GRAY)


def matched(ref: np.ndarray, got: np.ndarray, tol: float) -> float:
    """Fraction of ``ref`` ``[N, >=4]`` segments with a ``got`` segment within ``tol`` px at both ends, either way round."""
    if len(ref) == 0:
        return 1.0
    if len(got) == 0:
        return 0.0
    a, b = ref[:, None, :4], got[None, :, :4]
    same = np.maximum(np.hypot(*(a[..., 0:2] - b[..., 0:2]).transpose(2, 0, 1)),
                      np.hypot(*(a[..., 2:4] - b[..., 2:4]).transpose(2, 0, 1)))
    flipped = np.maximum(np.hypot(*(a[..., 0:2] - b[..., 2:4]).transpose(2, 0, 1)),
                         np.hypot(*(a[..., 2:4] - b[..., 0:2]).transpose(2, 0, 1)))
    return float((np.minimum(same, flipped).min(1) <= tol).mean())


def time_pair(first: Callable[[], np.ndarray], second: Callable[[], np.ndarray],
              repeats: int) -> tuple[float, float]:
    """Median seconds of each callable, calls interleaved so that load from other processes hits both alike."""
    first(), second()  # warm-up: page in the library and the image
    t1, t2 = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        first()
        t1.append(time.perf_counter() - t)
        t = time.perf_counter()
        second()
        t2.append(time.perf_counter() - t)
    return statistics.median(t1), statistics.median(t2)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15, help="timed calls of each detector per photo")
    args = parser.parse_args(argv)
    try:
        build_library("lsd", sorted(LSD_DIR.glob("*.cc")), ort_headers=False)
    except CustomOpBuildError as exc:
        print(f"error: the native LSD library cannot be built ({exc}); run `{BUILD_COMMAND}` to see why",
              file=sys.stderr)
        return 1
    if not lsd_native.available():
        print(f"error: the native LSD library did not load; run `{BUILD_COMMAND}`", file=sys.stderr)
        return 1

    print(f"LSD at scale {C.LSD_SCALE}, one thread, median of {args.repeats} calls per detector")
    print(f"{'photo':16s} {'size':>9s} {'pylsd ms':>9s} {'native ms':>9s} {'speed-up':>8s} "
          f"{'pylsd N':>7s} {'native N':>8s} {'count':>6s} {'<=1px':>6s} {'exact':>6s}")
    worst_speedup, worst_match, worst_count = float("inf"), 1.0, 0.0
    for name in PHOTOS:
        g = gray(name)
        ref = pylsd_lsd(g, scale=C.LSD_SCALE)
        got = lsd_native.detect(g)
        t_ref, t_nat = time_pair(lambda: pylsd_lsd(g, scale=C.LSD_SCALE), lambda: lsd_native.detect(g),
                                 args.repeats)
        speedup = t_ref / t_nat
        count = len(got) / max(len(ref), 1)
        within_1px = matched(ref, got, 1.0)
        exact = matched(ref, got, 1e-5)
        worst_speedup = min(worst_speedup, speedup)
        worst_match = min(worst_match, within_1px)
        worst_count = max(worst_count, abs(count - 1.0))
        print(f"{name:16s} {g.shape[1]:4d}x{g.shape[0]:<4d} {t_ref * 1e3:9.1f} {t_nat * 1e3:9.1f} {speedup:7.1f}x "
              f"{len(ref):7d} {len(got):8d} {count:6.3f} {within_1px:6.3f} {exact:6.3f}")
    print(f"slowest speed-up {worst_speedup:.1f}x (goal >= {GOAL_SPEEDUP:.0f}x); "
          f"lowest 1-px match {worst_match:.3f} (goal >= {GOAL_MATCH}); "
          f"largest count difference {worst_count:.1%} (goal <= 5%)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
