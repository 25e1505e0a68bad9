"""Fuzz the native LSD (``custom_ops.lsd.detect``) with odd images and parameters (atheris).

Shapes from 1×1 up, gray levels including NaN, ±inf and 1e300, misaligned and strided
buffers, parameters inside and outside their ranges: every call must return finite
``[N, 5]`` segments inside the image or raise LineDetectorError. Run under the
sanitizer build (tests/sanitize/run.sh). Usage (from the checkout's root): python -m tests.sanitize.fuzz_lsd -max_total_time=60
"""
from __future__ import annotations

import sys

import atheris

import numpy as np  # noqa: E402

with atheris.instrument_imports():
    from custom_ops import lsd
    from runtime.errors import LineDetectorError

SPECIAL = [np.nan, np.inf, -np.inf, 1e300, -1e300, 1e-300, 0.0, 255.0]
PARAM_VALUES = {"scale": [0.5, 1.0, 0.1, 0.0, -1.0, 64.0, 65.0, np.nan], "sigma_scale": [0.6, 10.0, 0.0, 11.0, np.inf],
                "quant": [2.0, 0.0, 1e3], "ang_th": [22.5, 0.0, 179.9, 180.0], "eps": [0.0, -2.0, 1e3, np.nan],
                "density_th": [0.7, 0.0, 1.0, 1.1], "n_bins": [1024, 1, 0, 2**20, 2**20 + 1],
                "max_grad": [255.0, 1e-9, 0.0, 1e9]}

if not lsd.available():
    sys.exit("the native LSD library is not built: python -m custom_ops.build")


@atheris.instrument_func
def one_input(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    h, w = fdp.ConsumeIntInRange(1, 48), fdp.ConsumeIntInRange(1, 48)
    kind = fdp.ConsumeIntInRange(0, 3)
    if kind == 0:
        img = np.frombuffer(fdp.ConsumeBytes(h * w).ljust(h * w, b"\0"), np.uint8).reshape(h, w).astype(np.float64)
    elif kind == 1:                               # blocks: long straight edges
        img = np.kron(np.frombuffer(fdp.ConsumeBytes(16).ljust(16, b"\0"), np.uint8).reshape(4, 4),
                      np.ones((12, 12)))[:h, :w].astype(np.float64)
        img = np.pad(img, ((0, h - img.shape[0]), (0, w - img.shape[1])))
    elif kind == 2:                               # a float64 view at an odd address
        raw = np.zeros(h * w * 8 + 1, np.uint8)
        img = raw[1:].view(np.float64).reshape(h, w)
        img[:] = np.add.outer(np.arange(h), np.arange(w)) * fdp.ConsumeFloatInRange(-50.0, 50.0)
    else:                                         # strided view
        img = np.linspace(0, 255, 4 * h * w).reshape(2 * h, 2 * w)[::2, 1::2]
    for _ in range(fdp.ConsumeIntInRange(0, 4)):
        img[fdp.ConsumeIntInRange(0, h - 1), fdp.ConsumeIntInRange(0, w - 1)] = SPECIAL[fdp.ConsumeIntInRange(0, 7)]
    params = {}
    for name, values in PARAM_VALUES.items():
        if fdp.ConsumeIntInRange(0, 7) == 0:
            params[name] = values[fdp.ConsumeIntInRange(0, len(values) - 1)]
    if params.get("scale", 0.5) > 4.0:
        params["scale"] = 4.0                     # larger is valid but only slow
    try:
        segs = lsd.detect(img, **params)
    except LineDetectorError:
        return
    assert segs.ndim == 2 and segs.shape[1] == 5 and segs.dtype == np.float64
    assert np.isfinite(segs).all(), segs
    # An endpoint lies on the rectangle's centre line within half its width of a region pixel
    # (plus a sub-sampled pixel mapped back to the input).
    margin = (segs[:, 4:5] / 2 + 2 / params.get("scale", 0.5) + 1) * np.ones((1, 2))
    xs, ys = segs[:, [0, 2]], segs[:, [1, 3]]
    assert ((xs >= -margin) & (xs <= w - 1 + margin)).all(), (segs, h, w, params)
    assert ((ys >= -margin) & (ys <= h - 1 + margin)).all(), (segs, h, w, params)


if __name__ == "__main__":
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()
