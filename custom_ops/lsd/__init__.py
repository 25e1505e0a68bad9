"""ctypes binding of the project's own LSD (``custom_ops/lsd``), pylsd-nova's ``lsd()`` without its overheads.

The library reproduces pylsd-nova 1.2.1 (LSD 1.5) segment for segment; this
module passes the image as a float64 buffer (no copy when it already is one)
and gets the segments back as an array, instead of pylsd's Python list and
temporary text file. Build the library with ``python -m custom_ops.build``.
Needs numpy only (no torch, no onnxruntime).
"""
from __future__ import annotations

import ctypes

import numpy as np

from custom_ops.errors import CustomOpLibraryError, LineDetectorError
from custom_ops.lsd import defaults as C
from custom_ops.paths import BUILD_COMMAND

_LIB_NAME = "lsd"
_ERR_INVALID, _ERR_MEMORY, _ERR_TOO_LARGE = 1, 2, 3


class _Params(ctypes.Structure):
    """Mirror of ``LsdParams`` in custom_ops/lsd/lsd.h."""

    _fields_ = [("scale", ctypes.c_double), ("sigma_scale", ctypes.c_double), ("quant", ctypes.c_double),
                ("ang_th", ctypes.c_double), ("log_eps", ctypes.c_double), ("density_th", ctypes.c_double),
                ("n_bins", ctypes.c_int32), ("max_grad", ctypes.c_double)]


_lib: ctypes.CDLL | None = None  # loaded once; a failed load is retried (the library may be built later)


def _library() -> ctypes.CDLL | None:
    """The loaded library with its signatures declared, or None where it is not built."""
    global _lib
    if _lib is not None:
        return _lib
    try:
        from custom_ops.msda import library_path

        lib = ctypes.CDLL(str(library_path(_LIB_NAME)))
    except (ImportError, OSError, CustomOpLibraryError):
        return None
    lib.lsd_detect.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64, ctypes.POINTER(_Params),
                               ctypes.POINTER(ctypes.POINTER(ctypes.c_double)), ctypes.POINTER(ctypes.c_int64)]
    lib.lsd_detect.restype = ctypes.c_int
    lib.lsd_free.argtypes = [ctypes.POINTER(ctypes.c_double)]
    lib.lsd_free.restype = None
    lib.lsd_error_string.argtypes = [ctypes.c_int]
    lib.lsd_error_string.restype = ctypes.c_char_p
    _lib = lib
    return lib


def available() -> bool:
    """Whether the native LSD library is built and loads here."""
    return _library() is not None


# Accepted range of each parameter: (low, high, low inclusive, high inclusive). Beyond the
# library's own validity rules these bound the memory a caller can ask for (with the library's
# own cap on up-sampling, 2^27 pixels): n_bins sizes two arrays of that many entries, and the
# Gaussian kernel's cost grows with sigma_scale (1e4 took 54 s on 640x480). They do not bound the
# time of every combination: ang_th=90 with density_th=1 grows about quadratically with the
# pixels. Defaults sit well inside every range.
PARAM_RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "scale": (0.0, 64.0, False, True),
    "sigma_scale": (0.0, 10.0, False, True),
    "quant": (0.0, 1000.0, False, True),
    "ang_th": (0.0, 180.0, False, False),
    "eps": (-1000.0, 1000.0, True, True),
    "density_th": (0.0, 1.0, True, True),
    "n_bins": (1, 2**20, True, True),
    "max_grad": (0.0, 1e9, False, True),
}


def check_params(**params: float) -> dict[str, float]:
    """The parameters as floats (n_bins as int), or LineDetectorError naming the first one out of range."""
    out: dict[str, float] = {}
    for name, value in params.items():
        lo, hi, lo_in, hi_in = PARAM_RANGES[name]
        interval = f"{'[' if lo_in else '('}{lo:g}, {hi:g}{']' if hi_in else ')'}"
        is_int = name == "n_bins"
        kinds = (int, np.integer) if is_int else (int, float, np.integer, np.floating)
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, kinds):
            raise LineDetectorError(f"LSD parameter {name} must be {'an integer' if is_int else 'a number'} in "
                                    f"{interval}, got {value!r}")
        v = int(value) if is_int else float(value)
        inside = (lo <= v if lo_in else lo < v) and (v <= hi if hi_in else v < hi)
        if not inside:          # NaN fails both comparisons
            raise LineDetectorError(f"LSD parameter {name} must be in {interval}, got {value!r}")
        out[name] = v
    return out


def _as_image(gray: np.ndarray) -> np.ndarray:
    """``gray`` ``[H, W]`` as an aligned C-contiguous float64 array, copied only when it is not one already.

    A contiguous float64 view at an odd address (e.g. of a byte buffer) is copied too: C
    reads it as ``double*``, and a misaligned one is undefined behaviour.
    """
    gray = np.asarray(gray)
    if gray.ndim != 2 or gray.size == 0:
        raise LineDetectorError(f"LSD needs a non-empty 2-D gray image, got shape {gray.shape}; "
                                f"convert colour images with cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)")
    if not (np.issubdtype(gray.dtype, np.number) or gray.dtype == np.bool_) or np.iscomplexobj(gray):
        raise LineDetectorError(f"LSD needs a real-valued gray image, got dtype {gray.dtype}; "
                                f"pass uint8 or float gray levels")
    return np.require(gray, dtype=np.float64, requirements=["C_CONTIGUOUS", "ALIGNED"])


def detect(gray: np.ndarray, *, scale: float = C.LSD_SCALE, sigma_scale: float = C.LSD_SIGMA_SCALE,
           ang_th: float = C.LSD_ANG_TH, quant: float = C.LSD_QUANT, eps: float = C.LSD_EPS,
           density_th: float = C.LSD_DENSITY_TH, n_bins: int = C.LSD_N_BINS,
           max_grad: float = C.LSD_MAX_GRAD) -> np.ndarray:
    """LSD segments of ``gray`` ``[H, W]`` → float64 ``[N, 5]`` x1, y1, x2, y2, width.

    Same parameters, meaning and output as pylsd-nova's ``lsd()`` (coordinates
    in ``gray``'s pixels, origin at the centre of pixel (0, 0); ``eps`` is the
    threshold on -log10(NFA)), in detection order. Raises ``LineDetectorError``
    when the library is not built or an argument is invalid (``PARAM_RANGES``; the
    message names the parameter).
    """
    lib = _library()
    if lib is None:
        raise LineDetectorError(f"the native LSD library is not built; build it with `{BUILD_COMMAND}` "
                                "(needs a C++17 compiler), or use another line-detector backend")
    image = _as_image(gray)
    v = check_params(scale=scale, sigma_scale=sigma_scale, quant=quant, ang_th=ang_th, eps=eps,
                     density_th=density_th, n_bins=n_bins, max_grad=max_grad)
    params = _Params(v["scale"], v["sigma_scale"], v["quant"], v["ang_th"], v["eps"], v["density_th"],
                     v["n_bins"], v["max_grad"])
    out = ctypes.POINTER(ctypes.c_double)()
    count = ctypes.c_int64(0)
    code = lib.lsd_detect(image.ctypes.data, image.shape[1], image.shape[0], ctypes.byref(params),
                          ctypes.byref(out), ctypes.byref(count))
    if code != 0:
        raise LineDetectorError(_error_message(lib, code, image.shape, params))
    if count.value == 0:
        return np.zeros((0, 5), np.float64)
    try:
        return np.ctypeslib.as_array(out, shape=(count.value, 5)).copy()
    finally:
        lib.lsd_free(out)


def _error_message(lib: ctypes.CDLL, code: int, shape: tuple[int, ...], params: _Params) -> str:
    """What went wrong in the library, and what to change."""
    what = lib.lsd_error_string(code).decode()
    if code == _ERR_INVALID:
        return (f"native LSD rejected its parameters ({what}): need scale > 0, sigma_scale > 0, quant > 0, "
                f"0 < ang_th < 180, 0 <= density_th <= 1, n_bins > 0, max_grad > 0, finite eps; got "
                f"scale={params.scale}, sigma_scale={params.sigma_scale}, quant={params.quant}, "
                f"ang_th={params.ang_th}, density_th={params.density_th}, n_bins={params.n_bins}, "
                f"max_grad={params.max_grad}, eps={params.log_eps}")
    if code in (_ERR_MEMORY, _ERR_TOO_LARGE):
        return (f"native LSD could not process a {shape[1]}x{shape[0]} image at scale {params.scale} ({what}); "
                f"downscale the image or lower `scale`")
    return f"native LSD failed ({what}, code {code}); please report this with the image that caused it"
