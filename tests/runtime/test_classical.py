"""The classical (weight-free) calibrator: exact geometry, noisy segments, rendered scenes, no structure."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from runtime.evaluation import metrics
from runtime.classical.calibrator import UNRELIABLE, ClassicalCalibration, ClassicalCalibrator
from runtime.errors import InvalidOptionError, NoVanishingPointsError
from runtime.evaluation.synth import JPEG_QUALITY, sample
from runtime.classical.horizon import HorizonParams
from runtime.classical.vanishing import VPParams, fit_manhattan, log10_binomial_tail, segment_geometry, sin2_to_points

from tests.support.manhattan import BLANK, manhattan_frame, project_segments, random_segments
from tests.support.runtime_models import csv_up

def up_error_deg(cal, pitch: float, roll_csv: float) -> float:
    return math.degrees(math.acos(min(1.0, abs(float(cal.up @ csv_up(pitch, roll_csv))))))


CAMERAS = [  # pitch, CSV roll, yaw, vfov across the short side
    (0.0, 0.0, 30.0, 60.0),        # level: the vertical VP at infinity
    (12.0, -8.0, 20.0, 45.0),
    (-20.0, 15.0, 55.0, 75.0),
    (5.0, 3.0, 40.0, 30.0),
]


@pytest.mark.parametrize("size", [(640, 480), (480, 640)])
@pytest.mark.parametrize("camera", CAMERAS)
def test_exact_segments_give_the_exact_camera(size, camera):
    w, h = size
    pitch, roll_csv, yaw, fov = camera
    focal = (min(w, h) / 2) / math.tan(math.radians(fov) / 2)
    segs = project_segments(manhattan_frame(pitch, roll_csv, yaw), focal, w, h)
    cal = ClassicalCalibrator().calibrate(np.zeros((h, w, 3), np.uint8), segs)
    assert isinstance(cal, ClassicalCalibration)
    assert cal.reliable and cal.status == "ok" and cal.focal_source == "vanishing points"
    assert cal.pitch == pytest.approx(pitch, abs=1e-6)
    assert cal.roll == pytest.approx(-roll_csv, abs=1e-6)                  # calibration.py: roll = −CSV roll
    assert cal.focal_px == pytest.approx(focal, rel=1e-7)
    # The runtime keeps segments in float32 (as LSD's output is): ~1e-8 rad is the attainable precision.
    np.testing.assert_allclose(cal.up, csv_up(pitch, roll_csv), atol=1e-7)
    assert cal.confidence > 0.9
    # Every segment is an inlier of its own direction: 40 vertical, 80 horizontal.
    np.testing.assert_array_equal(cal.line_class, np.repeat([1, 2, 2], 40))
    np.testing.assert_array_equal(cal.vp_inliers, [40, 40, 40])
    # The zenith VP is K·up, the horizon the image of the plane ⟂ up, as in calibration.py.
    vp = cal.K @ cal.up
    if abs(vp[2]) > 1e-9:
        np.testing.assert_allclose(cal.vanishing_points[0], vp / vp[2], rtol=1e-6)
    for x, y in cal.horizon_points:
        assert np.linalg.inv(cal.K).dot([x, y, 1.0]) @ cal.up == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("camera", CAMERAS[1:])
def test_noisy_segments_with_clutter(camera):
    # 0.5 px endpoint noise on 30 segments per direction, plus 60 random segments (40 % of the input).
    pitch, roll_csv, yaw, fov = camera
    w, h = 640, 480
    focal = (h / 2) / math.tan(math.radians(fov) / 2)
    up_err, fov_err, clutter_in = [], [], []
    for seed in range(5):
        segs = project_segments(manhattan_frame(pitch, roll_csv, yaw), focal, w, h, per_direction=30,
                                noise_px=0.5, seed=seed)
        cal = ClassicalCalibrator().calibrate(BLANK, np.concatenate([segs, random_segments(60, seed=seed + 1)]))
        assert cal.reliable and cal.focal_source == "vanishing points"
        up_err.append(up_error_deg(cal, pitch, roll_csv))
        fov_err.append(abs(math.degrees(2 * math.atan(h / 2 / cal.focal_px)) - fov))
        clutter_in.append((cal.line_class[90:] > 0).mean())
    assert np.median(up_err) < 0.3 and max(up_err) < 1.0
    assert np.median(fov_err) < 1.5
    # Few random segments pass within 1.5° of a vanishing point (chance: 1.7% per point).
    assert np.mean(clutter_in) < 0.12


def test_vertical_only_uses_the_default_fov():
    # A tilted camera, vertical lines only: the zenith VP is exact, the focal is the prior.
    pitch, roll_csv, w, h = 15.0, -6.0, 640, 480
    params = VPParams()
    focal = (h / 2) / math.tan(math.radians(70.0) / 2)
    segs = project_segments(manhattan_frame(pitch, roll_csv, 0.0)[:1], focal, w, h)
    cal = ClassicalCalibrator(params=params).calibrate(BLANK, segs)
    assert cal.reliable and cal.focal_source == "default"
    assert cal.status == "ok, focal from the default FoV"
    assert cal.focal_px == pytest.approx((h / 2) / math.tan(math.radians(params.prior_fov_deg) / 2))
    true_vp = np.array([[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1]]) @ csv_up(pitch, roll_csv)
    np.testing.assert_allclose(cal.zenith_vp, true_vp / true_vp[2], rtol=1e-9)
    assert cal.roll == pytest.approx(-roll_csv, abs=1e-9)                  # the VP's image direction
    # σ_up is dominated by the held focal: a 35 % focal error tilts up by sin θ·cos θ·0.35 rad.
    held = math.degrees(math.sin(2 * math.radians(cal.pitch)) / 2 * params.prior_focal_sigma)
    assert cal.up_sigma_deg == pytest.approx(held, rel=1e-3)
    assert 0 < cal.confidence < 0.1


def test_level_camera_with_one_horizontal_direction_uses_the_default_fov():
    # Vertical VP at infinity + one horizontal VP: orthogonality does not fix the focal; up is exact.
    roll_csv, w, h = 9.0, 640, 480
    focal = 400.0
    segs = project_segments(manhattan_frame(0.0, roll_csv, 0.0)[:2], focal, w, h)
    cal = ClassicalCalibrator().calibrate(BLANK, segs)
    assert cal.reliable and cal.focal_source == "default"
    np.testing.assert_allclose(cal.up, csv_up(0.0, roll_csv), atol=1e-9)
    assert cal.pitch == pytest.approx(0.0, abs=1e-7) and cal.roll == pytest.approx(-roll_csv, abs=1e-7)


def test_zenith_and_one_horizontal_vp_fix_the_focal():
    # Both finite (tilted camera, forward direction): f² = −v₁·v₂ (centred pixels).
    pitch, roll_csv, w, h = 15.0, -6.0, 640, 480
    focal = 333.0
    segs = project_segments(manhattan_frame(pitch, roll_csv, 0.0)[:2], focal, w, h)
    cal = ClassicalCalibrator().calibrate(BLANK, segs)
    assert cal.reliable and cal.focal_source == "vanishing points"
    assert cal.focal_px == pytest.approx(focal, rel=1e-9)
    assert cal.pitch == pytest.approx(pitch, abs=1e-7)


def _calibrate_render(cal: ClassicalCalibrator, index: int, scene: str):
    """Render ``index`` of seed 0 at 640×480, JPEG-compress it as `sofi-edge synth` writes it, calibrate it
    (LSD on it); return the calibration and its up (°), vertical-FoV (°) and horizon (/H) errors."""
    cam = (s := sample(0, index, 640, 480, scene=scene)).camera
    ok, buf = cv2.imencode(".jpg", s.image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    c = cal.calibrate(cv2.imdecode(buf, cv2.IMREAD_COLOR))
    y = [metrics.horizon_y_pixels(line, 640, 480) for line in (c.horizon, cam.horizon)]
    return (c, math.degrees(math.acos(min(1.0, abs(float(c.up @ cam.up))))), abs(c.vfov - cam.vfov),
            metrics.horizon_error(*y, 480))


def test_rendered_street_scenes():
    # runtime.evaluation.synth's exact ground truth; images JPEG-compressed as `sofi-edge synth` writes them, LSD on them.
    cal = ClassicalCalibrator()
    up_err, fov_err, hl_err = [], [], []
    for i in range(8):
        c, up, fov, hl = _calibrate_render(cal, i, "street")
        assert c.reliable and c.lines_backend is not None
        up_err.append(up)
        fov_err.append(fov)
        hl_err.append(hl)
    # The goals (1°, 3°, AUC 85) are over ≥ 200 images (README); each of these meets them.
    # Measured here: up 0.05–0.30° (median 0.12°), FoV 0.02–1.4° (median 0.19°), AUC@0.25 99.4.
    assert np.median(up_err) < 0.3 and max(up_err) < 1.0
    assert np.median(fov_err) < 1.0 and max(fov_err) < 3.0
    assert metrics.auc(np.array(hl_err), 0.25) > 97.0


@pytest.mark.parametrize("bad", [(), (0.0, 1.0), (1.5,), (-0.5, 1.0)])
def test_nfa_precisions_are_fractions_of_the_threshold(bad):
    with pytest.raises(ValueError, match="nfa_precisions must be fractions of the threshold"):
        VPParams(nfa_precisions=bad)
    assert VPParams(nfa_precisions=[0.5, 1]).nfa_precisions == (0.5, 1.0)
    for angle in (0.0, 90.0, -1.5):
        with pytest.raises(ValueError, match=r"threshold_deg must be a finite number in \(0, 90\)"):
            VPParams(threshold_deg=angle)


def test_tuning_out_of_range_is_refused_when_built_not_on_the_first_image():
    """Each of these used to fail on the first image (ZeroDivisionError, a math domain error, a reshape
    ValueError, a TypeError) or run silently wrong (a prior FoV of −55° gave a 0.006° camera)."""
    bad_vp = [{"prior_fov_deg": 0}, {"prior_fov_deg": -55}, {"prior_fov_deg": math.inf}, {"nfa_max": 0},
              {"candidates": 0}, {"seed": -1}, {"seed": None}, {"hypotheses": 2.5}, {"hypotheses": 10**8},
              {"max_segments": 0}, {"rounds": True}, {"fov_range_deg": (0, 180)}, {"fov_range_deg": (90, 30)},
              {"fov_range_deg": 5}]
    for kwargs in bad_vp:
        with pytest.raises(InvalidOptionError, match=r"VPParams\.(\w+) must be") as info:
            VPParams(**kwargs)
        assert next(iter(kwargs)) in str(info.value), kwargs
    for kwargs in ({"pair_segments": 0}, {"max_vps": 0}, {"level_deg": -1}, {"refine_steps": 0},
                   {"outlier_density": math.nan}):
        with pytest.raises(InvalidOptionError, match=rf"HorizonParams\.{next(iter(kwargs))} must be"):
            HorizonParams(**kwargs)
    with pytest.raises(InvalidOptionError, match="params must be a VPParams"):
        ClassicalCalibrator(params={"seed": 1})
    # In range, they still build; a seed beyond float's range is an integer like any other.
    assert VPParams(seed=10**30, fov_range_deg=(20, 100)).fov_range_deg == (20, 100)     # kept as given
    assert HorizonParams(line_peaks=0, pp_sigma=0.0).line_peaks == 0


def test_segments_that_break_the_fits_equations_give_a_flagged_result_not_a_traceback():
    """Segments within every check can still make the fit singular (multiples of 12 000 px on a 320x240
    image) or overflow it (±30 px segments on a 2x2 image): LinAlgError / OverflowError used to escape,
    and lose a calibrate_batch(errors="return") batch. Now the result is flagged, its status says why."""
    singular = np.array([
        3, -2, -1, 0, 3, 1, 0, -3, 0, 0, 2, 0, -2, -3, 0, 2, 3, 3, -3, -2, -3, -1, 1, -3, 3, 0, 0, 3, 3, -1, -1,
        1, 3, 3, -2, 1, 2, 2, -1, 1, 2, -3, -3, 0, -1, 1, 3, -1, -2, 2, -2, -3, -3, 1, 1, -2, 3, 2, -3, -2, -2,
        2, 0, -2, 1, 3, -3, -2, 3, 3, -3, 1, 0, -3, 2, -1, 1, 0, -3, 1, 0, 2, 3, 1, -1, 1, -2, 3, 3, 3, -3, -2,
        -1, 2, 3, 2, 3, 3, -3, 3, -3, 1, 0, -3, -2, -1, -1, 0, 0, 0, -1, 2, 1, 1, 0, 3, -1, 0, 2, 0, -1, -2, 1,
        -1, 2, 1, -1, 3, 2, 1, 2, 2, 1, -2, -3, -1, -2, 0, 3, 3, 0, -3, 0, 3, 3, 0, 3, -1, -2, 1, 2, -3, 2, -1,
        2, -2, 3, -3, 2, -3, -2, 0, 1, 2, 0, -1, 3, -3, -3, -2, -2, -1, 3, 0, 1, -1, -2, 0, 1, 3, 1, -1, -1, -1,
        -3, -3, 1, -2, 1, 2, -3, -3, 0, 2, -2, -1, -1, -1, 2, -3, 1, -2, -1, -2, 2, -2, -2, 0, 1, 2, -1, 3, 1,
        -3, 1, 1, 1, 3, 2, 1, 2, 1, 3, 3, 1, -1, -2, -3, -3, -1, -2, 0, 0, -2, 1, 3, 3, 2, 3, -2
    ], float).reshape(-1, 4)
    singular = singular * 12000 + [160, 120, 160, 120]   # within ±1e7 px, as every check asks
    overflowing = np.array([
        -20, 20, -20, -20, -20, 0, -10, 20, -20, 20, -10, -30, 0, 10, 20, 10, -30, -20, 0, 0, 10, 0, -10, -30,
        -30, 20, -10, -30, 20, 0, 0, -30, -20, 10, 0, -30, 10, -30, 20, 0, 0, 10, 0, -30, -30, 20, -20, -10,
        -10, 10, 10, 20, 0, 10, 0, -30, 10, 10, -20, -10, 0, 0, -20, -30, 20, 0, -20, 0, 0, 10, 20, 10, 10, 10,
        -20, -10, 0, -10, -20, 10, -30, 20, 0, -30, -30, 0, -30, -30, 10, 20, 10, 0, -20, 20, 10, 20, -10, 0,
        10, 10, -20, 0, 0, 10, 10, -10, -10, -10, 10, 20, -30, -20, -30, 0, 20, -10, 0, 20, 20, -10
    ], float).reshape(-1, 4)
    for segs, size, cause in ((singular, (240, 320, 3), "Singular matrix"), (overflowing, (2, 2, 3), "math range error")):
        image = np.zeros(size, np.uint8)
        results = ClassicalCalibrator().calibrate_batch([image, image], [segs, segs[:3]], errors="return")
        assert [r.reliable for r in results] == [False, False]
        assert results[0].status == f"{UNRELIABLE}: the fit failed numerically ({cause})"
        assert results[1].status == f"{UNRELIABLE}: only 3 segment(s) longer than 10 px"
        assert np.isfinite(results[0].K).all() and len(results[0].segments) == len(segs)
        with pytest.raises(NoVanishingPointsError, match="the fit failed numerically"):
            ClassicalCalibrator(on_unreliable="raise").calibrate(image, segs)
    # Segments a few times longer than the image, all parallel: no hypothesis, and the status says so (it
    # said "only 1000 segment(s) longer than 10 px").
    flagged = ClassicalCalibrator().calibrate(np.zeros((240, 320, 3), np.uint8), [[0, 0, 100, 50]] * 1000)
    assert flagged.status == (f"{UNRELIABLE}: no valid vanishing-point hypothesis from the 1000 segments (they are "
                              "parallel, or a few segments far longer than the image hold all the weight)")


def test_rendered_room_scenes():
    # Rooms and corridors seen from inside (`sofi-edge synth --scene room`), JPEG-compressed, LSD on them.
    cal = ClassicalCalibrator()
    up_err, fov_err, hl_err, flagged_blank = [], [], [], []
    for i in range(12):
        c, up, fov, hl = _calibrate_render(cal, i, "room")
        if len(c.segments) < 12:                     # a bare wall or floor filling the view
            flagged_blank.append(not c.reliable)
            continue
        assert c.reliable
        up_err.append(up)
        fov_err.append(fov)
        hl_err.append(hl)
    # Measured: 3 bare views (2–9 segments), all flagged; of the 9 others up 0.05–1.0° (median 0.07°),
    # FoV median 0.25°, horizon median 0.0024·H — the one miss (15 segments) at 28° FoV and 0.17·H.
    assert len(flagged_blank) == 3 and all(flagged_blank)
    assert np.median(up_err) < 0.2 and max(up_err) < 1.5
    assert np.median(fov_err) < 0.5 and np.median(hl_err) < 0.01
    assert sum(e < 0.02 for e in hl_err) >= 8


@pytest.mark.parametrize("n", [0, 3, 30, 300])
def test_structureless_segments_give_the_flagged_prior_camera(n):
    cal = ClassicalCalibrator().calibrate(BLANK, random_segments(n, seed=n))
    assert not cal.reliable and cal.confidence == 0.0
    assert cal.status.startswith(UNRELIABLE + ": ")
    assert (cal.pitch, cal.roll) == (0.0, 0.0)
    assert cal.vfov == pytest.approx(VPParams().prior_fov_deg)
    d = json.loads(json.dumps(cal.to_dict(include_lines=True), allow_nan=False))
    assert d["quality"]["reliable"] is False and d["model"] == {"arch": "classical", "file": None}
    assert d["lines"]["count"] == len(cal.segments)


def test_a_lone_horizontal_vp_is_unreliable_but_fixes_the_prior_pitch():
    # Only lines along the road, seen by a camera looking down it: the up direction is not fixed (roll),
    # so the result is flagged; its up is the one orthogonal to the road nearest to level.
    w, h = 640, 480
    params = VPParams()
    focal = (h / 2) / math.tan(math.radians(params.prior_fov_deg) / 2)    # the prior's focal: pitch exact
    segs = project_segments(manhattan_frame(-15.0, 0.0, 0.0)[1:2], focal, w, h)
    cal = ClassicalCalibrator().calibrate(BLANK, segs)
    assert not cal.reliable and cal.confidence == 0.0
    assert cal.status == (UNRELIABLE + ": only a horizontal vanishing point is supported, "
                          "which does not fix the up direction")
    assert cal.pitch == pytest.approx(-15.0, abs=1e-6) and cal.roll == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(NoVanishingPointsError, match="only a horizontal vanishing point"):
        ClassicalCalibrator(on_unreliable="raise").calibrate(BLANK, segs)


def test_structureless_images_raise_when_asked():
    rng = np.random.default_rng(0)
    noise = cv2.GaussianBlur(rng.normal(128, 60, (480, 640)).clip(0, 255).astype(np.uint8), (0, 0), 1.0)
    for image in (BLANK, noise):
        assert not ClassicalCalibrator().calibrate(image).reliable
        with pytest.raises(NoVanishingPointsError, match="no reliable vanishing points in the 640x480 image"):
            ClassicalCalibrator(on_unreliable="raise").calibrate(image)
    with pytest.raises(ValueError, match="on_unreliable"):
        ClassicalCalibrator(on_unreliable="ignore")


def test_interface_matches_the_network_calibrator(tmp_path):
    w, h = 640, 480
    focal = 500.0
    segs = project_segments(manhattan_frame(8.0, 4.0, 35.0), focal, w, h, per_direction=25)
    img = np.full((h, w, 3), 40, np.uint8)
    for x1, y1, x2, y2 in np.round(segs).astype(int):
        cv2.line(img, (x1, y1), (x2, y2), (230, 230, 230), 2, cv2.LINE_AA)
    path = tmp_path / "scene.png"
    cv2.imwrite(str(path), img)
    cal = ClassicalCalibrator()
    from_path, from_array = cal.calibrate(path), cal.calibrate(img)
    # Deterministic, path or array; only the path's file was looked at for EXIF (it has none).
    assert (from_path.exif, from_array.exif) == ("none", "")
    assert from_path.to_dict() == from_array.to_dict() | {"quality": from_array.to_dict()["quality"] | {"exif": "none"}}
    assert from_path.lines_backend is not None and from_path.arch == "classical"
    batch = cal.calibrate_batch([img, BLANK], [segs, None])
    assert batch[0].pitch == pytest.approx(8.0, abs=1e-6) and not batch[1].reliable
    assert up_error_deg(from_path, 8.0, 4.0) < 0.5                           # drawn and re-detected by LSD
    assert from_path.draw(img).shape == img.shape


def test_sin_to_points_is_the_segment_to_point_angle():
    rng = np.random.default_rng(3)
    segs = rng.uniform(0, 640, (50, 4))
    w, h = 640, 480
    geo = segment_geometry(segs, w, h)
    s = min(w, h) / 2
    pts = np.concatenate([rng.uniform(-3, 3, (6, 2)), np.ones((6, 1))], axis=1)
    pts = np.concatenate([pts, [[1.0, 2.0, 0.0]]])                          # and one at infinity
    got = np.sqrt(sin2_to_points(pts, geo))
    mid = ((segs[:, :2] + segs[:, 2:]) / 2 - (w / 2, h / 2)) / s
    t = segs[:, 2:] - segs[:, :2]
    for k, p in enumerate(pts):                                             # reference: plain 2-D angles
        to_vp = p[:2] - mid * p[2] if p[2] == 0 else p[:2] - mid
        cross = t[:, 0] * to_vp[:, 1] - t[:, 1] * to_vp[:, 0] if to_vp.ndim == 2 else \
            t[:, 0] * to_vp[1] - t[:, 1] * to_vp[0]
        norm = np.linalg.norm(t, axis=1) * np.linalg.norm(np.broadcast_to(to_vp, t.shape), axis=1)
        np.testing.assert_allclose(got[k], np.abs(cross) / norm, atol=1e-12)


def test_binomial_tail_matches_the_sum():
    n, p = 40, 0.03
    for k in (0, 1, 5, 12, 40):
        want = sum(math.comb(n, j) * p ** j * (1 - p) ** (n - j) for j in range(k, n + 1))
        assert log10_binomial_tail(n, np.array([k]), p)[0] == pytest.approx(math.log10(want), rel=1e-9, abs=1e-12)
    assert np.isfinite(log10_binomial_tail(2000, np.array([1500]), 0.01)[0])  # far tail, no underflow to −inf
    # Several probabilities at once: a row each, with the same k or a row of k each.
    ps, ks = np.array([0.01, 0.03, 0.2]), np.array([[0, 2, 9], [1, 5, 12], [3, 8, 40]])
    got = log10_binomial_tail(n, ks, ps)
    assert got.shape == (3, 3)
    for i, q in enumerate(ps):
        np.testing.assert_allclose(got[i], log10_binomial_tail(n, ks[i], float(q)), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(log10_binomial_tail(n, ks[0], ps)[i], log10_binomial_tail(n, ks[0], float(q)),
                                   rtol=1e-12, atol=1e-12)


def test_a_few_long_precise_segments_are_significant():
    # A camera facing one wall: 60 noisy segments along it, 60 random ones, and only ten vertical edges, exact
    # (a door, a window, a corner). Counted within τ = 1.5° alone, ten of 130 segments could be chance
    # (NFA ~0.6), so the zenith was not significant, the focal was held at the prior and the photo flagged.
    # Within τ/4 ten are far beyond chance, and the zenith with one horizontal VP fixes the focal.
    w, h = 640, 480
    pitch, roll_csv, fov = 10.0, -6.0, 50.0
    focal = (h / 2) / math.tan(math.radians(fov) / 2)
    frame = manhattan_frame(pitch, roll_csv, 25.0)
    segs = np.concatenate([project_segments(frame[0:1], focal, w, h, per_direction=10, seed=1),
                           project_segments(frame[1:2], focal, w, h, per_direction=60, noise_px=0.3, seed=2),
                           random_segments(60, seed=3)])
    at_tau = VPParams(nfa_precisions=(1.0,))
    old = ClassicalCalibrator(params=at_tau).calibrate(BLANK, segs)
    assert not old.reliable and old.status.startswith(UNRELIABLE) and fit_manhattan(segs, w, h, at_tau).log10_nfa[0] > -2
    fit = fit_manhattan(segs, w, h)
    assert fit.significant[:2].all() and fit.log10_nfa[0] < -4 and fit.focal_observed
    cal = ClassicalCalibrator().calibrate(BLANK, segs)
    assert cal.reliable and cal.focal_source == "vanishing points"
    assert up_error_deg(cal, pitch, roll_csv) < 0.2                   # measured 0.085°
    assert cal.focal_px == pytest.approx(focal, rel=0.03)             # measured 1.4 % short


def test_fit_needs_four_segments():
    assert fit_manhattan(random_segments(3), 640, 480) is None


def test_batch_keeps_going_past_bad_inputs(tmp_path):
    from runtime.errors import ImageReadError
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG but not really")
    street = sample(0, 1, 640, 480)
    out = ClassicalCalibrator(on_unreliable="raise").calibrate_batch(
        [street.image, broken, np.full((120, 160, 3), 50, np.uint8)], errors="return")
    assert out[0].reliable and abs(out[0].pitch - street.camera.pitch) < 1.0
    assert isinstance(out[1], ImageReadError)
    assert isinstance(out[2], NoVanishingPointsError)


def _border_heights(cal: ClassicalCalibration) -> np.ndarray:
    """The horizon's y at x = 0 and x = W, from its line a·x + b·y + c = 0."""
    a, b, c = cal.horizon
    return np.array([-c / b, -(c + a * cal.image_size[0]) / b])


def test_ensemble_returns_the_member_nearest_the_median_horizon():
    # A real photo on which the RANSAC seed matters: seeds 0 and 2 find pitch ≈ 17.8°, seed 1 ≈ 11.6°.
    from tests.support.photos import photo

    img = photo("brick")
    members = [ClassicalCalibrator(params=VPParams(seed=k)).calibrate(img) for k in range(3)]
    heights = np.array([_border_heights(m) for m in members])
    assert np.ptp(heights[:, 0]) > 0.05 * img.shape[0]               # the seeds really disagree
    nearest = int(np.argmin(np.abs(heights - np.median(heights, axis=0)).max(axis=1)))
    ensemble = ClassicalCalibrator(ensemble=3).calibrate(img)
    assert ensemble.to_dict(include_lines=True) == members[nearest].to_dict(include_lines=True)
    assert abs(ensemble.pitch - members[1].pitch) > 3.0                # not the outlying seed
    # ensemble=1 is the plain calibrator; the seeds start at params.seed.
    assert ClassicalCalibrator(ensemble=1).calibrate(img).to_dict() == members[0].to_dict()
    shifted = ClassicalCalibrator(params=VPParams(seed=1), ensemble=2).calibrate(img)
    assert shifted.to_dict() in (members[1].to_dict(), members[2].to_dict())


def test_ensemble_skips_unreliable_members_and_raises_only_when_all_are():
    from tests.support.photos import photo

    img = photo("camera")                          # weak structure: only some seeds find a reliable up direction
    members = [ClassicalCalibrator(params=VPParams(seed=k)).calibrate(img) for k in range(5)]
    assert [m.reliable for m in members] == [False, True, False, False, True]
    # One reliable member among three: it is the answer.
    assert ClassicalCalibrator(ensemble=3).calibrate(img).to_dict() == members[1].to_dict()
    # Two among five: both are equally near their median, the first wins.
    assert ClassicalCalibrator(ensemble=5).calibrate(img).to_dict() == members[1].to_dict()
    with pytest.raises(NoVanishingPointsError, match="only a horizontal vanishing point|no vanishing point"):
        ClassicalCalibrator(params=VPParams(seed=0), on_unreliable="raise").calibrate(img)
    flagged = ClassicalCalibrator(ensemble=4).calibrate(BLANK)
    assert not flagged.reliable and flagged.status.startswith(UNRELIABLE + ": ")
    with pytest.raises(NoVanishingPointsError, match="no reliable vanishing points in the 640x480 image: only 0"):
        ClassicalCalibrator(on_unreliable="raise", ensemble=3).calibrate(BLANK)


@pytest.mark.parametrize("bad", [0, 33, 2.5, True, "3"])
def test_ensemble_must_be_a_small_positive_integer(bad):
    with pytest.raises(ValueError, match="ensemble must be an integer from 1 to 32"):
        ClassicalCalibrator(ensemble=bad)
