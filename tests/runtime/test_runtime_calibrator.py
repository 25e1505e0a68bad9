"""The one-call API on real images with small real ONNX models (see runtime_models.toy_model)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from runtime import Calibration, Calibrator, decode_outputs, detect_segments
from runtime.errors import NoSegmentsError

from tests.support.runtime_models import perfect_outputs, toy_model
from tests.support.photos import photo

CAMERA = {k: v[0] for k, v in perfect_outputs("sofi", -9.0, 6.0, 420.0, 640, 640).items()
          if k in ("pred_zvp", "pred_fovy", "pred_hl")}


@pytest.fixture(scope="module", params=["sofi", "ctrlc"])
def calibrator(request, tmp_path_factory):
    path = toy_model(tmp_path_factory.mktemp("models") / f"{request.param}.onnx", request.param, camera=CAMERA)
    return Calibrator(path, threads=1)


def test_calibrate_gives_the_decoded_camera_and_line_classes(calibrator):
    img = photo("rocket")
    h, w = img.shape[:2]
    cal = calibrator.calibrate(img)
    want = decode_outputs(calibrator.spec.arch, {k: v[None] for k, v in CAMERA.items()}, w, h)
    assert isinstance(cal, Calibration) and cal.image_size == (w, h)
    for key in ("pitch", "roll", "vfov", "hfov", "focal_px"):
        assert getattr(cal, key) == pytest.approx(getattr(want, key), abs=1e-4)
    assert cal.pitch == pytest.approx(-9.0, abs=1e-4) and cal.roll == pytest.approx(-6.0, abs=1e-4)
    # Default protocol "crop": the FoV is that of the central square (the short side).
    assert cal.focal_px == pytest.approx(420.0 * min(w, h) / 640, rel=1e-5)
    segs = detect_segments(img)
    np.testing.assert_array_equal(cal.segments, segs)          # < 512 segments: all, in order
    # The toy network calls near-vertical lines vertical and near-horizontal ones horizontal.
    angle = np.degrees(np.arctan2(np.abs(segs[:, 3] - segs[:, 1]), np.abs(segs[:, 2] - segs[:, 0])))
    np.testing.assert_array_equal(cal.line_class == 1, angle > 60)
    np.testing.assert_array_equal(cal.line_class == 2, angle < 30)
    assert cal.lines_backend in ("native", "pylsd") and cal.model_file.endswith(".onnx")
    assert set(cal.raw) >= {"pred_zvp", "pred_fovy", "pred_hl"} and cal.raw["pred_zvp"].shape == (3,)


def test_batch_equals_one_by_one(calibrator, tmp_path):
    path = tmp_path / "coffee.png"
    cv2.imwrite(str(path), photo("coffee"))
    images = [photo("rocket"), path, photo("camera")]
    batch = calibrator.calibrate_batch(images)
    for img, got in zip(images, batch):
        one = calibrator.calibrate(img)
        assert got.image_size == one.image_size
        np.testing.assert_array_equal(got.segments, one.segments)
        np.testing.assert_array_equal(got.line_class, one.line_class)
        np.testing.assert_allclose(got.up, one.up, atol=1e-12)
    assert batch[2].image_size == (512, 512)


def test_a_bad_input_does_not_lose_the_rest_of_the_batch(calibrator, tmp_path):
    from runtime.errors import ImageReadError, SofiEdgeError
    broken = tmp_path / "broken.jpg"
    broken.write_text("not an image")
    flat = np.full((200, 300, 3), 80, np.uint8)
    empty = [np.zeros((0, 0, 3), np.uint8), np.zeros((5, 0, 4), np.uint8), np.uint8(7)]
    images = [photo("rocket"), broken, flat, photo("camera"), *empty]
    with pytest.raises(SofiEdgeError):
        calibrator.calibrate_batch(images)
    out = calibrator.calibrate_batch(images, errors="return")
    assert isinstance(out[1], ImageReadError) and "broken.jpg" in str(out[1])
    assert isinstance(out[2], NoSegmentsError)
    assert [str(o) for o in out[4:]] == ["image array has shape (0, 0, 3): it holds no pixels.",
                                         "image array has shape (5, 0, 4): it holds no pixels.",
                                         "image array has shape (): a single uint8 value, not an image."]
    for i in (0, 3):
        alone = calibrator.calibrate(images[i])
        assert isinstance(out[i], Calibration) and out[i].pitch == pytest.approx(alone.pitch, abs=1e-5)
        np.testing.assert_array_equal(out[i].line_class, alone.line_class)
    assert all(isinstance(o, SofiEdgeError) for o in calibrator.calibrate_batch([broken, flat], errors="return"))


def test_outputs_that_are_no_camera_are_that_inputs_error(tmp_path, capsys):
    from runtime.cli.main import main
    from runtime.errors import OutputValueError

    # Decoded one by one: the batch item whose heads hold a NaN (or a zero zenith) fails alone.
    good = {k: np.asarray(v, np.float64) for k, v in CAMERA.items()}
    batch = {k: np.stack([v, v, v]) for k, v in good.items()}
    batch["pred_zvp"][0, 1] = np.nan
    batch["pred_zvp"][2] = 0.0
    for i in (0, 2):
        with pytest.raises(OutputValueError, match="the model's outputs for this input are no camera"):
            decode_outputs("sofi", batch, 640, 480, index=i)
    assert decode_outputs("sofi", batch, 640, 480, index=1).pitch == decode_outputs("sofi", good, 640, 480).pitch
    # A model that gives NaN: every input is its own error, and the CLI prints no NaN and exits 1.
    broken = toy_model(tmp_path / "nan.onnx", "ctrlc", camera={**CAMERA, "pred_fovy": [np.nan]})
    out = Calibrator(broken).calibrate_batch([photo("rocket"), photo("camera")], errors="return")
    assert all(isinstance(o, OutputValueError) for o in out)
    with pytest.raises(OutputValueError):
        Calibrator(broken).calibrate(photo("rocket"))
    cv2.imwrite(str(tmp_path / "rocket.jpg"), photo("rocket"))
    assert main(["calibrate", str(tmp_path / "rocket.jpg"), "--model", str(broken), "--json"]) == 1
    captured = capsys.readouterr()
    assert "NaN" not in captured.out and "pred_fovy nan" in captured.err and "rocket.jpg" in captured.err


def test_fixed_batch_model_runs_in_chunks(tmp_path):
    cal = Calibrator(toy_model(tmp_path / "b1.onnx", "ctrlc", camera=CAMERA, batch=1))
    out = cal.calibrate_batch([photo("rocket"), photo("camera"), photo("brick")])
    assert [c.image_size for c in out] == [(640, 427), (512, 512), (512, 512)]
    assert all(c.pitch == pytest.approx(-9.0, abs=1e-4) for c in out)


def test_given_segments_and_protocols(tmp_path):
    path = toy_model(tmp_path / "m.onnx", "ctrlc", camera=CAMERA)
    img = np.zeros((800, 480, 3), np.uint8)                    # portrait, and nothing to detect
    segs = np.array([[10, 10, 10, 400], [20, 300, 400, 300], [0, 0, 3, 3]], np.float32)
    crop = Calibrator(path).calibrate(img, segments=segs)
    resize = Calibrator(path, protocol="resize").calibrate(img, segments=segs)
    np.testing.assert_array_equal(crop.segments, segs[:2])     # the 3rd is shorter than 10 px
    assert crop.lines_backend is None and crop.line_class.tolist() == [1, 2]
    assert crop.focal_px == pytest.approx(420.0 * 480 / 640, rel=1e-5)
    assert resize.focal_px == pytest.approx(420.0 * 800 / 640, rel=1e-5)
    with pytest.raises(NoSegmentsError, match="no segment longer than 10 px"):
        Calibrator(path).calibrate(img)
    with pytest.raises(NoSegmentsError, match="given segments"):
        Calibrator(path).calibrate(img, segments=np.zeros((0, 4)))


def test_official_selection_is_seeded(tmp_path):
    path = toy_model(tmp_path / "m.onnx", "ctrlc", camera=CAMERA)
    img = np.concatenate([photo("motorcycle_left")] * 2, axis=1)    # > 512 segments
    a = Calibrator(path, selection="official", seed=3).calibrate(img)
    b = Calibrator(path, selection="official", seed=3).calibrate(img)
    c = Calibrator(path).calibrate(img)
    assert len(detect_segments(img)) > 512 and len(a.segments) == len(c.segments) == 512
    np.testing.assert_array_equal(a.segments, b.segments)
    assert not np.array_equal(a.segments, c.segments)


def test_to_dict_and_draw(calibrator):
    img = photo("coffee")
    cal = calibrator.calibrate(img)
    d = json.loads(json.dumps(cal.to_dict(include_lines=True)))
    assert d["model"]["arch"] == calibrator.spec.arch and d["image_size"] == [600, 400]
    assert len(d["lines"]["segments"]) == d["lines"]["count"] == len(cal.segments)
    drawn = cal.draw(img)
    assert drawn.shape == img.shape and drawn.dtype == np.uint8
    x0, y0 = cal.horizon_points[0]
    x1, y1 = cal.horizon_points[1]
    mid = (int(round((x0 + x1) / 2)), int(round((y0 + y1) / 2)))
    assert tuple(drawn[mid[1], mid[0]]) != tuple(img[mid[1], mid[0]])     # the red horizon is there
    assert drawn[mid[1], mid[0], 2] > 200
    assert not np.array_equal(drawn, img) and np.array_equal(img, photo("coffee"))  # input untouched
