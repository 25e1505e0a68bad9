"""Range checks of the options a caller sets: onnxruntime threads, the pixel limit, and the finite
number that every numeric option (a focal, a principal point, an EXIF reading built by hand) must be.

Each check returns the value to use or raises InvalidOptionError naming the option, so that a
typo such as ``--threads 100000`` fails at once instead of starting that many threads.
"""
from __future__ import annotations

import math
import numbers
import os

from runtime.errors import InvalidOptionError

THREADS_PER_CORE: int = 4        # beyond this oversubscription only slows onnxruntime down
MIN_PIXELS: int = 64 * 64        # smaller limits would refuse any image the networks can use


def max_threads() -> int:
    """The largest ``threads`` accepted here: THREADS_PER_CORE × the CPUs this process may use."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return THREADS_PER_CORE * max(1, cores)


def check_threads(threads: int | None) -> int | None:
    """``threads`` if it is None/0 (onnxruntime's default) or in [1, max_threads()]."""
    if threads is None:
        return None
    if not is_integer(threads):
        raise InvalidOptionError(f"threads must be an integer, got {threads!r}")
    limit = max_threads()
    if not 0 <= threads <= limit:
        raise InvalidOptionError(f"threads must be between 1 and {limit} ({THREADS_PER_CORE} per available CPU), "
                            f"or 0 for onnxruntime's default; got {threads}")
    return int(threads) or None


def check_max_pixels(max_pixels: int | float | None) -> int | None:
    """``max_pixels`` as an int >= MIN_PIXELS; None (or 0) turns the limit off."""
    if max_pixels is None or (not isinstance(max_pixels, bool) and max_pixels == 0):
        return None
    if isinstance(max_pixels, bool) or not isinstance(max_pixels, numbers.Real) or not (
            MIN_PIXELS <= max_pixels < 2**62):
        raise InvalidOptionError(f"max_pixels must be a pixel count between {MIN_PIXELS} and 2^62 (0 or None: no "
                            f"limit), got {max_pixels!r}")
    return int(max_pixels)


def is_integer(value: object) -> bool:
    """Whether ``value`` is an integer (numpy's too), and not a bool (which Python counts as one)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def finite_float(value) -> float | None:
    """``value`` (a real number, not a bool) as a finite float, or None (also for ints beyond float's range)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return None
    try:
        v = float(value)
    except OverflowError:
        return None
    return v if math.isfinite(v) else None
