"""Step 2 — line segments: LSD on the full-resolution gray image, as at training time.

The networks were trained on ``pylsd-nova`` (LSD) ``lsd(gray, scale=0.5)`` segments,
computed on the full-resolution ``COLOR_BGR2GRAY`` image, longer than 10 px. Backends,
most faithful first:

* ``native``: the project's own LSD (``custom_ops.lsd``), when built;
* ``pylsd``: pylsd-nova's bundled C library, called directly on a float64 buffer
  (pylsd's Python wrapper copies the image through a list; same numbers, faster);
* ``opencv``: the approximate fallback. OpenCV's LSD takes 8-bit images only, so the
  LSD Gaussian sub-sampling (σ = 0.6/scale) is done here in float64, the result is
  rounded to uint8 and OpenCV's LSD runs on it at scale 1 with the NFA validation
  (``LSD_REFINE_ADV``) that LSD always applies. It does not reproduce the training
  lines (see docs/lsd.md for the measured agreement).

``auto`` takes the first available. Coordinates are original-image pixels as LSD gives
them: pixel (row i, column j) has its centre at (x, y) = (j, i), so an edge between
columns 59 and 60 lies at x = 59.5.
"""
from __future__ import annotations

import ctypes
import math
import numbers
import os
import tempfile
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from runtime import constants as C
from custom_ops.paths import BUILD_COMMAND
from runtime.errors import ImageReadError, InvalidOptionError, InvalidSegmentsError, LineDetectorError
from runtime.pipeline.image import load_bgr, to_gray

BACKENDS: tuple[str, ...] = ("native", "pylsd", "opencv")


# --------------------------------------------------------------------------- availability

@lru_cache(maxsize=1)
def _pylsd_lib():
    """pylsd-nova's ctypes handle, or None where its bundled library does not load."""
    try:
        from pylsd.bindings.lsd_ctypes import lsdlib
    except (ImportError, OSError):
        return None
    return lsdlib


def _native_module():
    try:
        from custom_ops import lsd as lsd_native
    except ImportError:
        return None
    return lsd_native if lsd_native.available() else None


def available_backends() -> tuple[str, ...]:
    """The backends that run here, most faithful first."""
    found = {"native": _native_module() is not None, "pylsd": _pylsd_lib() is not None, "opencv": True}
    return tuple(name for name in BACKENDS if found[name])


def resolve_backend(backend: str = "auto") -> str:
    """The concrete backend ``backend`` stands for; raise LineDetectorError if it cannot run here."""
    if backend == "auto":
        return available_backends()[0]
    if backend not in BACKENDS:
        raise LineDetectorError(f"unknown line detector {backend!r}; choose auto or one of {BACKENDS}.")
    if backend not in available_backends():
        fix = {"native": f"build it with `{BUILD_COMMAND}`",
               "pylsd": "install pylsd-nova==1.2.1 (its bundled liblsd must load on this platform)"}[backend]
        raise LineDetectorError(f"line detector {backend!r} is not available here: {fix}, or use --lines opencv.")
    return backend


# --------------------------------------------------------------------------- input guards

# Smallest side, in pixels after LSD's sub-sampling by ``scale``, that each library takes.
# pylsd-nova's C code calls exit(1) on what it rejects, killing the whole process: measured
# over every H, W <= 12 (random, flat, ramp, checker and line images), it exits for a
# sub-sampled side of 0 ("new_image_double: invalid image size") and for a 2x2 sub-sampled
# image ("region2rect: region size <= 1"), so it gets 3. OpenCV's LSD asserts a non-empty
# image (an exception, not an exit). The native LSD takes any non-empty image.
MIN_SCALED_SIDE: dict[str, int] = {"pylsd": 3, "opencv": 1, "native": 0}
_C_INT_MAX = 2**31 - 1        # pylsd's library takes its sizes as C ints
PYLSD_MAX_VALUE = 1e6         # float gray values pylsd takes (uint16 range and more): it segfaulted at 1e100


def check_lsd_input(gray: np.ndarray, scale: float, backend: str) -> None:
    """Raise LineDetectorError unless ``backend``'s library can take ``gray`` at ``scale``.

    Called before the library, so that an image it would reject (or exit on) becomes this
    image's error instead of a crash of the batch.
    """
    if gray.ndim != 2 or gray.size == 0:
        raise LineDetectorError(f"the {backend} line detector needs a non-empty 2-D gray image, got shape "
                                f"{gray.shape}.")
    if not (isinstance(scale, numbers.Real) and math.isfinite(scale) and 0 < scale <= 1):
        raise LineDetectorError(f"LSD scale must be in (0, 1], got {scale!r}; the networks use {C.LSD_SCALE}.")
    h, w = gray.shape
    if backend == "pylsd" and max(h, w) > _C_INT_MAX:
        raise LineDetectorError(f"the {w}x{h} image is too large for pylsd's library; use the native backend.")
    need = MIN_SCALED_SIDE[backend]
    side = min(math.floor(h * scale), math.floor(w * scale))
    if side < need:
        raise LineDetectorError(
            f"the {w}x{h} image is too small for the {backend} line detector: at LSD scale {scale:g} its short "
            f"side becomes {side} px, and {backend} needs at least {need} px; no line segment can be found in it.")


# --------------------------------------------------------------------------- backends

def lsd_pylsd(gray: np.ndarray, scale: float = C.LSD_SCALE) -> np.ndarray:
    """pylsd-nova's ``lsd(gray, scale)`` with its default parameters → ``[N, 5]`` float64."""
    lib = _pylsd_lib()
    if lib is None:
        raise LineDetectorError("pylsd-nova's library does not load here; use the opencv or native backend.")
    img = np.ascontiguousarray(gray, dtype=np.float64)
    check_lsd_input(img, scale, "pylsd")
    floats = np.asarray(gray).dtype.kind not in "biu"
    if floats and not (np.isfinite(img).all() and np.abs(img).max() <= PYLSD_MAX_VALUE):
        # pylsd's library segfaulted on NaN, inf and random values of ±1e100 (1e6 … 1e20 ran clean)
        raise LineDetectorError(f"pylsd's library needs finite gray values of magnitude at most "
                                f"{PYLSD_MAX_VALUE:g}; this image has others. Use the native backend, which "
                                "treats them as undefined.")
    rows, cols = img.shape
    # The C library writes its result to a named text file ("count dim values..."), as pylsd does.
    fd, name = tempfile.mkstemp(prefix="sofi-edge-lsd-", suffix=".txt")
    os.close(fd)
    try:
        lib.lsdGet(img.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), ctypes.c_int(rows), ctypes.c_int(cols),
                   os.fsencode(name), ctypes.c_double(scale), ctypes.c_double(C.LSD_SIGMA_SCALE),
                   ctypes.c_double(C.LSD_ANG_TH), ctypes.c_double(C.LSD_QUANT), ctypes.c_double(C.LSD_EPS),
                   ctypes.c_double(C.LSD_DENSITY_TH), ctypes.c_int(C.LSD_N_BINS), ctypes.c_double(C.LSD_MAX_GRAD))
        tokens = Path(name).read_text().split()
    finally:
        os.remove(name)
    count, dim = int(tokens[0]), int(tokens[1])
    return np.array(tokens[2:], dtype=np.float64).reshape(count, dim)


@lru_cache(maxsize=16)
def _sampling_taps(n_in: int, scale: float, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """LSD's 1-D Gaussian sub-sampling as taps: source indices ``[n_out, k]`` and weights ``[n_out, k]``.

    Output sample x sits at input coordinate x/scale; the kernel (half-width
    ceil(σ·sqrt(6·ln 10)), 3 decades) is re-centred on that sub-pixel offset and
    normalised; indices outside the image reflect (…2 1 0 | 0 1 2…). The output
    length is floor(n_in·scale), as pylsd-nova's library computes it.
    """
    n_out = int(math.floor(n_in * scale))
    half = int(math.ceil(sigma * math.sqrt(2.0 * 3.0 * math.log(10.0))))
    taps = np.arange(2 * half + 1)
    xx = np.arange(n_out) / scale
    xc = np.floor(xx + 0.5)
    v = (taps[None, :] - (half + xx - xc)[:, None]) / sigma
    # libm's exp (not numpy's SIMD one) and a left-to-right sum keep the weights bit-equal to LSD's.
    arg = (-0.5 * v) * v
    e = np.array([math.exp(a) for a in arg.ravel()]).reshape(arg.shape)
    total = e[:, 0].copy()
    for t in range(1, e.shape[1]):
        total += e[:, t]
    weights = e / total[:, None]
    idx = np.mod(xc.astype(np.int64)[:, None] - half + taps[None, :], 2 * n_in)
    idx = np.where(idx >= n_in, 2 * n_in - 1 - idx, idx)
    return idx, weights


def gaussian_subsample(gray: np.ndarray, scale: float = C.LSD_SCALE,
                       sigma_scale: float = C.LSD_SIGMA_SCALE) -> np.ndarray:
    """LSD's separable Gaussian sub-sampling of ``gray`` ``[H, W]`` → float64 ``[floor(H·s), floor(W·s)]``."""
    sigma = sigma_scale / scale if scale < 1.0 else sigma_scale
    img = np.asarray(gray, dtype=np.float64)
    jx, wx = _sampling_taps(img.shape[1], float(scale), float(sigma))
    aux = np.zeros((img.shape[0], jx.shape[0]))
    for t in range(jx.shape[1]):           # over the ~11 kernel taps, not over pixels
        aux += img[:, jx[:, t]] * wx[:, t]
    jy, wy = _sampling_taps(img.shape[0], float(scale), float(sigma))
    out = np.zeros((jy.shape[0], aux.shape[1]))
    for t in range(jy.shape[1]):
        out += aux[jy[:, t], :] * wy[:, t][:, None]
    return out


def lsd_opencv(gray: np.ndarray, scale: float = C.LSD_SCALE) -> np.ndarray:
    """OpenCV's LSD on the LSD-sub-sampled, 8-bit-rounded image → ``[N, 4]`` float64, original pixels."""
    check_lsd_input(np.asarray(gray), scale, "opencv")
    small = gray if scale == 1.0 else gaussian_subsample(gray, scale)
    small = np.clip(np.rint(small), 0, 255).astype(np.uint8)
    detector = cv2.createLineSegmentDetector(cv2.LSD_REFINE_ADV, 1.0, C.LSD_SIGMA_SCALE, C.LSD_QUANT,
                                             C.LSD_ANG_TH, C.LSD_EPS, C.LSD_DENSITY_TH, C.LSD_N_BINS)
    found = detector.detect(small)[0]
    if found is None:
        return np.zeros((0, 4))
    # OpenCV already adds the +0.5 pixel-centre offset; only the sub-sampling is undone here.
    return found.reshape(-1, 4).astype(np.float64) / scale


def lsd_native(gray: np.ndarray, scale: float = C.LSD_SCALE) -> np.ndarray:
    """The project's own LSD (``custom_ops.lsd``) → ``[N, 5]`` float64, original pixels."""
    module = _native_module()
    if module is None:
        raise LineDetectorError(f"the native LSD is not built; run `{BUILD_COMMAND}`.")
    check_lsd_input(np.asarray(gray), scale, "native")
    return module.detect(np.asarray(gray, dtype=np.float64), scale=scale)


_RUN = {"native": lsd_native, "pylsd": lsd_pylsd, "opencv": lsd_opencv}


# --------------------------------------------------------------------------- public API

MAX_SEGMENT_COORD: float = 1e7     # px; float32 still holds whole pixels exactly, and far beyond any image


def check_segments(raw: object) -> np.ndarray:
    """Segments a caller passes in (e.g. read from a file) as float64 ``[N, ≥4]``, every row checked.

    Raises InvalidSegmentsError (a ValueError) for anything but a numeric ``[N, ≥4]`` array of finite
    coordinates within ±MAX_SEGMENT_COORD: they feed the network's line queries, where one NaN or inf would
    spread to every output, and the classical fit, whose sampling they would skew.
    """
    try:
        raw = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:   # ragged lists, a dict, an int beyond float64
        raise InvalidSegmentsError(f"segments must be a numeric [N, 4] array (x1, y1, x2, y2): {exc}") from None
    if raw.size == 0:
        return np.zeros((0, 4))
    if raw.ndim != 2 or raw.shape[1] < 4:
        raise InvalidSegmentsError(f"segments must be [N, 4] (x1, y1, x2, y2), got shape {raw.shape}.")
    coords = raw[:, :4]
    bad = ~(np.abs(coords) <= MAX_SEGMENT_COORD).all(axis=1)          # NaN fails the comparison too
    if bad.any():
        row = int(np.argmax(bad))
        raise InvalidSegmentsError(f"segment {row} has coordinates {coords[row].tolist()}: every coordinate "
                                   f"must be finite and within ±{MAX_SEGMENT_COORD:g} px ({int(bad.sum())} such rows).")
    return raw


def filter_segments(raw: np.ndarray, min_length: float = C.MIN_LINE_LENGTH) -> np.ndarray:
    """Rows of ``raw`` ``[N, ≥4]`` longer than ``min_length`` (strict), first 4 columns, as float32 ``[M, 4]``;
    ``raw`` is checked by ``check_segments`` first."""
    raw = check_segments(raw)
    length = np.hypot(raw[:, 2] - raw[:, 0], raw[:, 3] - raw[:, 1])
    return raw[length > min_length, :4].astype(np.float32)


def detect_segments(image: np.ndarray | str | Path, backend: str = "auto", *,
                    min_length: float = C.MIN_LINE_LENGTH, return_backend: bool = False):
    """Line segments of ``image`` (BGR/gray uint8 array or path) → float32 ``[N, 4]`` ``x1,y1,x2,y2`` px.

    LSD at scale 0.5 on the full-resolution gray image, segments longer than
    ``min_length``, in detection order. With ``return_backend=True`` returns
    ``(segments, backend_name)``, naming the backend ``auto`` chose.
    """
    name = resolve_backend(backend)
    arr = image if isinstance(image, np.ndarray) and image.ndim == 2 else load_bgr(image)
    if arr.dtype != np.uint8:
        raise ImageReadError(f"gray image has dtype {arr.dtype}; pass uint8 (as cv2.imread gives).")
    segments = filter_segments(_RUN[name](to_gray(arr)), min_length)
    return (segments, name) if return_backend else segments
