"""Line detection: the pylsd backend is pylsd-nova exactly; the opencv fallback's agreement is measured."""
from __future__ import annotations


import cv2
import numpy as np
import pytest
from pylsd import lsd

from runtime import constants as C
from runtime import detect_segments
from runtime.errors import ImageReadError, LineDetectorError
from runtime.pipeline.lines import available_backends, gaussian_subsample, lsd_opencv, resolve_backend
from tests.support.photos import photo

PHOTOS = ("rocket", "motorcycle_left", "brick", "camera", "coffee")
# Measured (docs/lsd.md, the backends' table): the fraction of pylsd's segments that the opencv
# backend finds with both endpoints within 1 px, per photo; the test holds each photo to it.
OPENCV_RECALL_FLOOR = {"rocket": 0.48, "motorcycle_left": 0.49, "brick": 0.82, "camera": 0.52, "coffee": 0.33}


def gray(name: str) -> np.ndarray:
    img = photo(name)
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def longer_than_10(raw: np.ndarray) -> np.ndarray:
    length = np.hypot(raw[:, 2] - raw[:, 0], raw[:, 3] - raw[:, 1])
    return raw[length > C.MIN_LINE_LENGTH, :4]


def official(name: str) -> np.ndarray:
    """What the official pipeline keeps: pylsd-nova lsd(gray, scale=0.5), length > 10 px, x1,y1,x2,y2."""
    return longer_than_10(lsd(gray(name), scale=0.5)).astype(np.float32)


def agreement(ref: np.ndarray, got: np.ndarray, tol: float = 1.0) -> tuple[float, float]:
    """(recall, precision): fractions of ``ref``/``got`` segments with a counterpart within ``tol`` px
    at both endpoints, in either direction."""
    ref, got = ref.astype(np.float64), got.astype(np.float64)
    same = np.abs(ref[:, None, :] - got[None, :, :]).max(-1)
    flipped = np.abs(ref[:, None, :] - got[None, :, [2, 3, 0, 1]]).max(-1)
    d = np.minimum(same, flipped)
    return float((d.min(1) <= tol).mean()), float((d.min(0) <= tol).mean())


@pytest.mark.parametrize("name", PHOTOS)
def test_pylsd_backend_equals_pylsd_nova(name):
    got = detect_segments(photo(name), backend="pylsd")
    want = official(name)
    assert got.dtype == np.float32 and got.shape[1] == 4 and len(got) > 50
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("name", PHOTOS)
def test_subsampling_is_lsds_own(name):
    # LSD at scale 1 on our float64 sub-sampled image reproduces LSD at scale 0.5: the Gaussian
    # sub-sampling done here is the one inside pylsd-nova's library.
    small = gaussian_subsample(gray(name), C.LSD_SCALE)
    raw = lsd(small, scale=1.0)
    raw[:, :4] /= C.LSD_SCALE
    # pylsd prints 6 decimals, before (scale 0.5) or after (here) the division by the scale.
    np.testing.assert_allclose(longer_than_10(raw), longer_than_10(lsd(gray(name), scale=0.5)), rtol=0, atol=1.5e-6)


@pytest.mark.parametrize("name", PHOTOS)
def test_opencv_backend_agreement(name):
    got = detect_segments(photo(name), backend="opencv")
    recall, precision = agreement(official(name), got)
    print(f"{name}: opencv vs pylsd: {len(got)} vs {len(official(name))} segments, "
          f"recall {recall:.1%}, precision {precision:.1%}")
    assert recall >= OPENCV_RECALL_FLOOR[name]
    assert np.all(np.hypot(got[:, 2] - got[:, 0], got[:, 3] - got[:, 1]) > C.MIN_LINE_LENGTH)


def test_auto_backend_names_itself_and_paths_work(tmp_path):
    path = tmp_path / "camera.png"
    cv2.imwrite(str(path), photo("camera"))
    segs, backend = detect_segments(path, return_backend=True)
    assert backend == available_backends()[0] == resolve_backend("auto")
    assert backend in ("native", "pylsd")        # pylsd-nova is a dependency, so never the fallback here
    if backend == "pylsd":
        np.testing.assert_array_equal(segs, official("camera"))


def test_gray_and_colour_inputs_agree():
    bgr = photo("coffee")
    np.testing.assert_array_equal(detect_segments(bgr, "pylsd"), detect_segments(gray("coffee"), "pylsd"))


def test_flat_image_has_no_segments_and_bad_inputs_are_clear(tmp_path):
    assert detect_segments(np.full((200, 300), 128, np.uint8), "pylsd").shape == (0, 4)
    assert lsd_opencv(np.full((200, 300), 128, np.uint8)).shape == (0, 4)
    with pytest.raises(LineDetectorError, match="unknown line detector"):
        detect_segments(photo("camera"), backend="hough")
    with pytest.raises(ImageReadError, match="no such file"):
        detect_segments(tmp_path / "missing.jpg")
    (tmp_path / "note.jpg").write_text("not an image")
    with pytest.raises(ImageReadError, match="not a readable image"):
        detect_segments(tmp_path / "note.jpg")
    with pytest.raises(ImageReadError, match="uint8"):
        detect_segments(np.zeros((50, 50), np.float32))


# Issue 13: pylsd-nova's C code exit(1)s on images it rejects. Each backend refuses what
# its library cannot take before calling it; run in a child process so that a regression
# shows as a failed test (and the exit code) instead of ending the test session.
_TINY = [(1, 1), (1, 57), (57, 1), (4, 4), (5, 5), (1, 640), (480, 1), (0, 9)]
_GUARD = """
import sys, numpy as np
from runtime.errors import SofiEdgeError
from runtime.pipeline.lines import detect_segments
from runtime.pipeline.calibrator import Calibrator
backend = sys.argv[1]
for h, w in {shapes}:
    img = np.random.default_rng(h * 1000 + w).integers(0, 256, (h, w)).astype(np.uint8)
    try:
        got = detect_segments(img, backend)
        print(h, w, "segments", len(got))
    except SofiEdgeError as exc:
        print(h, w, type(exc).__name__, exc)
print("alive")
"""


@pytest.mark.parametrize("backend", ["pylsd", "opencv", "native"])
def test_tiny_and_thin_images_are_refused_per_image_by_every_backend(backend):
    import subprocess
    import sys

    from tests.support import REPO

    res = subprocess.run([sys.executable, "-c", _GUARD.format(shapes=_TINY), backend], capture_output=True,
                         text=True, cwd=REPO, timeout=120)
    assert res.returncode == 0 and res.stdout.splitlines()[-1] == "alive", res.stdout + res.stderr
    assert "LSD Error" not in res.stderr
    rows = {tuple(map(int, line.split()[:2])): line.split(None, 2)[2] for line in res.stdout.splitlines()[:-1]}
    assert rows[(0, 9)].startswith("LineDetectorError") and "non-empty 2-D gray image" in rows[(0, 9)]
    for shape in _TINY[:-1]:
        if backend == "native":               # its library takes any non-empty image: nothing found
            assert rows[shape] == "segments 0"
        elif backend == "opencv" and min(shape) >= 4:
            assert rows[shape] == "segments 0"
        else:
            assert rows[shape].startswith("LineDetectorError") and "is too small for the" in rows[shape]


def test_smallest_accepted_pylsd_image_equals_pylsd_nova():
    # Just above the guard (sub-sampled to 3 px on the short side): run, and equal to pylsd-nova's lsd().
    from runtime.pipeline.lines import lsd_pylsd

    for h, w in [(6, 6), (7, 80), (80, 7)]:
        img = np.random.default_rng(h).integers(0, 256, (h, w)).astype(np.uint8)
        want = np.asarray(lsd(img.astype(np.float64), scale=0.5), np.float64).reshape(-1, 5)
        np.testing.assert_array_equal(lsd_pylsd(img), want)


_FLOATS = """
import numpy as np
from runtime.errors import LineDetectorError
from runtime.pipeline.lines import lsd_pylsd
for value in ("nan", "inf", "-inf", "1e300", "1e100", "2e6"):
    img = np.full((40, 40), 100.0)
    img[:, 20:] = float(value)
    try:
        lsd_pylsd(img)
        print(value, "ran")
    except LineDetectorError as exc:
        print(value, "refused", "finite gray values of magnitude at most 1e+06" in str(exc))
img = np.zeros((64, 64))
img[:, 32:] = 1e6                              # the largest value taken still runs, and finds the edge
print("1e6", len(lsd_pylsd(img)))
print("alive")
"""


def test_pylsd_refuses_float_images_its_library_would_crash_on():
    # pylsd's C code segfaulted on NaN, inf and huge values (a direct lsd_pylsd call; detect_segments feeds uint8).
    import subprocess
    import sys

    from tests.support import REPO

    res = subprocess.run([sys.executable, "-c", _FLOATS], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    lines = res.stdout.splitlines()
    assert lines[:6] == [f"{v} refused True" for v in ("nan", "inf", "-inf", "1e300", "1e100", "2e6")]
    assert lines[6].startswith("1e6 ") and int(lines[6].split()[1]) >= 1 and lines[7] == "alive"
