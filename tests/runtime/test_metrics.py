"""The official error formulas and AUC against values computed by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.evaluation import metrics as M
from runtime.evaluation.datasets import GroundTruth


def test_ground_truth_up_vector():
    np.testing.assert_allclose(M.gt_up_vector(30, 0), [0, -math.sqrt(3) / 2, 0.5], atol=1e-15)
    np.testing.assert_allclose(M.gt_up_vector(0, 30), [-0.5, -math.sqrt(3) / 2, 0], atol=1e-15)
    np.testing.assert_allclose(M.gt_up_vector(0, 0), [0, -1, 0], atol=1e-15)
    # The official decomposition returns +CSV pitch and −CSV roll.
    pitch, roll = M.decompose_up_vector(M.gt_up_vector(12.0, -7.0))
    assert math.degrees(pitch) == pytest.approx(12.0) and math.degrees(roll) == pytest.approx(7.0)


def test_ground_truth_encoding():
    up = M.gt_up_vector(30, 0)
    f_n = M.normalised_focal(512.0, 640, 480)                  # ρ = 2/480
    assert f_n == pytest.approx(512 / 240)
    np.testing.assert_allclose(M.gt_horizon(up, f_n), [0, -math.sqrt(3) / 2, f_n * 0.5])
    np.testing.assert_allclose(M.gt_zvp(up, f_n), [0, -f_n * math.sqrt(3), 1])
    np.testing.assert_allclose(M.gt_zvp(-up, f_n), [0, -f_n * math.sqrt(3), 1])    # flipped to up_z > 0
    assert math.degrees(M.gt_fovy(512.107, 640)) == pytest.approx(64.0, abs=1e-3)  # GSV: focal 512.107 ↔ 64°
    holicity = GroundTruth(pitch=5.0, roll=0.0, fov=60.0)
    up, f_n, fovy = holicity.camera(512, 512)
    assert f_n == pytest.approx(math.sqrt(3)) and fovy == pytest.approx(math.pi / 3)


def test_up_vector_errors():
    level = M.gt_up_vector(0, 0)
    for pred, want in [(M.gt_up_vector(3, 0), (3, 3, 0)), (M.gt_up_vector(0, 4), (4, 0, 4)),
                       (-M.gt_up_vector(0, 4), (4, 0, 4)),             # sign of the prediction is free
                       (M.gt_up_vector(3, 4), (math.degrees(math.acos(math.cos(math.radians(3)) *
                                                                      math.cos(math.radians(4)))), 3, 4))]:
        np.testing.assert_allclose(M.up_vector_errors(pred, level), want, atol=1e-6)
    assert M.up_vector_errors(5 * M.gt_up_vector(10, 20), M.gt_up_vector(10, 20)) == pytest.approx((0, 0, 0), abs=1e-6)
    assert M.fovy_error(60.0, 64.5) == 4.5


def test_horizon_border_values():
    # Square 640²: a normalised line at y_n = 0.1 is 32 px below the centre on both borders.
    np.testing.assert_allclose(M.horizon_y_normalised([0, 1, -0.1], 640, 640), [32, 32])
    np.testing.assert_allclose(M.horizon_y_normalised([0.1, 1, 0], 640, 640), [32, -32])
    np.testing.assert_allclose(M.horizon_y_normalised([0, -2, 0.2], 640, 640), [32, 32])   # sign/scale free
    # The same tilted line in pixels: through (0, 352) and (640, 288).
    np.testing.assert_allclose(M.horizon_y_pixels([0.1, 1, -352], 640, 640), [32, -32])
    # Landscape 800×600: the borders are at x = ±400 px, i.e. x_n = ±4/3.
    np.testing.assert_allclose(M.horizon_y_pixels([0.1, 1, -340], 800, 600), [40, -40])
    np.testing.assert_allclose(M.horizon_y_normalised([0.1, 1, 0], 800, 600), [40, -40])
    assert M.horizon_error([32, -32], [0, 0], 640) == 0.05
    assert M.horizon_error([10, -32], [0, 0], 640) == 0.05
    assert M.horizon_error([32, 40], [30, 30], 500) == 0.02


def test_horizon_matches_the_official_square_formula():
    """For W ≤ H the border evaluation is the official compute_hl_np (x_n = ±1, scaled by W/2)."""
    rng = np.random.default_rng(3)
    for w, h in [(640, 640), (480, 640)]:
        for hl in rng.normal(size=(20, 3)):
            a, b, c = -hl if hl[1] < 0 else hl
            b = max(b, 1e-6)
            official = np.array([(a - c) / b, (-a - c) / b]) * (w / 2)
            np.testing.assert_allclose(M.horizon_y_normalised(hl, w, h), official, rtol=1e-12)


def test_hlw_ground_truth():
    # HLW endpoints are centred pixels with y up at x = ±5000.
    np.testing.assert_allclose(M.horizon_y_hlw(-5000, 10, 5000, -10, 800), [-0.8, 0.8])
    np.testing.assert_allclose(M.horizon_y_hlw(-5000, 100, 5000, 100, 800), [-100, -100])
    gt = GroundTruth(horizon_hlw=(-5000.0, 10.0, 5000.0, -10.0))
    np.testing.assert_allclose(gt.horizon_y(800, 600), [-0.8, 0.8])
    assert not gt.has_camera


def test_auc_is_the_official_aa():
    errors = [0.3, 0.05, 0.2, 0.1]
    # CDF steps 1/4 at 0.05, 1/2 at 0.1, 3/4 at 0.2: area to 0.25 = 0.05·¼ + 0.1·½ + 0.05·¾ = 0.1.
    assert M.auc(errors, 0.25) == pytest.approx(40.0)
    assert M.auc(errors, 0.15) == pytest.approx((0.05 * 0.25 + 0.05 * 0.5) / 0.15 * 100)   # 25
    assert M.auc(errors, 0.10) == pytest.approx(12.5)         # the error equal to T is left out (searchsorted left)
    assert M.auc(np.zeros(7), 0.1) == pytest.approx(100.0)
    assert M.auc([0.5, 0.6], 0.25) == 0.0


def test_auc_trapezoid_is_lezamas_calc_auc():
    # calc_auc.m: x = [sorted errors clipped at T; T], y = [1..n, n]/n, trapezoid rule, over T.
    # [0.05, 0.2] at 0.25: (0.2 − 0.05)·(½ + 1)/2 + (0.25 − 0.2)·1 = 0.1625 of 0.25 (the step rule: 50).
    assert M.auc_trapezoid([0.2, 0.05], 0.25) == pytest.approx(65.0)
    assert M.auc([0.2, 0.05], 0.25) == pytest.approx(50.0)
    # An error beyond T is clipped to T, where the polyline rises to its last point: [0.05, 0.5] →
    # 0.2·(½ + 1)/2 = 0.15 of 0.25; NaN is such a miss too; inf the same as any error beyond T.
    assert M.auc_trapezoid([0.05, 0.5], 0.25) == pytest.approx(60.0)
    assert M.auc_trapezoid([0.05, float("nan")], 0.25) == M.auc_trapezoid([0.05, float("inf")], 0.25) \
        == pytest.approx(60.0)
    errors = [0.3, 0.05, 0.2, 0.1]
    # x = 0.05, 0.1, 0.2, 0.25, 0.25; y = ¼, ½, ¾, 1, 1: 0.05·⅜ + 0.1·⅝ + 0.05·⅞ = 0.125 of 0.25.
    assert M.auc_trapezoid(errors, 0.25) == pytest.approx(50.0)
    assert M.auc_trapezoid(np.zeros(7), 0.1) == pytest.approx(100.0)
    assert M.auc_trapezoid([0.5, 0.6], 0.25) == 0.0 and math.isnan(M.auc_trapezoid([], 0.25))
    assert M.AUC_RULES == {"step": M.auc, "trapezoid": M.auc_trapezoid}


def test_statistics():
    s = M.statistics(np.array([1.0, 2.0, 3.0, 10.0]))
    assert s == pytest.approx({"mean": 4.0, "std": math.sqrt(50 / 3), "median": 2.5, "max": 10.0})
