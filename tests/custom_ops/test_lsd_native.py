"""The native LSD (custom_ops/lsd + custom_ops.lsd) against pylsd-nova, known geometry and degenerate input."""
from __future__ import annotations

import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import pytest
from skimage import data

from custom_ops.build import LSD_DIR, build_library
from runtime import constants as C
from custom_ops import lsd as lsd_native
from runtime.errors import LineDetectorError
from tests.support import REPO

ROOT = REPO
PHOTOS = ("rocket", "motorcycle_left", "brick", "camera", "coffee")
# pylsd writes its segments through a text file with 6 decimals
PYLSD_ROUNDING = 1e-6


@pytest.fixture(scope="session", autouse=True)
def native_lsd() -> Path:
    """Build the library where custom_ops.lsd looks for it."""
    path = build_library("lsd", sorted(LSD_DIR.glob("*.cc")), ort_headers=False)
    assert lsd_native.available()
    return path


@pytest.fixture(scope="session")
def pylsd():
    """pylsd-nova's ``lsd``; its bundled library is x86-64/macOS/Windows only."""
    return pytest.importorskip("pylsd", reason="pylsd-nova's prebuilt library does not load here").lsd


@lru_cache(maxsize=None)
def gray(name: str) -> np.ndarray:
    """A scikit-image photo as a user gets it: RGB -> BGR -> COLOR_BGR2GRAY, gray photos as they are."""
    img = data.stereo_motorcycle()[0] if name == "motorcycle_left" else getattr(data, name)()
    if img.ndim == 2:
        return img
    return cv2.cvtColor(np.ascontiguousarray(img[:, :, ::-1]), cv2.COLOR_BGR2GRAY)


def assert_same_segments(got: np.ndarray, want: np.ndarray) -> None:
    """Same segments in the same order, up to pylsd's 6-decimal text rounding."""
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=PYLSD_ROUNDING)


# ------------------------------------------------------------------ against pylsd-nova

@pytest.mark.parametrize("name", PHOTOS)
def test_photos_equal_pylsd_nova(name, pylsd):
    g = gray(name)
    want = pylsd(g.astype(np.float64), scale=0.5)
    got = lsd_native.detect(g)
    assert got.dtype == np.float64 and got.flags.c_contiguous
    assert len(want) > 90
    assert_same_segments(got, want)


@pytest.mark.parametrize("name, params", [
    ("rocket", dict(scale=1.0)),
    ("camera", dict(scale=0.8)),
    ("text", dict(scale=0.3, ang_th=30.0)),
    ("coins", dict(scale=0.5, density_th=0.0, eps=-2.0)),
    ("camera", dict(scale=0.5, n_bins=16)),   # lowest bin holds defined pixels here
    ("coffee", dict(scale=0.6, quant=1.0, max_grad=100.0)),
])
def test_other_parameters_equal_pylsd_nova(name, params, pylsd):
    g = gray(name).astype(np.float64)
    want = pylsd(g, **params)
    assert len(want) > 10
    assert_same_segments(lsd_native.detect(g, **params), want)


def test_defaults_are_pylsd_calls_at_training_time(pylsd):
    g = gray("brick").astype(np.float64)
    assert_same_segments(lsd_native.detect(g), pylsd(g, scale=C.LSD_SCALE))


# ------------------------------------------------------------------ known geometry

def test_rectangle_edges_at_scale_1_are_exact():
    # Dark rectangle on pixels [50, 150) x [60, 240): with pixel centres at integer
    # coordinates its sides lie at x = 59.5, 239.5 and y = 49.5, 149.5. The corner pixel
    # of each side has a diagonal gradient, so each side stops one pixel short of a corner.
    img = np.full((200, 300), 200.0)
    img[50:150, 60:240] = 50.0
    got = lsd_native.detect(img, scale=1.0)
    want = np.array([[59.5, 148.5, 59.5, 50.5, 1.0],
                     [60.5, 49.5, 238.5, 49.5, 1.0],
                     [238.5, 149.5, 60.5, 149.5, 1.0],
                     [239.5, 50.5, 239.5, 148.5, 1.0]])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def assert_rectangle_sides(got: np.ndarray, top: int, bottom: int, left: int, right: int) -> None:
    """``got`` holds the 4 sides of a rectangle filling pixel rows [top, bottom), columns [left, right),
    as detected at the default scale 0.5."""
    assert got.shape == (4, 5)
    vertical = np.abs(got[:, 0] - got[:, 2]) < np.abs(got[:, 1] - got[:, 3])
    assert vertical.sum() == 2
    across = np.where(vertical[:, None], got[:, [0, 2]], got[:, [1, 3]])
    want = np.where(vertical, np.where(across[:, 0] < (left + right) / 2, left, right),
                    np.where(across[:, 0] < (top + bottom) / 2, top, bottom)) - 0.5
    # the blur (sigma 1.2 sub-sampled pixels) keeps each side within 0.1 px of its place
    np.testing.assert_allclose(across, np.repeat(want[:, None], 2, 1), atol=0.1)
    ends = np.sort(np.where(vertical[:, None], got[:, [1, 3]], got[:, [0, 2]]), axis=1)
    corners = np.where(vertical[:, None], [[top - 0.5, bottom - 0.5]], [[left - 0.5, right - 0.5]])
    # each end within 1.5 sub-sampled pixels (3 px) of its corner, inside the side
    inset = np.array([1, -1]) * (ends - corners)
    assert ((inset >= 0) & (inset <= 1.5 / C.LSD_SCALE)).all()
    # the region is 2 sub-sampled pixels wide, about 4 original px
    np.testing.assert_allclose(got[:, 4], 4.0, atol=0.1)


def test_rectangle_edges_at_scale_half_lie_on_the_sides():
    img = np.full((200, 300), 200.0)
    img[50:150, 60:240] = 50.0
    assert_rectangle_sides(lsd_native.detect(img), 50, 150, 60, 240)


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_antialiased_oblique_edge_is_on_its_line(scale):
    # edge y = 0.5 x + 40 (pixel centres at integers), antialiased over one pixel,
    # running from the left border (x = 0) to the bottom-right border (x = 300)
    yy, xx = np.mgrid[0:200, 0:300].astype(np.float64)
    dist = (yy - 0.5 * xx - 40.0) / np.hypot(1.0, 0.5)
    img = 50.0 + 150.0 * np.clip(dist + 0.5, 0.0, 1.0)
    got = lsd_native.detect(img, scale=scale)
    assert got.shape == (1, 5)
    x = got[0, [0, 2]]
    y = got[0, [1, 3]]
    np.testing.assert_allclose((y - 0.5 * x - 40.0) / np.hypot(1.0, 0.5), 0.0, atol=0.02)
    # the segment spans the image: ends within 1.5 sub-sampled pixels of x = 0 and x = 299
    np.testing.assert_allclose(np.sort(x), [0.0, 299.0], atol=1.5 / scale)


def test_uint8_and_float_input_give_the_same_segments():
    g = gray("camera")
    np.testing.assert_array_equal(lsd_native.detect(g), lsd_native.detect(g.astype(np.float64)))


def test_strided_input_gives_the_same_segments_as_a_copy():
    g = gray("coffee").astype(np.float64)
    view = g[::2, 1::2]
    assert not view.flags.c_contiguous
    np.testing.assert_array_equal(lsd_native.detect(view), lsd_native.detect(view.copy()))


def test_float64_contiguous_input_is_not_copied():
    g = np.ascontiguousarray(gray("camera"), dtype=np.float64)
    assert lsd_native._as_image(g) is g


# ------------------------------------------------------------------ degenerate input

@pytest.mark.parametrize("shape", [(1, 1), (1, 2), (2, 1), (2, 2), (3, 3), (1, 5000), (5000, 1), (2, 5000)])
@pytest.mark.parametrize("scale", [0.5, 1.0])
def test_tiny_and_thin_images_have_no_segments(shape, scale):
    img = np.random.default_rng(0).uniform(0, 255, shape)
    got = lsd_native.detect(img, scale=scale)
    assert got.shape == (0, 5) and got.dtype == np.float64


@pytest.mark.parametrize("value", [0.0, 255.0])
def test_blank_image_has_no_segments(value):
    assert lsd_native.detect(np.full((480, 640), value)).shape == (0, 5)


@pytest.mark.parametrize("direction", [(1.0, 0.0), (1.0, 1.0)])
def test_constant_gradient_across_the_long_side_has_no_segment(direction, pylsd):
    # every pixel is aligned, so the whole 320x240 image is one region; its rectangle
    # runs along the long side, across the level lines, and fails validation
    yy, xx = np.mgrid[0:240, 320:0:-1].astype(np.float64)
    ramp = 20.0 * (direction[0] * xx + direction[1] * yy)
    got = lsd_native.detect(ramp)
    assert got.shape == (0, 5)
    assert_same_segments(got, pylsd(ramp, scale=0.5))


def test_constant_gradient_along_the_short_side_is_one_image_wide_segment(pylsd):
    # level lines run along the long side: the whole image is one horizontal "segment"
    # through its middle, as wide as the image is high (less the borders the 2x2
    # gradient and the symmetric boundary leave undefined)
    ramp = np.repeat(20.0 * np.arange(240.0)[:, None], 320, axis=1)
    got = lsd_native.detect(ramp)
    np.testing.assert_allclose(got, [[317.0, 119.215, 1.0, 119.215, 236.0]], atol=1e-3)
    assert_same_segments(got, pylsd(ramp, scale=0.5))


def test_huge_image_is_detected_in_full():
    img = np.zeros((3000, 4000), np.uint8)
    img[1000:2000, 1000:3000] = 255
    assert_rectangle_sides(lsd_native.detect(img), 1000, 2000, 1000, 3000)


def test_non_finite_and_extreme_gray_levels_do_not_crash():
    step = np.zeros((100, 100))
    step[:, 50:] = np.nan
    assert lsd_native.detect(step).shape == (0, 5)
    step[:, 50:] = np.inf
    assert lsd_native.detect(step).shape == (0, 5)
    step[:, 50:] = 1e200          # gradient overflows: no defined angle
    assert lsd_native.detect(step).shape == (0, 5)
    step[:, 50:] = 1e150
    got = lsd_native.detect(step)
    assert got.shape == (1, 5) and np.isfinite(got).all()
    np.testing.assert_allclose(got[0, [0, 2]], 49.5, atol=0.5)


def test_image_too_large_for_the_scale_is_an_error():
    with pytest.raises(LineDetectorError, match="lower `scale`"):
        lsd_native.detect(np.zeros((1000, 1000)), scale=64.0)   # the largest scale, 64000^2 px
    # Up-sampled to more than 2^27 pixels (and more than the image's own): ~5 GB of working arrays, refused
    # before any is allocated; up-sampling within the bound runs.
    with pytest.raises(LineDetectorError, match=r"\(image too large\); downscale the image or lower `scale`"):
        lsd_native.detect(np.zeros((200, 200)), scale=64.0)
    assert lsd_native.detect(np.zeros((100, 100)), scale=8.0).shape == (0, 5)


@pytest.mark.parametrize("params", [dict(scale=0.0), dict(scale=-1.0), dict(ang_th=0.0), dict(ang_th=180.0),
                                    dict(density_th=1.5), dict(quant=0.0),
                                    dict(sigma_scale=float("nan")), dict(eps=float("inf")), dict(max_grad=0.0)])
def test_invalid_parameters_are_errors(params):
    (name,) = params
    with pytest.raises(LineDetectorError, match=f"LSD parameter {name} must be in"):
        lsd_native.detect(np.zeros((10, 10)), **params)


@pytest.mark.parametrize("params, message", [
    (dict(n_bins=2**21), r"n_bins must be in \[1, 1.04858e\+06\]"),
    (dict(n_bins=2**31), r"n_bins must be in"),
    (dict(n_bins=1.5), r"n_bins must be an integer"),
    (dict(sigma_scale=1e4), r"sigma_scale must be in \(0, 10\]"),
    (dict(quant="2"), r"quant must be a number"),
    (dict(scale=True), r"scale must be a number"),
    (dict(eps=-1e9), r"eps must be in \[-1000, 1000\]"),
    (dict(max_grad=float("inf")), r"max_grad must be in"),
    (dict(density_th=-0.1), r"density_th must be in \[0, 1\]"),
])
def test_parameter_ranges_name_the_parameter(params, message):
    # Checked before any memory is allocated: n_bins = 2^31 once meant two 16 GiB buffers, and
    # sigma_scale = 1e4 a minute of work on a 640x480 image.
    with pytest.raises(LineDetectorError, match=message):
        lsd_native.detect(np.zeros((480, 640)), **params)
    bounds = lsd_native.PARAM_RANGES
    edge = {"n_bins": bounds["n_bins"][1], "sigma_scale": bounds["sigma_scale"][1], "density_th": 0.0}
    assert lsd_native.detect(np.zeros((48, 64)), **edge).shape == (0, 5)     # the limits themselves are valid


def test_misaligned_float64_buffer_is_copied_and_gives_the_same_segments():
    g = np.ascontiguousarray(gray("coffee"), dtype=np.float64)
    raw = np.zeros(g.nbytes + 1, np.uint8)
    odd = raw[1:].view(np.float64).reshape(g.shape)       # contiguous, at an odd address
    odd[:] = g
    assert odd.flags.c_contiguous and not odd.flags.aligned
    image = lsd_native._as_image(odd)
    assert image.flags.aligned and image.ctypes.data % 8 == 0
    np.testing.assert_array_equal(lsd_native.detect(odd), lsd_native.detect(g))


@pytest.mark.parametrize("n_bins", [0, -1, 2**31])
def test_n_bins_outside_int32_range_is_an_error(n_bins):
    with pytest.raises(LineDetectorError, match="n_bins"):
        lsd_native.detect(np.zeros((10, 10)), n_bins=n_bins)


@pytest.mark.parametrize("img", [np.zeros((0, 10)), np.zeros(10), np.zeros((4, 4, 3)),
                                 np.array([["a", "b"], ["c", "d"]])])
def test_unusable_arrays_are_errors(img):
    with pytest.raises(LineDetectorError, match="gray"):
        lsd_native.detect(img)


def test_binding_imports_neither_torch_nor_onnxruntime():
    code = ("import sys, numpy as np; from custom_ops import lsd as lsd_native; "
            "assert lsd_native.available(); lsd_native.detect(np.zeros((8, 8))); "
            "bad = {'torch', 'onnxruntime'} & set(sys.modules); assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)
