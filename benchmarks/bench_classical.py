"""The classical calibrator's time beyond LSD on 640×480 photos, one thread.

For each image the segments are detected once; then, per round, LSD and
``ClassicalCalibrator.calibrate(image, segments)`` (the vanishing-point search,
refinement and the Calibration: everything after LSD) are timed back to back, so
load from other processes hits both alike. Per image the median of ``--repeats``
rounds is kept; the table gives the median, p90 and max over the images.

Images: ``--n`` synthetic street scenes (``runtime.evaluation.synth``, JPEG-compressed as
``sofi-edge synth`` writes them) and scikit-image's photos resized to 640×480.

    python -m benchmarks.bench_classical [--n 40] [--repeats 5]
"""
from __future__ import annotations

import os

# one thread for everything numpy might parallelise
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402


from runtime.classical.calibrator import ClassicalCalibrator  # noqa: E402
from runtime.pipeline.lines import detect_segments, resolve_backend  # noqa: E402
from runtime.evaluation.synth import JPEG_QUALITY, sample  # noqa: E402

SIZE = (640, 480)
GOAL_MS = 50.0
PHOTOS = ("rocket", "motorcycle_left", "brick", "camera", "coffee", "astronaut", "chelsea")


def synthetic_images(n: int, seed: int) -> list[tuple[str, np.ndarray]]:
    """``n`` 640×480 street scenes after a JPEG round trip (as the dataset files are)."""
    out = []
    for i in range(n):
        ok, buf = cv2.imencode(".jpg", sample(seed, i, *SIZE).image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        out.append((f"synth_{i:03d}", cv2.imdecode(buf, cv2.IMREAD_COLOR)))
    return out


def photos() -> list[tuple[str, np.ndarray]]:
    """scikit-image's photos as BGR, resized to 640×480 (empty without scikit-image)."""
    try:
        from skimage import data
    except ImportError:
        return []
    out = []
    for name in PHOTOS:
        img = data.stereo_motorcycle()[0] if name == "motorcycle_left" else getattr(data, name)()
        bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else np.ascontiguousarray(img[:, :, ::-1])
        out.append((name, cv2.resize(bgr, SIZE, interpolation=cv2.INTER_AREA)))
    return out


def time_image(cal: ClassicalCalibrator, backend: str, image: np.ndarray, repeats: int) -> tuple[float, float, int]:
    """Median seconds of LSD and of the calibrator given LSD's segments, and the segment count."""
    segs = detect_segments(image, backend)
    cal.calibrate(image, segs)                       # warm-up
    t_lsd, t_cal = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        detect_segments(image, backend)
        t_lsd.append(time.perf_counter() - t)
        t = time.perf_counter()
        cal.calibrate(image, segs)
        t_cal.append(time.perf_counter() - t)
    return statistics.median(t_lsd), statistics.median(t_cal), len(segs)


def report(label: str, rows: list[tuple[str, float, float, int, bool]]) -> float:
    """Print one image set's distribution; return its p90 beyond-LSD time in ms."""
    lsd = np.array([r[1] for r in rows]) * 1e3
    cal = np.array([r[2] for r in rows]) * 1e3
    segs = np.array([r[3] for r in rows])
    reliable = sum(r[4] for r in rows)
    print(f"{label:22s} {len(rows):4d} {int(np.median(segs)):6d} {np.median(lsd):8.1f} "
          f"{np.median(cal):8.1f} {np.percentile(cal, 90):8.1f} {cal.max():8.1f} {np.median(cal / lsd):8.2f} "
          f"{reliable:5d}/{len(rows)}")
    return float(np.percentile(cal, 90))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=40, help="synthetic images")
    parser.add_argument("--seed", type=int, default=7, help="seed of the synthetic images")
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds per image")
    parser.add_argument("--lines", default="auto", help="LSD backend (auto, native, pylsd, opencv)")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    backend = resolve_backend(args.lines)
    cal = ClassicalCalibrator(lines=backend)
    sets = {"synthetic 640x480": synthetic_images(args.n, args.seed), "photos 640x480": photos()}
    print(f"classical calibrator beyond LSD ({backend}), one thread, median of {args.repeats} rounds per image")
    print(f"{'images':22s} {'n':>4s} {'segs':>6s} {'LSD ms':>8s} {'cal ms':>8s} {'p90 ms':>8s} {'max ms':>8s} "
          f"{'cal/LSD':>8s} {'reliable':>9s}")
    worst = 0.0
    for label, images in sets.items():
        if not images:
            print(f"{label:22s} (skipped: scikit-image is not installed)")
            continue
        rows = []
        for name, image in images:
            t_lsd, t_cal, n = time_image(cal, backend, image, args.repeats)
            rows.append((name, t_lsd, t_cal, n, cal.calibrate(image).reliable))
        worst = max(worst, report(label, rows))
    print(f"largest p90 beyond LSD {worst:.1f} ms (goal <= {GOAL_MS:.0f} ms per 640x480 photo)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
