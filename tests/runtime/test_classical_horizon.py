"""The horizon step of the classical calibrator: horizontal VPs of any directions on one line (Atlanta world)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.classical.calibrator import ClassicalCalibrator
from runtime.classical.horizon import HorizonParams, _consensus, fit_horizon, line_support, point_from_segments
from runtime.classical.vanishing import VPParams, fit_manhattan, segment_geometry
from runtime.evaluation import metrics

from tests.support.runtime_models import csv_up
from tests.support.manhattan import BLANK, manhattan_frame, project_segments, random_segments


def atlanta_frame(pitch: float, roll_csv: float, azimuths: tuple[float, ...]) -> np.ndarray:
    """Rows: world up, then horizontal directions at ``azimuths`` (degrees) — not orthogonal in general."""
    base = manhattan_frame(pitch, roll_csv, 0.0)
    rows = [base[0]]
    for a in azimuths:
        c, s = math.cos(math.radians(a)), math.sin(math.radians(a))
        rows.append(c * base[1] + s * base[2])
    return np.stack(rows)


def horizon_error(cal, up: np.ndarray, focal: float, w: int, h: int) -> float:
    """The benchmark's horizon error of ``cal`` against the true camera (up, focal px)."""
    f_n = 2 * focal / min(w, h)
    truth = metrics.horizon_y_normalised(metrics.gt_horizon(up, f_n), w, h)
    return metrics.horizon_error(metrics.horizon_y_pixels(cal.horizon, w, h), truth, h)


@pytest.mark.parametrize("pitch, roll_csv, azimuths", [(10.0, -5.0, (10.0, 65.0, 130.0)),
                                                      (2.0, -1.0, (15.0, 70.0, 125.0))])
def test_non_orthogonal_horizontal_directions_give_the_horizon(pitch, roll_csv, azimuths):
    # Three horizontal directions 55–65° apart: a Manhattan frame can only fit them with a wrong focal
    # (and a compromise zenith); every one of their VPs lies on the horizon all the same.
    w, h = 640, 480
    focal = (h / 2) / math.tan(math.radians(50.0) / 2)
    segs = project_segments(atlanta_frame(pitch, roll_csv, azimuths), focal, w, h, per_direction=30)
    cal = ClassicalCalibrator().calibrate(BLANK, segs)
    assert cal.reliable and cal.horizontal_vps == 3
    err = horizon_error(cal, csv_up(pitch, roll_csv), focal, w, h)
    # The roll is the refitted zenith's, exact here (the Manhattan frame's is tilted by the non-orthogonal
    # directions); the offset is the line support's, on a grid of 0.01σ.
    assert err < 5e-4, err                                # < 0.25 px
    assert cal.roll == pytest.approx(-roll_csv, abs=1e-9)
    fit = fit_manhattan(segs, w, h)
    assert abs(math.log(fit.focal_n / (2 * focal / h))) > 0.4       # the Manhattan focal is far off …
    manhattan = metrics.horizon_y_normalised(metrics.gt_horizon(fit.directions[0], fit.focal_n), w, h)
    truth = metrics.horizon_y_normalised(metrics.gt_horizon(csv_up(pitch, roll_csv), 2 * focal / h), w, h)
    assert metrics.horizon_error(manhattan, truth, h) > 1.5 * err   # … and its horizon worse


@pytest.mark.parametrize("roll_csv, azimuths, pp", [(0.0, (30.0, 120.0), (308.0, 252.0)),
                                                   (1.0, (10.0, 100.0), (330.0, 226.0))])
def test_a_principal_point_off_the_centre_does_not_pull_a_level_horizon(roll_csv, azimuths, pp):
    # A level camera whose principal point is 12–17 px off the image centre (York Urban's is 12 px off):
    # its horizontal VPs lie on the true horizon, through the principal point, while the Manhattan vote
    # −f²/d_z = 0 says "through the image centre". With the principal point's σ in that vote the VPs
    # decide; without it (pp_sigma=0) the horizon is pulled ~10 px towards the centre.
    w, h = 640, 480
    focal = (h / 2) / math.tan(math.radians(45.0) / 2)
    segs = project_segments(atlanta_frame(0.0, roll_csv, azimuths), focal, w, h, per_direction=40, seed=1,
                            principal_point=pp)
    K = np.array([[focal, 0.0, pp[0]], [0.0, focal, pp[1]], [0.0, 0.0, 1.0]])
    line = np.linalg.inv(K).T @ csv_up(0.0, roll_csv)                 # the true horizon, px
    truth = -(line[0] * np.array([0.0, w]) + line[2]) / line[1] - h / 2  # y at x = 0, W (centred, y down)

    def error_px(hp: HorizonParams) -> float:
        cal = ClassicalCalibrator(horizon=hp).calibrate(BLANK, segs)
        assert cal.reliable and cal.horizontal_vps == 2
        return h * metrics.horizon_error(metrics.horizon_y_pixels(cal.horizon, w, h), truth, h)

    assert error_px(HorizonParams()) < 0.25
    assert error_px(HorizonParams(pp_sigma=0.0)) > 8.0


def test_clutter_and_a_sloped_direction_do_not_move_the_horizon():
    # Two horizontal directions plus a ramp (10° above level, 30 segments) and random clutter.
    pitch, roll_csv, w, h = 6.0, 3.0, 640, 480
    focal = (h / 2) / math.tan(math.radians(45.0) / 2)
    frame = atlanta_frame(pitch, roll_csv, (25.0, 115.0))
    ramp = frame[1] * math.cos(math.radians(10)) + frame[0] * math.sin(math.radians(10))
    ramp = ramp / np.linalg.norm(ramp)
    segs = np.concatenate([project_segments(frame, focal, w, h, per_direction=40, noise_px=0.3, seed=1),
                           project_segments(ramp[None], focal, w, h, per_direction=30, seed=2),
                           random_segments(60, seed=3)])
    cal = ClassicalCalibrator().calibrate(BLANK, segs)
    assert cal.reliable
    assert horizon_error(cal, csv_up(pitch, roll_csv), focal, w, h) < 0.004   # < 2 px


def test_vp_refit_on_angles_is_exact_for_exact_segments():
    w, h = 640, 480
    focal = 400.0
    for d in (np.array([0.6, -0.1, 0.8]), np.array([1.0, 0.02, 0.0])):    # finite, and at infinity
        d = d / np.linalg.norm(d)
        segs = project_segments(np.stack([d, d, d]), focal, w, h, per_direction=20)[:20].astype(np.float64)
        geo = segment_geometry(segs, w, h)
        f_n = 2 * focal / h
        truth = np.array([f_n * d[0], f_n * d[1], d[2]])
        truth /= np.linalg.norm(truth)
        start = truth + np.array([0.02, -0.03, 0.01])
        v, cov = point_from_segments(start, geo, geo["length"], noise=1e-9)
        assert abs(abs(float(v @ truth)) - 1) < 1e-12
        assert np.abs(cov).max() < 1e-12                  # exact data: only the noise floor remains


def test_consensus_averages_the_agreeing_votes_and_reports_the_rival():
    h = np.array([0.50, 0.52, 0.49, -0.40])
    s = np.array([0.02, 0.02, 0.02, 0.05])
    w = np.array([20.0, 10.0, 10.0, 15.0])
    mean, sigma, agree, rival = _consensus(h, s, s, w, HorizonParams())
    assert agree.tolist() == [True, True, True, False]
    prec = w[:3] / s[:3] ** 2
    assert mean == pytest.approx(float((prec * h[:3]).sum() / prec.sum()), abs=1e-12)
    scatter = math.sqrt(float((prec * (h[:3] - mean) ** 2).sum() / prec.sum()) / 2)
    assert sigma == pytest.approx(max(scatter, 0.02 / math.sqrt(3)), rel=1e-12)
    assert 0 < rival < 1


def test_line_support_peaks_on_the_horizon_through_the_vps():
    # Exact segments of three horizontal directions: on the true horizon each direction's segments meet
    # at one point of it, so all of them are explained; a line 2 % of the height off scatters them.
    w, h = 640, 480
    focal = (h / 2) / math.tan(math.radians(50.0) / 2)
    up = csv_up(8.0, -3.0)
    frame = atlanta_frame(8.0, -3.0, (10.0, 65.0, 130.0))
    geo = segment_geometry(project_segments(frame[1:], focal, w, h, per_direction=30), w, h)
    line = metrics.gt_horizon(up, 2 * focal / h)          # (a, b, c): a·x + b·y + c = 0, normalised
    norm = float(np.hypot(line[0], line[1]))
    n, offset = line[:2] / norm, -line[2] / norm          # n·p = offset, n towards the zenith (y < 0)
    assert n[1] < 0
    tau2 = math.sin(math.radians(1.5)) ** 2
    support = line_support(np.array([offset, offset - 0.04, offset + 0.04]), n, geo, tau2, peaks=6, points=64)
    # All of them, up to the few lying near the horizon itself: they point at two of its VPs and count,
    # partly, for the first one found.
    total = float(geo["length"].sum())
    assert 0.999 * total < support[0] <= total * (1 + 1e-6)
    assert support[1] < 0.9 * support[0] and support[2] < 0.9 * support[0]
    # Three peaks suffice on the true line; one peak explains only one direction.
    assert line_support(np.array([offset]), n, geo, tau2, peaks=3, points=64)[0] == pytest.approx(support[0], rel=1e-5)
    assert line_support(np.array([offset]), n, geo, tau2, peaks=1, points=64)[0] < 0.5 * support[0]


def test_fit_horizon_without_horizontal_segments_keeps_the_manhattan_horizon():
    # Vertical lines only: no horizontal VP, the horizon is the zenith's polar with the prior focal.
    w, h = 640, 480
    focal = (h / 2) / math.tan(math.radians(60.0) / 2)
    segs = project_segments(manhattan_frame(12.0, -4.0, 0.0)[:1], focal, w, h)
    fit = fit_manhattan(segs, w, h)
    hz = fit_horizon(fit, segs, w, h, VPParams())
    assert len(hz.vps) == 0 and not hz.focal_observed
    np.testing.assert_allclose(hz.up, fit.directions[0], atol=1e-12)
    assert hz.focal_n == pytest.approx(fit.focal_n, rel=1e-12)
