"""The classical calibrator with a known camera: ``focal_px`` and ``principal_point`` (and their CLI flags)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from runtime.classical.calibrator import ClassicalCalibrator
from runtime.cli.main import main
from runtime.errors import InvalidOptionError
from runtime.evaluation import metrics

from tests.support.runtime_models import csv_up
from tests.support.manhattan import BLANK, manhattan_frame, project_segments, random_segments

W, H = 640, 480


def truth_y(up: np.ndarray, focal: float, pp: tuple[float, float]) -> np.ndarray:
    """y (centred px, y down) of the true horizon at x = 0 and x = W for a camera with principal point ``pp``."""
    K = np.array([[focal, 0.0, pp[0]], [0.0, focal, pp[1]], [0.0, 0.0, 1.0]])
    line = np.linalg.inv(K).T @ up
    return -(line[0] * np.array([0.0, W]) + line[2]) / line[1] - H / 2


def error_px(cal, up: np.ndarray, focal: float, pp: tuple[float, float]) -> float:
    return H * metrics.horizon_error(metrics.horizon_y_pixels(cal.horizon, W, H), truth_y(up, focal, pp), H)


@pytest.mark.parametrize("pitch, roll_csv, yaw, pp", [(12.0, -4.0, 30.0, (336.0, 252.0)),
                                                      (-9.0, 3.0, 55.0, (305.0, 226.0))])
def test_a_known_principal_point_gives_the_exact_camera_of_an_off_centre_sensor(pitch, roll_csv, yaw, pp):
    # A tilted camera whose principal point is 16 px and 12 px off the image centre (a cropped photo).
    # Assumed at the centre, the zenith's direction from it is wrong, and so are the roll and the horizon;
    # given, the fit runs with it at the centre and the image-space outputs are moved back onto it.
    focal = (H / 2) / math.tan(math.radians(50.0) / 2)
    up = csv_up(pitch, roll_csv)
    segs = project_segments(manhattan_frame(pitch, roll_csv, yaw), focal, W, H, per_direction=40, seed=2,
                            principal_point=pp)
    blind = ClassicalCalibrator().calibrate(BLANK, segs)
    known = ClassicalCalibrator(principal_point=pp).calibrate(BLANK, segs)
    assert blind.reliable and known.reliable
    assert error_px(blind, up, focal, pp) > 1.5 and metrics.up_vector_errors(blind.up, up)[0] > 0.5
    assert error_px(known, up, focal, pp) < 0.25
    assert metrics.up_vector_errors(known.up, up)[0] < 0.02
    assert known.focal_px == pytest.approx(focal, rel=2e-3)
    assert known.focal_source == "vanishing points"
    # Every image-space output refers to the given principal point, consistently.
    np.testing.assert_allclose(known.K, [[known.focal_px, 0, pp[0]], [0, known.focal_px, pp[1]], [0, 0, 1]])
    zvp = known.K @ known.up
    np.testing.assert_allclose(known.zenith_vp, zvp / zvp[2], rtol=1e-9)
    a, b, c = known.horizon
    assert a * a + b * b == pytest.approx(1.0) and b >= 0
    np.testing.assert_allclose(np.c_[known.horizon_points, [1, 1]] @ known.horizon, 0, atol=1e-9)
    assert known.horizon_points[0, 0] == 0 and known.horizon_points[1, 0] == W
    # The horizon is the zenith's polar line through K: l ∝ K⁻ᵀ·up.
    line = np.linalg.inv(known.K).T @ known.up
    np.testing.assert_allclose(known.horizon, line / np.hypot(line[0], line[1]) * np.sign(line[1]), atol=1e-9)
    for vp in known.vanishing_points[1:]:                          # the horizontal VPs lie on the horizon
        if vp[2] == 1:
            assert abs(vp @ known.horizon) < 0.5
    np.testing.assert_array_equal(known.segments, segs.astype(np.float32))   # the image's own segments


def test_an_ensemble_with_a_known_principal_point_moves_its_medoid_back_too():
    pitch, roll_csv, pp = 7.0, 2.0, (300.0, 255.0)
    focal = (H / 2) / math.tan(math.radians(55.0) / 2)
    segs = project_segments(manhattan_frame(pitch, roll_csv, 40.0), focal, W, H, per_direction=40, seed=6,
                            noise_px=0.2, principal_point=pp)
    cal = ClassicalCalibrator(principal_point=pp, ensemble=3).calibrate(BLANK, segs)
    assert cal.reliable and tuple(cal.K[:2, 2]) == pp
    assert error_px(cal, csv_up(pitch, roll_csv), focal, pp) < 1.0


def test_a_known_focal_is_the_focal_and_fixes_the_horizon_where_the_vanishing_points_do_not():
    # Three horizontal directions 55–65° apart: a Manhattan frame fits them only with a focal far off. Given
    # the focal, the FoV is exact and the horizon and the up direction follow.
    pitch, roll_csv = 10.0, -5.0
    focal = (H / 2) / math.tan(math.radians(50.0) / 2)
    base = manhattan_frame(pitch, roll_csv, 0.0)
    rows = [base[0]] + [math.cos(math.radians(a)) * base[1] + math.sin(math.radians(a)) * base[2]
                        for a in (10.0, 65.0, 130.0)]
    segs = project_segments(np.stack(rows), focal, W, H, per_direction=30)
    cal = ClassicalCalibrator(focal_px=focal).calibrate(BLANK, segs)
    assert cal.reliable and cal.focal_source == "given"
    assert cal.focal_px == pytest.approx(focal, rel=1e-12) and cal.K[0, 0] == cal.focal_px
    assert cal.vfov == pytest.approx(math.degrees(2 * math.atan(H / 2 / focal)), abs=1e-9)
    up = csv_up(pitch, roll_csv)
    assert error_px(cal, up, focal, (W / 2, H / 2)) < 0.25
    assert metrics.up_vector_errors(cal.up, up)[0] < 0.02
    assert cal.to_dict()["quality"]["focal_source"] == "given"


def test_without_structure_the_flagged_prior_camera_keeps_the_given_camera():
    cal = ClassicalCalibrator(focal_px=700.0, principal_point=(300.0, 250.0)).calibrate(BLANK, random_segments(80))
    assert not cal.reliable and cal.confidence == 0
    assert cal.focal_px == pytest.approx(700.0, rel=1e-12)
    np.testing.assert_allclose(cal.K, [[700, 0, 300], [0, 700, 250], [0, 0, 1]])
    assert cal.pitch == 0 and cal.roll == 0
    np.testing.assert_allclose(cal.horizon_points[:, 1], [250.0, 250.0])   # level: through the principal point


def test_the_prior_camera_of_a_lone_vp_passes_through_it_under_the_given_focal():
    # A camera looking down a road (one significant horizontal VP, no zenith): the flagged prior camera is tilted
    # to be orthogonal to that VP's direction, which must be the direction of the VP's image point under the
    # focal the camera is given, so that its horizon passes through the VP.
    focal = 900.0
    d = np.array([0.15, 0.12, 1.0])                          # its VP: 0.15·f right of and 0.12·f below the centre
    segs = project_segments(d[None] / np.linalg.norm(d), focal, W, H, per_direction=40, seed=4)
    segs = np.concatenate([segs, random_segments(40, seed=5)])
    cal = ClassicalCalibrator(focal_px=focal).calibrate(BLANK, segs)
    assert not cal.reliable and cal.focal_px == pytest.approx(focal, rel=1e-12)
    vp = np.array([W / 2 + focal * d[0], H / 2 + focal * d[1], 1.0])
    assert abs(vp @ cal.horizon) < 0.5, vp @ cal.horizon     # px
    assert cal.pitch == pytest.approx(math.degrees(math.atan2(d[1], math.hypot(1, d[0]))), abs=0.3)   # looks up


@pytest.mark.parametrize("kwargs, message", [
    ({"focal_px": 0.0}, "focal_px must be a finite number of pixels > 0"),
    ({"focal_px": float("nan")}, "focal_px must be a finite number of pixels > 0"),
    ({"focal_px": True}, "focal_px must be a finite number of pixels > 0"),
    ({"focal_px": "800"}, "focal_px must be a finite number of pixels > 0"),
    ({"principal_point": (1.0, 2.0, 3.0)}, "principal_point must be two numbers"),
    ({"principal_point": 5.0}, "principal_point must be two numbers"),
    ({"principal_point": (1.0, float("inf"))}, "principal_point must be two finite numbers"),
    ({"principal_point": ("320", 240)}, "principal_point must be two finite numbers"),
    ({"principal_point": (10**400, 240)}, "principal_point must be two finite numbers"),
    ({"focal_px": 10**400}, "focal_px must be a finite number of pixels > 0"),
])
def test_a_malformed_camera_is_refused_with_its_cause(kwargs, message):
    with pytest.raises(InvalidOptionError, match=message):
        ClassicalCalibrator(**kwargs)


@pytest.mark.parametrize("focal", [1e-300, 2.0, 1e6, 1e300])
def test_a_focal_that_does_not_fit_the_image_is_refused_per_image(focal):
    # 2 px and 1e6 px on a 640x480 image: FoV 179.5° and 0.03° — no camera; 1e-300 would underflow.
    with pytest.raises(InvalidOptionError, match=r"does not fit the 640x480 image: it must be 0.01–1000 times half"):
        ClassicalCalibrator(focal_px=focal).calibrate(BLANK, random_segments(20))


def test_a_principal_point_outside_the_image_is_refused_per_image():
    cal = ClassicalCalibrator(principal_point=(700.0, 100.0))
    with pytest.raises(InvalidOptionError, match=r"\(700, 100\) lies outside the 640x480 image"):
        cal.calibrate(BLANK, random_segments(20))
    # In a batch it is that image's error; the others are calibrated.
    wide = np.zeros((480, 800, 3), np.uint8)
    out = cal.calibrate_batch([BLANK, wide], [random_segments(20), random_segments(20, width=800)], errors="return")
    assert isinstance(out[0], InvalidOptionError) and out[1].K[0, 2] == 700.0


def drawn(segs: np.ndarray, path) -> str:
    """The segments drawn black on white into ``path`` (a PNG), for LSD to find again."""
    import cv2

    image = np.full((H, W, 3), 255, np.uint8)
    for x1, y1, x2, y2 in segs:
        cv2.line(image, (round(x1), round(y1)), (round(x2), round(y2)), (0, 0, 0), 2, cv2.LINE_AA)
    cv2.imwrite(str(path), image)
    return str(path)


def assert_cli_refuses(path: str, cases: list, capsys) -> None:
    """Each ``(argv, message)``: ``calibrate path *argv`` exits 2 with ``message`` on stderr."""
    for argv, message in cases:
        with pytest.raises(SystemExit) as exit_info:
            code = main(["calibrate", path, *argv])
            raise SystemExit(code)
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err


def test_the_cli_takes_the_camera_and_refuses_it_for_a_network(tmp_path, capsys):
    focal = (H / 2) / math.tan(math.radians(50.0) / 2)
    path = drawn(project_segments(manhattan_frame(8.0, 2.0, 35.0), focal, W, H, per_direction=40, seed=3,
                                  principal_point=(330.0, 250.0)), tmp_path / "scene.png")
    assert main(["calibrate", path, "--json", "--focal-px", f"{focal}", "--principal-point", "330,250"]) == 0
    row = json.loads(capsys.readouterr().out)
    row = row[0] if isinstance(row, list) else row
    assert row["focal_px"] == pytest.approx(focal) and row["quality"]["focal_source"] == "given"
    assert row["K"][0][2] == 330.0 and row["K"][1][2] == 250.0
    assert abs(row["pitch"] - 8.0) < 0.5 and abs(row["roll"] + 2.0) < 0.5
    assert_cli_refuses(path, [(["--principal-point", "330"], "expected CX,CY"),
                              (["--principal-point", "a,b"], "expected CX,CY"),
                              (["--focal-px", "-1"], "--focal-px must be a finite number of pixels > 0"),
                              (["--model", str(tmp_path / "m.onnx"), "--focal-px", "500"],
                               "are for the classical calibrator"),
                              (["--engine", "openvino"], "--engine openvino choose how a network model runs"),
                              (["--provider", "cpu", "--engine", "onnxruntime"],
                               "--engine onnxruntime and --provider cpu choose how a network model runs")], capsys)


def test_the_manhattan_frame_is_fitted_under_a_known_focal():
    # A level camera looking straight down a street: one finite VP at the centre, the other two directions'
    # lines parallel in the image. Nothing there fixes the focal (the blind fit holds its prior); given it,
    # the frame is fitted under it, hypotheses included, and reported as observed.
    from runtime.classical.vanishing import fit_manhattan

    focal = 700.0
    frame = manhattan_frame(0.0, 0.0, 0.0)
    segs = project_segments(frame, focal, W, H, per_direction=40, seed=7)
    blind = fit_manhattan(segs, W, H)
    assert not blind.focal_observed
    f_n = focal / (min(W, H) / 2)
    fit = fit_manhattan(segs, W, H, focal_n=f_n)
    assert fit.focal_observed and fit.focal_n == f_n and fit.focal_sigma == 0.0
    for row in frame:                                          # each true direction is one of the fitted ones
        assert np.degrees(np.arccos(np.abs(fit.directions @ row).max())) < 0.05


def test_with_camera_keeps_every_other_option():
    from runtime.classical.horizon import KNOWN_PP_SIGMA, HorizonParams
    from runtime.classical.vanishing import VPParams

    base = ClassicalCalibrator("opencv", params=VPParams(seed=3), horizon=HorizonParams(pp_sigma=0.05), ensemble=2,
                               on_unreliable="raise", principal_point=(1.0, 2.0))
    other = base.with_camera(focal_px=600.0)
    assert (other.lines_backend, other.params.seed, other.ensemble, other.on_unreliable) == ("opencv", 3, 2, "raise")
    assert other.focal_px == 600.0 and other.principal_point is None
    assert other.horizon_params.pp_sigma == 0.05                      # the given σ, not the known point's
    assert base.horizon_params.pp_sigma == KNOWN_PP_SIGMA
    assert base.with_camera(principal_point=(5.0, 6.0)).horizon_params.pp_sigma == KNOWN_PP_SIGMA
    with pytest.raises(InvalidOptionError, match="focal_px must be"):
        base.with_camera(focal_px=-1.0)
    rough = ClassicalCalibrator(focal_sigma=0.1).with_camera(focal_px=600.0)   # the σ applies to that focal
    assert (rough.focal_px, rough.focal_sigma) == (600.0, 0.1)


# --------------------------------------------------------------------------- a focal known roughly: a prior

def _two_vp_scene(pitch: float = 9.0, roll_csv: float = -3.0, yaw: float = 35.0) -> tuple[np.ndarray, float, np.ndarray]:
    """Exact segments of a tilted camera whose two horizontal VPs are finite (the focal is observable)."""
    focal = (H / 2) / math.tan(math.radians(50.0) / 2)
    segs = project_segments(manhattan_frame(pitch, roll_csv, yaw), focal, W, H, per_direction=40, seed=8)
    return segs, focal, csv_up(pitch, roll_csv)


def test_a_rough_focal_as_a_prior_gives_way_to_the_vanishing_points():
    # Held, a focal 20 % long is the camera's focal, and the up direction follows it (the pitch is off; the
    # horizon, which the horizontal VPs fix, is not); as a prior of σ 10 % it is outweighed where the segments
    # fix the focal (two finite VPs and the zenith).
    segs, focal, up = _two_vp_scene()
    held = ClassicalCalibrator(focal_px=1.2 * focal).calibrate(BLANK, segs)
    prior = ClassicalCalibrator(focal_px=1.2 * focal, focal_sigma=0.1).calibrate(BLANK, segs)
    blind = ClassicalCalibrator().calibrate(BLANK, segs)
    assert held.focal_px == pytest.approx(1.2 * focal, rel=1e-12) and held.focal_source == "given"
    assert prior.reliable and prior.focal_source == "prior" and prior.status == "ok"
    assert abs(math.log(blind.focal_px / focal)) < 0.002
    # The zenith–horizon focal (σ 1 %) outweighs the prior and the frame; the prior still pulls it its way.
    assert 0.0005 < math.log(prior.focal_px / focal) < 0.004, prior.focal_px / focal      # measured 0.18 %
    short = ClassicalCalibrator(focal_px=focal / 1.2, focal_sigma=0.1).calibrate(BLANK, segs)
    assert -0.004 < math.log(short.focal_px / focal) < -0.0005, short.focal_px / focal
    three = ClassicalCalibrator(focal_px=1.2 * focal, focal_sigma=0.1, ensemble=3).calibrate(BLANK, segs)
    assert three.focal_source == "prior" and 0.0005 < math.log(three.focal_px / focal) < 0.004
    assert error_px(prior, up, focal, (W / 2, H / 2)) < 0.5
    assert metrics.up_vector_errors(prior.up, up)[0] < 0.05 < 1.0 < metrics.up_vector_errors(held.up, up)[0]
    assert prior.to_dict()["quality"]["focal_source"] == "prior"


def test_beside_a_prior_the_frames_focal_counts_at_the_floored_sigma():
    # The combination in log f, before the zenith–horizon focal joins: the frame's (formal σ 0.08 % here, but
    # counted at min_focal_sigma) and the prior's, each by its precision — with equal σ their geometric mean.
    from runtime.classical.horizon import HorizonParams, _combine, _focal_terms
    from runtime.classical.vanishing import VPParams, fit_manhattan

    segs, _, _ = _two_vp_scene()
    fit = fit_manhattan(segs, W, H)
    assert fit.focal_observed and fit.focal_sigma < 0.01
    prior = (math.log(1.3 * fit.focal_n), 0.1)
    terms = _focal_terms(fit, VPParams(), HorizonParams(), prior)
    assert terms == [(math.log(fit.focal_n), 0.1), prior]
    f, sigma = _combine(terms)
    assert f == pytest.approx(fit.focal_n * math.sqrt(1.3), rel=1e-12) and sigma == pytest.approx(0.1 / math.sqrt(2))
    assert _focal_terms(fit, VPParams(), HorizonParams(), None) == [(math.log(fit.focal_n), fit.focal_sigma)]


def test_a_focal_prior_replaces_the_default_fov_where_the_segments_do_not_fix_the_focal():
    # A level camera looking down a street: nothing fixes the focal, so the blind result is the default FoV
    # (flagged in status and confidence); with a prior it is the prior's focal, and the horizon is unchanged.
    focal = 700.0
    segs = project_segments(manhattan_frame(0.0, 0.0, 0.0), focal, W, H, per_direction=40, seed=7)
    blind = ClassicalCalibrator().calibrate(BLANK, segs)
    prior = ClassicalCalibrator(focal_px=740.0, focal_sigma=0.1).calibrate(BLANK, segs)
    assert blind.focal_source == "default" and blind.status == "ok, focal from the default FoV"
    assert prior.focal_source == "prior" and prior.status == "ok"
    assert prior.focal_px == pytest.approx(740.0, rel=1e-9)
    np.testing.assert_allclose(prior.horizon_points, blind.horizon_points, atol=1e-6)
    # Confidence: no default-focal factor 0.6 (its horizon σ differs a little: the level model uses the focal).
    def without_sigma(cal):
        return cal.confidence / math.exp(-cal.horizon_sigma / 0.02)
    assert without_sigma(prior) == pytest.approx(without_sigma(blind) / 0.6, rel=1e-9)


def test_a_focal_prior_leaves_the_flagged_prior_camera_at_that_focal():
    cal = ClassicalCalibrator(focal_px=700.0, focal_sigma=0.2).calibrate(BLANK, random_segments(80))
    assert not cal.reliable and cal.focal_px == pytest.approx(700.0, rel=1e-12) and cal.focal_source == "prior"


@pytest.mark.parametrize("sigma", [0.0, -0.1, 1e-300, 0.005, float("nan"), float("inf"), 1.5, True, "0.1", 10**400])
def test_a_malformed_focal_sigma_is_refused_with_its_cause(sigma):
    # (1e-300 would square to 0 in the precision weights; below a held focal's 1 % a focal is held, not a prior.)
    with pytest.raises(InvalidOptionError, match=r"focal_sigma must be a number from 0.01 to 1 "):
        ClassicalCalibrator(focal_px=700.0, focal_sigma=sigma)
    assert ClassicalCalibrator(focal_px=700.0, focal_sigma=0.01).focal_sigma == 0.01   # the range's ends are in
    assert ClassicalCalibrator(focal_px=700.0, focal_sigma=1).focal_sigma == 1.0


def test_the_cli_takes_a_focal_prior_and_refuses_it_alone(tmp_path, capsys):
    segs, focal, _ = _two_vp_scene()
    path = drawn(segs, tmp_path / "scene.png")
    assert main(["calibrate", path, "--json", "--focal-px", f"{1.2 * focal}", "--focal-sigma", "0.1"]) == 0
    row = json.loads(capsys.readouterr().out)
    row = row[0] if isinstance(row, list) else row
    assert row["quality"]["focal_source"] == "prior"
    assert abs(math.log(row["focal_px"] / focal)) < 0.5 * math.log(1.2)
    assert_cli_refuses(path, [(["--focal-sigma", "0.1"], "give --focal-px too"),
                              (["--focal-px", "500", "--focal-sigma", "2"], "--focal-sigma must be a number from 0.01 to 1"),
                              (["--focal-px", "500", "--focal-sigma", "nan"], "--focal-sigma must be a number from 0.01"),
                              (["--model", str(tmp_path / "m.onnx"), "--focal-sigma", "0.1"],
                               "are for the classical calibrator")], capsys)


def test_a_focal_sigma_without_a_focal_is_refused_not_ignored():
    template = ClassicalCalibrator(focal_sigma=0.1)       # a template for with_camera: each image its own focal
    with pytest.raises(InvalidOptionError, match=r"focal_sigma=0.1 is the uncertainty of a given focal, and no "
                                                 r"focal_px is given"):
        template.calibrate(BLANK, random_segments(20))
    segs, focal, _ = _two_vp_scene()
    cal = template.with_camera(focal_px=1.2 * focal).calibrate(BLANK, segs)
    assert cal.focal_source == "prior" and abs(math.log(cal.focal_px / focal)) < 0.5 * math.log(1.2)


def test_the_cli_takes_a_principal_point_that_starts_with_a_minus_sign(tmp_path, capsys):
    from runtime.cli.common import attach_pair_values

    assert attach_pair_values(["calibrate", "a.jpg", "--principal-point", "-5,10", "--focal-px", "-1"]) == \
        ["calibrate", "a.jpg", "--principal-point=-5,10", "--focal-px", "-1"]
    assert attach_pair_values(["--principal-point", "-h"]) == ["--principal-point", "-h"]   # an option stays one
    path = drawn(random_segments(30), tmp_path / "scene.png")
    # argparse alone would stop at "expected one argument"; the point reaches the calibrator, which names it.
    code = main(["calibrate", path, "--principal-point", "-5,10"])
    err = capsys.readouterr().err
    assert code != 0 and "the principal point (-5, 10) lies outside the 640x480 image" in err
