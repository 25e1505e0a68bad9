"""Line queries and the network image, bit-exact against the official fixtures."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from runtime import constants as C
from runtime.pipeline.image import center_crop, load_bgr, network_input
from runtime.pipeline.queries import build_queries, homogeneous_lines, normalise_segments, select_segments, stack_queries

from tests.support.official_fixtures import ARCHS, CASES, load_case


@pytest.fixture(scope="module", params=[(a, c) for a in ARCHS for c in CASES], ids=lambda p: f"{p[0]}.{p[1]}")
def case(request):
    return load_case(*request.param)


def test_queries_equal_the_fixture_inputs(case):
    h, w = case["image_bgr"].shape[:2]
    q = build_queries(case["lsd_segments_px"], w, h)
    np.testing.assert_array_equal(case["lsd_segments_px"][q.index], case["selected_segments_px"])
    np.testing.assert_array_equal(q.segs, case["input_segs"][0])
    np.testing.assert_array_equal(q.lines, case["input_lines"][0])
    np.testing.assert_array_equal(q.line_mask, case["input_line_mask"][0])
    batch = stack_queries([q, q])
    assert batch["segs"].shape == (2, C.NUM_LINES, 4) and batch["lines"].shape == (2, C.NUM_LINES, 3)
    assert batch["line_mask"].shape == (2, C.NUM_LINES, 1) and batch["lines"].dtype == np.float32


def test_resize_protocol_image_equals_the_fixture(case):
    np.testing.assert_array_equal(network_input(case["image_bgr"], protocol="resize"), case["input_image"][0])


def test_longest_selection_keeps_detection_order():
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 1000, (700, 2)).astype(np.float32)
    segs = np.concatenate([p, p + rng.uniform(-60, 60, (700, 2)).astype(np.float32)], 1)
    idx = select_segments(segs, 512, "longest")
    length = np.hypot(segs[:, 2] - segs[:, 0], segs[:, 3] - segs[:, 1])
    assert len(idx) == 512 and np.all(np.diff(idx) > 0)
    assert length[idx].min() >= np.delete(length, idx).max()
    np.testing.assert_array_equal(select_segments(segs[:300], 512), np.arange(300))


def test_official_selection_is_the_official_draw():
    rng = np.random.default_rng(5)
    segs = rng.uniform(0, 500, (900, 4)).astype(np.float32)
    idx = select_segments(segs, 512, "official", seed=42)
    # The official loader, after main.py's np.random.seed(42): choice with replacement ∝ length.
    length = np.linalg.norm(segs[:, 2:].astype(np.float64) - segs[:, :2], axis=-1)
    np.random.seed(42)
    want = np.random.choice(len(segs), 512, replace=True, p=length / length.sum())
    np.testing.assert_array_equal(idx, want)
    assert len(np.unique(idx)) < 512                       # duplicates are part of the protocol
    np.testing.assert_array_equal(select_segments(segs[:100], 512, "official", seed=1), np.arange(100))
    q = build_queries(segs, 640, 480, selection="official", seed=42)
    assert q.line_mask.sum() == 512 and np.array_equal(q.index, want)


def test_normalisation_and_lines_by_hand():
    w, h = 800, 600                                   # ρ = 2/600, centre (400, 300)
    segs = normalise_segments(np.array([[400, 0, 400, 600], [100, 300, 700, 300]], np.float32), w, h)
    np.testing.assert_allclose(segs, [[0, -1, 0, 1], [-1, 0, 1, 0]], atol=1e-7)
    lines = homogeneous_lines(segs)
    np.testing.assert_allclose(np.abs(lines), [[1, 0, 0], [0, 1, 0]], atol=1e-7)
    q = build_queries(np.array([[400, 0, 400, 600]], np.float32), w, h)
    assert q.line_mask[:, 0].tolist() == [1.0] + [0.0] * (C.NUM_LINES - 1)
    assert not q.lines[1:].any() and not q.segs[1:].any()


@pytest.mark.parametrize("shape", [(480, 640), (640, 480), (500, 500), (301, 700)])
def test_crop_protocol(shape):
    h, w = shape
    img = np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)
    side = min(h, w)
    top, left = int(np.floor(h / 2 - side / 2)), int(np.floor(w / 2 - side / 2))
    np.testing.assert_array_equal(center_crop(img), img[top:top + side, left:left + side])
    x = network_input(img, protocol="crop")
    want = cv2.resize(np.ascontiguousarray(img[top:top + side, left:left + side, ::-1]), (512, 512))
    want = (want.astype(np.float32) / 255 - np.float32(C.IMAGENET_MEAN)) / np.float32(C.IMAGENET_STD)
    np.testing.assert_array_equal(x, want.transpose(2, 0, 1))
    assert x.shape == (3, C.INPUT_SIZE, C.INPUT_SIZE) and x.flags.c_contiguous


def test_load_bgr_conversions():
    gray = np.arange(12, dtype=np.uint8).reshape(3, 4)
    assert load_bgr(gray).shape == (3, 4, 3)
    assert load_bgr(np.zeros((3, 4, 4), np.uint8)).shape == (3, 4, 3)
    with pytest.raises(Exception, match="shape"):
        load_bgr(np.zeros((3, 4, 2), np.uint8))
