"""Postprocessing against exact geometry: a known camera → perfect outputs → decode → the camera."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from runtime import decode_outputs
from runtime.errors import ModelOutputError
from runtime.pipeline.decode import horizon_border_points, up_from_zvp

from tests.support.runtime_models import csv_up, perfect_outputs

SIZES = [(640, 640), (1200, 900), (480, 800)]          # square, landscape, portrait
CAMERAS = [(0.0, 0.0, 500.0), (12.5, -7.0, 350.0), (-25.0, 18.0, 900.0), (3.0, 0.5, 2500.0)]  # pitch, CSV roll, focal


@pytest.mark.parametrize("arch", ["sofi", "ctrlc", "mscc"])
@pytest.mark.parametrize("size", SIZES)
@pytest.mark.parametrize("protocol", ["crop", "resize"])
def test_perfect_outputs_recover_the_camera(arch, size, protocol):
    w, h = size
    for pitch, roll_csv, focal in CAMERAS:
        # SOFI's heads are raw: any scale and sign of the homogeneous vectors must decode the same.
        for scale in ((1.0, -3.7) if arch == "sofi" else (1.0,)):
            out = perfect_outputs(arch, pitch, roll_csv, focal, w, h, protocol, scale=scale)
            cal = decode_outputs(arch, out, w, h, protocol=protocol)
            assert cal.pitch == pytest.approx(pitch, abs=1e-6)
            assert cal.roll == pytest.approx(-roll_csv, abs=1e-6)          # official decomposition: −CSV roll
            assert cal.focal_px == pytest.approx(focal, rel=1e-9)
            np.testing.assert_allclose(cal.up, csv_up(pitch, roll_csv), atol=1e-9)
            assert cal.vfov == pytest.approx(math.degrees(2 * math.atan(h / (2 * focal))), abs=1e-6)
            assert cal.hfov == pytest.approx(math.degrees(2 * math.atan(w / (2 * focal))), abs=1e-6)
            np.testing.assert_allclose(cal.K, [[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1]], atol=1e-9)
            # The horizon is the image of the plane ⟂ up: K⁻ᵀ·up; the zenith VP is K·up.
            want = np.linalg.inv(cal.K).T @ cal.up
            want = want / np.hypot(*want[:2]) * np.sign(want[1])
            np.testing.assert_allclose(cal.horizon, want, atol=1e-9 * max(1.0, abs(want[2])))
            vp = cal.K @ cal.up
            if abs(vp[2]) > 1e-12:
                np.testing.assert_allclose(cal.zenith_vp, vp / vp[2], rtol=1e-9, atol=1e-6)
            else:
                assert cal.zenith_vp[2] == 0.0
            for x, y in cal.horizon_points:
                assert cal.horizon @ [x, y, 1.0] == pytest.approx(0.0, abs=1e-6)
            np.testing.assert_allclose(cal.horizon_points[:, 0], [0, w])


def test_fov_reference_follows_the_protocol():
    # Portrait: "crop" means the network saw the central w×w square, "resize" the whole height.
    w, h, fovy = 480, 800, math.radians(50)
    out = {"pred_zvp": np.array([[0.0, -1.0, 0.0]]), "pred_fovy": np.array([[fovy]]),
           "pred_hl": np.array([[0.0, 1.0, 0.0]])}
    crop = decode_outputs("ctrlc", out, w, h, protocol="crop")
    resize = decode_outputs("ctrlc", out, w, h, protocol="resize")
    assert crop.focal_px == pytest.approx((w / 2) / math.tan(fovy / 2))
    assert resize.focal_px == pytest.approx((h / 2) / math.tan(fovy / 2))
    assert resize.vfov == pytest.approx(50.0)
    assert crop.hfov == pytest.approx(50.0)
    # Landscape: both protocols agree (the height is the short side).
    a = decode_outputs("ctrlc", out, h, w, protocol="crop")
    b = decode_outputs("ctrlc", out, h, w, protocol="resize")
    assert a.focal_px == pytest.approx(b.focal_px) and a.vfov == pytest.approx(50.0)


def test_sign_conventions():
    w = h = 512
    # Looking up: the zenith VP is above the centre and the horizon below it.
    up_cam = decode_outputs("sofi", perfect_outputs("sofi", 20.0, 0.0, 400.0, w, h), w, h)
    assert up_cam.pitch > 0 and up_cam.zenith_vp[1] < h / 2 and up_cam.horizon_points[0, 1] > h / 2
    # roll > 0 ⇔ the horizon descends to the right (y down); roll = atan(slope).
    cal = decode_outputs("sofi", perfect_outputs("sofi", 0.0, -10.0, 400.0, w, h), w, h)
    (x0, y0), (x1, y1) = cal.horizon_points
    assert cal.roll == pytest.approx(10.0) and y1 > y0
    assert math.degrees(math.atan2(y1 - y0, x1 - x0)) == pytest.approx(cal.roll)
    # The upright solution (up_y < 0) whatever the sign of the predicted VP.
    z = np.array([0.1, 2.0, -0.3])
    np.testing.assert_array_equal(up_from_zvp(z, 1.5), up_from_zvp(-z, 1.5))
    assert up_from_zvp(z, 1.5)[1] < 0



def test_the_zenith_vps_scale_is_free_to_the_ends_of_float64():
    # Its norm overflowed at 1e200 (up 0, zenith NaN in the JSON) and underflowed at 1e-200 (pitch 90°).
    w, h = 640, 480
    out = perfect_outputs("ctrlc", 7.0, -4.0, 500.0, w, h)
    want = decode_outputs("ctrlc", out, w, h)
    for scale in (1e200, 1e-200, 1e300, 1e-300):
        got = decode_outputs("ctrlc", {**out, "pred_zvp": out["pred_zvp"].astype(np.float64) * scale}, w, h)
        assert got.pitch == pytest.approx(want.pitch, abs=1e-9) and got.roll == pytest.approx(want.roll, abs=1e-9)
        np.testing.assert_allclose(got.zenith_vp, want.zenith_vp, rtol=1e-9)

def test_vanishing_point_at_infinity_and_vertical_horizon():
    out = {"pred_zvp": np.array([[0.0, -1.0, 0.0]]), "pred_fovy": np.array([[1.0]]),
           "pred_hl": np.array([[0.0, 1.0, 0.0]])}
    cal = decode_outputs("ctrlc", out, 640, 480)
    np.testing.assert_allclose(cal.zenith_vp, [0.0, -1.0, 0.0])
    assert cal.pitch == 0.0 and cal.roll == 0.0
    np.testing.assert_allclose(cal.horizon_points, [[0, 240], [640, 240]])
    pts = horizon_border_points(np.array([1.0, 0.0, -100.0]), 640, 480)     # x = 100
    np.testing.assert_allclose(pts, [[100, 0], [100, 480]])


@pytest.mark.parametrize("arch", ["sofi", "ctrlc"])
def test_line_classes_and_scores(arch):
    classes = np.array([1, 2, 0, 1, 2, 2])
    segs = np.arange(24, dtype=np.float32).reshape(6, 4)
    out = perfect_outputs(arch, 5.0, 1.0, 500.0, 640, 480, line_class=classes)
    cal = decode_outputs(arch, out, 640, 480, segments=segs)
    np.testing.assert_array_equal(cal.line_class, classes)
    expected = np.where(classes > 0, 1 / (1 + math.exp(-8)), 1 / (1 + math.exp(8)))
    np.testing.assert_allclose(cal.line_score, expected, rtol=1e-6)
    np.testing.assert_array_equal(cal.segments, segs)
    d = json.loads(json.dumps(cal.to_dict(include_lines=True)))
    assert d["lines"]["vertical"] == 2 and d["lines"]["horizontal"] == 3
    assert d["lines"]["class"][:3] == ["vertical", "horizontal", "other"]


def test_to_dict_keys_and_aux_layer():
    out = perfect_outputs("ctrlc", 4.0, 2.0, 600.0, 800, 600)
    aux = {f"{k}_aux4": v for k, v in perfect_outputs("ctrlc", -6.0, 1.0, 300.0, 800, 600).items()}
    cal = decode_outputs("ctrlc", {**out, **aux}, 800, 600, layer=4, model_file="m.onnx")
    assert cal.pitch == pytest.approx(-6.0) and cal.focal_px == pytest.approx(300.0)
    d = json.loads(json.dumps(cal.to_dict()))
    for key in ("pitch", "roll", "vfov", "hfov", "focal_px", "K", "zenith_vp", "up", "horizon",
                "horizon_points", "image_size", "model"):
        assert key in d
    assert d["image_size"] == [800, 600] and d["model"] == {"arch": "ctrlc", "file": "m.onnx"}
    assert np.array(d["K"]).shape == (3, 3) and np.array(d["horizon_points"]).shape == (2, 2)


def test_unknown_semantics_and_missing_outputs_are_clear():
    out = perfect_outputs("ctrlc", 0.0, 0.0, 500.0, 640, 480)
    with pytest.raises(ModelOutputError, match="fovy semantics"):
        decode_outputs("ctrlc", out, 640, 480, semantics={"fovy": "degrees"})
    with pytest.raises(ModelOutputError, match="pred_hl"):
        decode_outputs("ctrlc", {k: v for k, v in out.items() if k != "pred_hl"}, 640, 480)


@pytest.mark.parametrize("arch", ["sofi", "ctrlc"])
def test_batched_outputs_decode_item_by_item(arch):
    a = perfect_outputs(arch, 5.0, 1.0, 500.0, 640, 480, line_class=np.array([1, 2]))
    b = perfect_outputs(arch, -8.0, 2.0, 300.0, 640, 480, line_class=np.array([2, 0]))
    both = {k: np.concatenate([a[k], b[k]]) for k in a}
    for index, (pitch, focal, classes) in enumerate([(5.0, 500.0, [1, 2]), (-8.0, 300.0, [2, 0])]):
        cal = decode_outputs(arch, both, 640, 480, segments=np.zeros((2, 4)), index=index)
        assert cal.pitch == pytest.approx(pitch) and cal.focal_px == pytest.approx(focal)
        assert cal.line_class.tolist() == classes
        assert cal.raw["pred_zvp"].shape == (3,) and cal.raw["pred_vline_logits" if arch != "sofi"
                                                            else "pred_line_class_logits"].shape[0] == 512
