"""The classical calibrator's time beyond LSD on 640×480 photos, one thread.

For each image the segments are detected once; then, per round, LSD and
``ClassicalCalibrator.calibrate(image, segments)`` (the vanishing-point search,
refinement and the Calibration: everything after LSD) are timed back to back, so
load from other processes hits both alike. Per image the median of ``--repeats``
rounds is kept; the table gives the median, p90 and max over the images.

Images: ``--n`` synthetic street scenes (``runtime.evaluation.synth``, JPEG-compressed as
``sofi-edge synth`` writes them), scikit-image's photos resized to 640×480 and, with ``--ecd DIR``,
the Eurasian Cities photos at their own size (768×1024 … 1152×768). The "horizon" column is the
part of the classical time spent on the horizon (zenith + horizontal VPs, ``horizon.py``).

    python -m benchmarks.bench_classical [--n 40] [--repeats 5] [--ecd ../shared/data/ecd]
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
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402


from runtime.classical.calibrator import ClassicalCalibrator, long_segments  # noqa: E402
from runtime.classical.horizon import fit_horizon  # noqa: E402
from runtime.pipeline.image import load_bgr  # noqa: E402
from runtime.classical.vanishing import fit_manhattan  # noqa: E402
from runtime.pipeline.lines import detect_segments, resolve_backend  # noqa: E402
from runtime.evaluation.synth import JPEG_QUALITY, sample  # noqa: E402

SIZE = (640, 480)
GOAL_MS = 50.0                     # p90 per 640×480 photo
GOAL_ECD_MS = 30.0                 # median per ECD photo (issue 15)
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


def time_image(cal: ClassicalCalibrator, backend: str, image: np.ndarray,
               repeats: int) -> tuple[float, float, float, int]:
    """Median seconds of LSD, of the calibrator given LSD's segments and of its horizon step; segment count."""
    segs = detect_segments(image, backend)
    cal.calibrate(image, segs)                       # warm-up
    h, w = image.shape[:2]
    long = long_segments(segs)
    fit = fit_manhattan(long, w, h, cal.params)
    t_lsd, t_cal, t_hor = [], [], []
    for _ in range(repeats):
        t = time.perf_counter()
        detect_segments(image, backend)
        t_lsd.append(time.perf_counter() - t)
        t = time.perf_counter()
        cal.calibrate(image, segs)
        t_cal.append(time.perf_counter() - t)
        if fit is not None:
            t = time.perf_counter()
            fit_horizon(fit, long, w, h, cal.params, cal.horizon_params)
            t_hor.append(time.perf_counter() - t)
    return (statistics.median(t_lsd), statistics.median(t_cal),
            statistics.median(t_hor) if t_hor else 0.0, len(segs))


def ecd_images(root: Path) -> list[tuple[str, np.ndarray]]:
    """The ECD photos listed in ``root/gt.csv``, at their own size."""
    import csv

    with open(root / "gt.csv", newline="") as fh:
        names = [row["file"] for row in csv.DictReader(fh)]
    return [(name, load_bgr(root / name, None)) for name in names]       # not imread: any file name


def report(label: str, rows: list[tuple[str, float, float, float, int, bool]]) -> tuple[float, float]:
    """Print one image set's distribution; return its median and p90 beyond-LSD times in ms."""
    lsd = np.array([r[1] for r in rows]) * 1e3
    cal = np.array([r[2] for r in rows]) * 1e3
    hor = np.array([r[3] for r in rows]) * 1e3
    segs = np.array([r[4] for r in rows])
    reliable = sum(r[5] for r in rows)
    print(f"{label:22s} {len(rows):4d} {int(np.median(segs)):6d} {np.median(lsd):8.1f} "
          f"{np.median(cal):8.1f} {np.percentile(cal, 90):8.1f} {cal.max():8.1f} {np.median(hor):8.1f} "
          f"{np.median(cal / lsd):8.2f} {reliable:5d}/{len(rows)}")
    return float(np.median(cal)), float(np.percentile(cal, 90))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=40, help="synthetic images")
    parser.add_argument("--seed", type=int, default=7, help="seed of the synthetic images")
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds per image")
    parser.add_argument("--lines", default="auto", help="LSD backend (auto, native, pylsd, opencv)")
    parser.add_argument("--ecd", type=Path, metavar="DIR", help="also time the Eurasian Cities photos in DIR")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    backend = resolve_backend(args.lines)
    cal = ClassicalCalibrator(lines=backend)
    sets = {"synthetic 640x480": synthetic_images(args.n, args.seed), "photos 640x480": photos()}
    if args.ecd is not None:
        sets["ECD (own size)"] = ecd_images(args.ecd)
    print(f"classical calibrator beyond LSD ({backend}), one thread, median of {args.repeats} rounds per image")
    print(f"{'images':22s} {'n':>4s} {'segs':>6s} {'LSD ms':>8s} {'cal ms':>8s} {'p90 ms':>8s} {'max ms':>8s} "
          f"{'horizon':>8s} {'cal/LSD':>8s} {'reliable':>9s}")
    worst, ecd_median = 0.0, None
    for label, images in sets.items():
        if not images:
            why = "scikit-image is not installed" if label.startswith("photos") else "no images"
            print(f"{label:22s} (skipped: {why})")
            continue
        rows = []
        for name, image in images:
            t_lsd, t_cal, t_hor, n = time_image(cal, backend, image, args.repeats)
            rows.append((name, t_lsd, t_cal, t_hor, n, cal.calibrate(image).reliable))
        median, p90 = report(label, rows)
        if label.startswith("ECD"):
            ecd_median = median
        else:
            worst = max(worst, p90)
    print(f"largest p90 beyond LSD {worst:.1f} ms (goal <= {GOAL_MS:.0f} ms per 640x480 photo)")
    if ecd_median is not None:
        print(f"ECD median beyond LSD {ecd_median:.1f} ms (goal <= {GOAL_ECD_MS:.0f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
