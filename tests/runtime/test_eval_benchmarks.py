"""The horizon benchmarks' layouts (Eurasian Cities, York Urban DB): readers, protocol, CLI, summaries.

The sets are written here from rendered scenes with exact cameras (ECD's ``gt.csv``; YUD's .mat
files through ``scipy.io.savemat``, in the structure the dataset's authors distribute).
"""
from __future__ import annotations

import csv
import json
import math
import os
import re
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.io import savemat

from runtime import decode_outputs
from runtime.cli import main as cli
from runtime.errors import DatasetError
from runtime.evaluation import datasets
from runtime.evaluation import metrics as M
from runtime.evaluation import synth
from runtime.evaluation.datasets import lezama_yud_horizon, read_dataset
from runtime.evaluation.evaluate import evaluate, summarize, write_outputs
from tests.support.runtime_models import toy_model

ECD_HEADER = ["file", "width", "height", "hor_a", "hor_b", "hor_c", "ecd_index", "lezama_split"]
FLIP = np.diag([1.0, -1.0, 1.0])                          # y down ↔ YUD's y up


class LevelCentre:
    """A predictor that always answers a level camera (horizon through the image centre), 60° FoV."""

    lines_backend = None

    def calibrate(self, image: np.ndarray, segments=None):
        h, w = image.shape[:2]
        f_n = 1 / math.tan(math.radians(30))
        out = {"pred_zvp": np.array([0.0, -1.0, 0.0]), "pred_fovy": np.array([math.radians(60)]),
               "pred_hl": np.array([0.0, -1.0, 0.0 * f_n])}
        return decode_outputs("sofi", out, w, h, protocol="crop",
                              semantics={"zvp": "unit_homogeneous", "hl": "unit_homogeneous", "fovy": "radians"})


class TrueCamera:
    """A predictor that answers each image's exact synthetic camera (by image size → camera)."""

    lines_backend = None

    def __init__(self, cameras: dict) -> None:
        self.cameras = cameras

    def calibrate(self, image: np.ndarray, segments=None):
        h, w = image.shape[:2]
        cam = self.cameras[(w, h)]
        f_n = 2 * cam.focal_px / min(w, h)
        up = cam.up
        z = up if up[2] >= 0 else -up
        out = {"pred_zvp": np.array([f_n * z[0], f_n * z[1], z[2]]),
               "pred_fovy": np.array([2 * math.atan(1 / f_n)]),
               "pred_hl": np.array([up[0], up[1], f_n * up[2]])}
        return decode_outputs("sofi", out, w, h, protocol="crop",
                              semantics={"zvp": "unit_homogeneous", "hl": "unit_homogeneous", "fovy": "radians"})


def _write_ecd(root: Path, lines: list[tuple[float, float, float]], size=(320, 240)) -> None:
    (root / "images").mkdir(parents=True)
    with open(root / "gt.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(ECD_HEADER)
        for i, line in enumerate(lines, 1):
            name = f"images/{i:03d}.jpg"
            cv2.imwrite(str(root / name), synth.sample(3, i, *size).image)
            writer.writerow([name, *size, *line, i, "train" if i == 1 else "test"])


def _line_through(x0: float, y0: float, x1: float, y1: float) -> tuple[float, float, float]:
    """``a·x + b·y + c = 0`` through two pixel points, (a, b) unit (the ECD convention)."""
    line = np.cross([x0, y0, 1.0], [x1, y1, 1.0])
    return tuple(line / math.hypot(line[0], line[1]))


def test_ecd_layout_gives_the_hand_computed_errors_and_auc(tmp_path):
    # Image 1: horizon from y = 0.3·H at x = 0 to 0.6·H at x = W; image 2: level at 0.45·H. A level
    # horizon through the centre is off by max(0.2, 0.1) = 0.2 and by 0.05 of the height.
    _write_ecd(tmp_path, [_line_through(0, 72, 320, 144), _line_through(0, 108, 320, 108)])
    items, split = read_dataset("ecd", tmp_path)
    assert split == tmp_path / "gt.csv" and [it.subset for it in items] == ["train", "test"]
    run = evaluate(items, LevelCentre())
    assert [r["hl-err"] for r in run.rows] == pytest.approx([0.2, 0.05], abs=1e-12)
    summary = summarize(run, auc_rule="trapezoid", dataset="ecd")
    # Lezama's trapezoid on [0, 0.25]: (0.2 − 0.05)·(½ + 1)/2 + (0.25 − 0.2)·1 = 0.1625 of 0.25; SOFI's
    # step AA(): (0.2 − 0.05)·½ + (0.25 − 0.2)·1 = 0.125.
    assert summary["auc_rule"] == "trapezoid" and summary["auc"]["0.25"] == pytest.approx(65.0, abs=1e-9)
    assert summarize(run, dataset="ecd")["auc"]["0.25"] == pytest.approx(50.0, abs=1e-9)
    assert summary["subsets"] == {"test": {"images": 1, "auc@0.25": pytest.approx(80.0)},
                                  "train": {"images": 1, "auc@0.25": pytest.approx(20.0)}}
    assert summary["confidence"] is None                  # the predictor has no confidence
    assert "angle-err" not in summary["errors"]            # no camera in ECD's ground truth


def test_an_image_that_fails_counts_as_a_miss_in_every_auc(tmp_path):
    # Three images, the level-centre answer off by 0.2, 0.05 and 0.05; the third image's file is junk.
    _write_ecd(tmp_path, [_line_through(0, 72, 320, 144), _line_through(0, 108, 320, 108),
                          _line_through(0, 108, 320, 108)])
    (tmp_path / "images" / "003.jpg").write_bytes(b"not a JPEG")
    run = evaluate(read_dataset("ecd", tmp_path)[0], LevelCentre())
    assert [r["hl-err"] for r in run.rows] == pytest.approx([0.2, 0.05]) and len(run.failures) == 1
    summary = summarize(run, auc_rule="trapezoid", dataset="ecd")
    # Over three images, the third a miss: x = 0.05, 0.2, 0.25, 0.25; y = ⅓, ⅔, 1, 1 → 0.15·½ + 0.05·⅚.
    assert summary["auc"]["0.25"] == pytest.approx((0.15 * 0.5 + 0.05 * 5 / 6) / 0.25 * 100)
    assert summary["auc_ran"]["0.25"] == pytest.approx(65.0)            # the two that ran, beside it
    assert summary["images"] == 2 and summary["failed"] == 1
    # Image 3 is in the test subset: a miss there too (0.05 and a miss: 0.2·(½ + 1)/2 of 0.25).
    assert summary["subsets"]["test"] == {"images": 2, "auc@0.25": pytest.approx(60.0)}
    assert summary["subsets"]["train"] == {"images": 1, "auc@0.25": pytest.approx(20.0)}
    # The CLI says so, and the step rule is there for SOFI's tables.
    code = cli.main(["eval", "--dataset", "ecd", "--root", str(tmp_path), "--model", "classical",
                     "--out", str(tmp_path / "out"), "--auc", "step"])
    saved = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert code == 1 and saved["auc_rule"] == "step" and saved["failed"] == 1 and saved["images"] == 2
    errors = [float(r["hl-err"]) for r in csv.DictReader(open(tmp_path / "out" / "per_image.csv"))]
    assert saved["auc"]["0.25"] == pytest.approx(M.auc(np.array(errors + [math.inf]), 0.25))
    assert saved["confidence"]["auc@0.25_all"] == pytest.approx(saved["auc"]["0.25"])
    assert saved["confidence"]["large_errors"] >= 1                      # the miss, in the least confident


def test_ecd_cli_with_the_classical_calibrator_finds_rendered_horizons(tmp_path):
    cams = [synth.sample(3, i, 320, 240).camera for i in (1, 2, 3)]
    _write_ecd(tmp_path / "ecd", [tuple(c.horizon / math.hypot(*c.horizon[:2])) for c in cams])
    out = tmp_path / "out"
    assert cli.main(["eval", "--dataset", "ecd", "--root", str(tmp_path / "ecd"), "--model", "classical",
                "--out", str(out)]) == 0
    rows = list(csv.DictReader(open(out / "per_image.csv")))
    assert [r["subset"] for r in rows] == ["train", "test", "test"]
    errors = [float(r["hl-err"]) for r in rows]
    assert max(errors) < 0.02, errors                     # the rendered GT horizon, found from the pixels
    assert all(0.0 <= float(r["confidence"]) <= 1.0 and r["reliable"] in ("0", "1") for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["confidence"]["auc@0.25_all"] == pytest.approx(M.auc_trapezoid(np.array(errors), 0.25))
    assert set(summary["subsets"]) == {"train", "test"}
    # A network on these 320x240 photos gets the centre crop by default (resize stretched the image while
    # the lines are normalised by the short side), and the rows record it.
    model = toy_model(tmp_path / "toy.onnx", "sofi")
    assert cli.main(["eval", "--dataset", "ecd", "--root", str(tmp_path / "ecd"), "--model", str(model),
                     "--out", str(tmp_path / "net")]) == 0
    assert json.loads((tmp_path / "net" / "summary.json").read_text())["protocol"] == "crop"


def test_ecd_reader_rejects_other_files(tmp_path):
    (tmp_path / "gt.csv").write_text("file,a,b\nimages/001.jpg,1,2\n")
    with pytest.raises(DatasetError, match="hor_a"):
        read_dataset("ecd", tmp_path)
    (tmp_path / "gt.csv").write_text("file,hor_a,hor_b,hor_c\nimages/001.jpg,0,0,5\n")
    with pytest.raises(DatasetError, match="not a line"):
        read_dataset("ecd", tmp_path)
    # Not text, or a field beyond csv's limit: named, not a traceback; a byte-order mark is text.
    (tmp_path / "gt.csv").write_bytes(b"file,hor_a,hor_b,hor_c\nimages/\xff\xfe.jpg,0,1,5\n")
    with pytest.raises(DatasetError, match=r"gt.csv is not UTF-8 text \(byte 30: invalid start byte\)"):
        read_dataset("ecd", tmp_path)
    (tmp_path / "gt.csv").write_text("file,hor_a,hor_b,hor_c\nimages/001.jpg,0,1,5," + "x" * 200_000 + "\n")
    with pytest.raises(DatasetError, match=r"gt.csv is not a readable CSV \(field larger than field limit"):
        read_dataset("ecd", tmp_path)
    (tmp_path / "gt.csv").write_bytes(b"\xef\xbb\xbffile,hor_a,hor_b,hor_c\nimages/001.jpg,0,1,5\n")
    assert read_dataset("ecd", tmp_path)[0][0].gt.horizon_px == (0.0, 1.0, 5.0)
    # A column named twice (DictReader took the last silently) and Python's "1_0" (= 10) are refused.
    (tmp_path / "gt.csv").write_text("file,hor_a,hor_b,hor_c,hor_c\nimages/001.jpg,0,1,5,-50\n")
    with pytest.raises(DatasetError, match=r"has the column\(s\) \['hor_c'\] more than once"):
        read_dataset("ecd", tmp_path)
    (tmp_path / "gt.csv").write_text("file,hor_a,hor_b,hor_c\nimages/001.jpg,0,1,1_0\n")
    with pytest.raises(DatasetError, match=r"gt.csv:2: hor_a/hor_b/hor_c are not numbers"):
        read_dataset("ecd", tmp_path)
    (tmp_path / "hlw.csv").write_text("a.jpg,1_0,2,3,4\n")
    with pytest.raises(DatasetError, match=r"hlw.csv:1: column 1 is not a number"):
        read_dataset("hlw", tmp_path, tmp_path / "hlw.csv")
    (tmp_path / "gt.csv").write_text("hor_a,hor_b,hor_c,file\n0,1,-100\n")      # the row's file is missing
    with pytest.raises(DatasetError, match=r"gt.csv:2: no image in the file column"):
        read_dataset("ecd", tmp_path)
    # A line farther from the image than any horizon is that image's problem, as HLW's (scored, ~1e297).
    (tmp_path / "gt.csv").write_text("file,hor_a,hor_b,hor_c\nimages/001.jpg,0,1,-1e300\nimages/002.jpg,0,1,-100\n")
    items, _ = read_dataset("ecd", tmp_path)
    assert items[0].problem == ("%s:2: the horizon (0.0, 1.0, -1e+300) passes 1e+300 px from the image's corner, "
                                "beyond 1e+07 px; it is not an image's." % (tmp_path / "gt.csv"))
    assert items[1].problem == "" and items[1].gt.horizon_px == (0.0, 1.0, -100.0)
    # A split file beyond 16 MiB is refused before csv reads it (50 MB of commas took 478 MB).
    with open(tmp_path / "gt.csv", "wb") as fh:
        fh.write(b"file,hor_a,hor_b,hor_c\n")
        fh.truncate(datasets.MAX_SPLIT_BYTES + 1)
    with pytest.raises(DatasetError, match=rf"gt.csv is {datasets.MAX_SPLIT_BYTES + 1} bytes, more than a split file's"):
        read_dataset("ecd", tmp_path)


def test_split_files_name_images_under_the_root_only(tmp_path):
    # A split's paths are relative to --root: an absolute one or one that climbs out is that image's
    # failure (the others are scored), named by the split's line; "a/../b" stays inside and is taken.
    root = tmp_path / "ecd"
    _write_ecd(root, [_line_through(0, 120, 320, 120)] * 3)
    outside = tmp_path / "elsewhere.jpg"
    outside.write_bytes((root / "images" / "001.jpg").read_bytes())
    rows = (root / "gt.csv").read_text().splitlines()
    for rel, cause in ((str(outside), "is not a file under --root"), ("../elsewhere.jpg", "is not a file under --root"),
                       ("images/../../elsewhere.jpg", "is not a file under --root"),
                       ("images/x\0.jpg", "is not a file under --root"), ("images/../images/001.jpg", "")):
        fields = rows[2].split(",")
        (root / "gt.csv").write_text("\n".join([rows[0], rows[1], ",".join([rel, *fields[1:]]), rows[3]]) + "\n")
        items, _ = read_dataset("ecd", root)
        assert [bool(i.problem) for i in items] == [False, bool(cause), False]
        if cause:
            assert items[1].problem.startswith(f"{root / 'gt.csv'}:3: {rel!r} {cause} {root}")
    (root / "gt.csv").write_text("\n".join([rows[0], rows[1], ",".join(["../elsewhere.jpg", *rows[2].split(",")[1:]]),
                                           rows[3]]) + "\n")
    out = tmp_path / "out"
    assert cli.main(["eval", "--dataset", "ecd", "--root", str(root), "--model", "classical", "--out", str(out)]) == 1
    assert [r["filename"] for r in csv.DictReader(open(out / "per_image.csv"))] == ["images/001", "images/003"]   # per_image.csv names them without the extension
    # GSV and HLW rows, and Holicity ids, are held to the root alike.
    (tmp_path / "gsv.csv").write_text("/etc/passwd,a.csv,60,1,0,500,1,2,3,4\nimg.jpg,../../a.csv,60,1,0,500,1,2,3,4\n")
    with pytest.raises(DatasetError, match=r"none of the 2 annotations .*/gsv.csv:1: '/etc/passwd' is not a file under"):
        read_dataset("gsv", root, tmp_path / "gsv.csv")
    (tmp_path / "hlw.csv").write_text("../x.jpg,1,2,3,4\nimages/001.jpg,1,2,3,4\n")
    items, _ = read_dataset("hlw", root, tmp_path / "hlw.csv")
    assert "hlw.csv:1: '../x.jpg' is not a file under" in items[0].problem and not items[1].problem
    (tmp_path / "ids.csv").write_text("../../../etc/x\n")
    with pytest.raises(DatasetError, match=r"ids.csv:1: '../../../etc/x' is not a file under --root"):
        read_dataset("holicity", root, tmp_path / "ids.csv")


# --------------------------------------------------------------------------- York Urban DB

YUD_FOCAL_MM, YUD_PIXEL_MM, YUD_PP = 6.05317, 0.0089688, (307.551305, 251.454710)   # the distributed values


def _write_yud(root: Path, cams: list, names: list[str], with_lists: bool = True) -> None:
    root.mkdir(parents=True)
    savemat(root / "cameraParameters.mat", {"focal": YUD_FOCAL_MM, "pixelSize": YUD_PIXEL_MM,
                                            "pp": np.array([YUD_PP])})
    for cam, name in zip(cams, names):
        (root / name).mkdir()
        cv2.imwrite(str(root / name / f"{name}.jpg"), synth.sample(5, names.index(name), cam.width, cam.height,
                                                                      ranges=_fixed(cam)).image)
        # Columns: horizontal x, vertical, horizontal z; the dataset's camera frame has y up.
        vp = FLIP @ np.stack([cam.R[:, 0], cam.up, cam.R[:, 2]], axis=1)
        savemat(root / name / f"{name}GroundTruthVP_CamParams.mat", {"vp": vp})
    if with_lists:
        cells = np.empty((len(names), 1), dtype=object)
        for i, name in enumerate(names):
            cells[i, 0] = name + "\\"                    # the distributed names end in a backslash
        savemat(root / "Manhattan_Image_DB_Names.mat", {"Manhattan_Image_DB_Names": cells})
        savemat(root / "ECCV_TrainingAndTestImageNumbers.mat",
                {"trainingSetIndex": np.array([[1]]), "testSetIndex": np.arange(2, len(names) + 1)[:, None]})


def _fixed(cam) -> synth.SynthRanges:
    return synth.SynthRanges(pitch=(cam.pitch, cam.pitch), roll=(cam.roll, cam.roll), hfov=(cam.hfov, cam.hfov),
                             yaw=(cam.yaw, cam.yaw))


def _yud_camera(pitch: float, roll: float, yaw: float) -> synth.SynthCamera:
    focal = YUD_FOCAL_MM / YUD_PIXEL_MM                    # 674.9 px
    hfov = math.degrees(2 * math.atan(320 / focal))
    return synth.SynthCamera(640, 480, pitch, roll, hfov, yaw, (0.0, -1.6, 0.0))


def test_lezama_yud_horizon_is_the_polar_of_up_with_the_nominal_focal():
    cam = _yud_camera(8.0, -4.0, 33.0)
    vp = FLIP @ np.stack([cam.R[:, 0], cam.up, cam.R[:, 2]], axis=1)
    pp = (YUD_PP[0] - 1, YUD_PP[1] - 1)
    line = np.array(lezama_yud_horizon(vp, pp, 640))
    # The horizontal directions are orthogonal to up, so their images lie on K_L⁻ᵀ·up (K_L: f = 1.08·640).
    K = np.array([[691.2, 0, pp[0]], [0, 691.2, pp[1]], [0, 0, 1.0]])
    expected = np.linalg.inv(K).T @ cam.up
    expected /= math.hypot(*expected[:2])
    assert np.allclose(line, expected, atol=1e-12) or np.allclose(line, -expected, atol=1e-12)


def test_yud_layout_scores_the_true_camera(tmp_path):
    cams = [_yud_camera(0.0, 0.0, 20.0), _yud_camera(10.0, 5.0, 40.0)]
    names = ["P1020171", "P1020826"]
    _write_yud(tmp_path / "yud", cams, names)
    items, _ = read_dataset("yud", tmp_path / "yud")
    assert [it.name for it in items] == names and [it.subset for it in items] == ["train", "test"]
    assert items[0].gt.focal_px == pytest.approx(YUD_FOCAL_MM / YUD_PIXEL_MM)
    run = evaluate(items, _PerImage(cams))
    assert not run.failures
    for row, cam in zip(run.rows, cams):
        assert row["angle-err"] < 1e-6 and row["fovy-err"] < 1e-9
        true_fov = math.degrees(2 * math.atan(240 / (YUD_FOCAL_MM / YUD_PIXEL_MM)))   # 39.15°
        assert row["gt-fovy"] == pytest.approx(true_fov, abs=1e-9)
        # Horizon error: Lezama's GT (f = 691.2, the dataset's pp) against the true camera's horizon.
        pp = (YUD_PP[0] - 1, YUD_PP[1] - 1)
        K = np.array([[691.2, 0, pp[0]], [0, 691.2, pp[1]], [0, 0, 1.0]])
        gt = np.linalg.inv(K).T @ cam.up
        pred = cam.horizon
        y = lambda line, x: -(line[0] * x + line[2]) / line[1]      # noqa: E731
        expected = max(abs(y(gt, x) - y(pred, x)) for x in (0.0, 640.0)) / 480
        assert row["hl-err"] == pytest.approx(expected, abs=1e-9)
    # Level camera: the two horizons differ only by the principal point's 10.45 px offset (0-based).
    assert run.rows[0]["hl-err"] == pytest.approx((YUD_PP[1] - 1 - 240) / 480, abs=1e-9)


class _PerImage:
    """``TrueCamera`` keyed by the call order (both YUD images are 640×480)."""

    lines_backend = None

    def __init__(self, cams: list) -> None:
        self.cams, self.i = cams, 0

    def calibrate(self, image, segments=None):
        cal = TrueCamera({image.shape[1::-1]: self.cams[self.i]}).calibrate(image)
        self.i += 1
        return cal


def test_yud_without_lists_takes_the_folders_in_order_and_the_cli_writes_the_outputs(tmp_path, capsys):
    cams = [_yud_camera(4.0, 2.0, 25.0), _yud_camera(-6.0, -3.0, 50.0)]
    _write_yud(tmp_path / "yud", cams, ["P2", "P1"], with_lists=False)
    items, _ = read_dataset("yud", tmp_path / "yud")
    assert [it.name for it in items] == ["P1", "P2"] and {it.subset for it in items} == {""}
    out = tmp_path / "out"
    assert cli.main(["eval", "--dataset", "yud", "--root", str(tmp_path / "yud"), "--model", "classical",
                "--out", str(out)]) == 0
    rows = list(csv.DictReader(open(out / "per_image.csv")))
    assert len(rows) == 2 and all(float(r["gt-fovy"]) == pytest.approx(39.1509, abs=1e-4) for r in rows)
    assert all(float(r["angle-err"]) < 2.0 for r in rows), rows           # rendered streets, real pixels
    plot = cv2.imread(str(out / "cumulative_errors.png"))
    assert plot.shape == (480, 1280, 3)                   # horizon panel and the camera-error panel
    # One image's annotation unreadable: that image is the run's failure (exit 1), the other is scored.
    (tmp_path / "yud" / "P2" / "P2GroundTruthVP_CamParams.mat").write_bytes(b"MATLAB 5.0 truncated")
    assert cli.main(["eval", "--dataset", "yud", "--root", str(tmp_path / "yud"), "--model", "classical",
                     "--out", str(tmp_path / "out2")]) == 1
    rows = list(csv.DictReader(open(tmp_path / "out2" / "per_image.csv")))
    assert [r["filename"] for r in rows] == ["P1"]
    assert "P2: " + str(tmp_path / "yud" / "P2" / "P2GroundTruthVP_CamParams.mat") + " is not a readable MATLAB file" \
        in capsys.readouterr().err


def test_yud_with_camera_dataset_gives_each_image_the_calibrated_camera(tmp_path):
    from runtime.evaluation.evaluate import dataset_camera

    _write_yud(tmp_path / "yud", [_yud_camera(4.0, 2.0, 25.0)], ["P1"], with_lists=False)
    items, _ = read_dataset("yud", tmp_path / "yud")
    camera = dataset_camera(items[0], 640, 480)
    assert camera["focal_px"] == pytest.approx(YUD_FOCAL_MM / YUD_PIXEL_MM)
    assert camera["principal_point"] == pytest.approx((YUD_PP[0] - 1, YUD_PP[1] - 1))   # made 0-based
    out = tmp_path / "out"
    assert cli.main(["eval", "--dataset", "yud", "--root", str(tmp_path / "yud"), "--model", "classical",
                     "--camera", "dataset", "--out", str(out), "--no-progress"]) == 0
    row, = csv.DictReader(open(out / "per_image.csv"))
    assert float(row["fovy-err"]) == pytest.approx(0.0, abs=1e-9)


def _element(kind: int, payload: bytes) -> bytes:
    """A MAT v5 data element (little-endian): its tag, its bytes, padding to 8."""
    return struct.pack("<II", kind, len(payload)) + payload + bytes(-len(payload) % 8)


def _matrix(name: str, cls: int, dims: tuple[int, ...], *data: bytes, flags: int = 0) -> bytes:
    """A miMATRIX element: array flags, dimensions, name, then ``data`` (elements already built)."""
    body = _element(6, struct.pack("<II", cls | flags, 0)) + _element(5, struct.pack(f"<{len(dims)}i", *dims)) \
        + _element(1, name.encode()) + b"".join(data)
    return _element(14, body)


def _mat5(*elements: bytes, endian: bytes = b"IM") -> bytes:
    return b"MATLAB 5.0 MAT-file".ljust(124, b" ") + struct.pack("<H", 0x0100) + endian + b"".join(elements)


def test_yud_mat_files_outside_an_annotation_structure_are_refused_before_scipy_reads_them(tmp_path):
    # Each of these makes scipy 1.17's loadmat crash the process (an unknown data type, cells nested 5000
    # deep), allocate gigabytes from a few hundred bytes (a declared 15000×15000 char, 10^8 cells, an empty
    # struct array) or read past the check (a header it reads as big-endian): refused by their structure.
    root = tmp_path / "yud"
    _write_yud(root, [_yud_camera(0.0, 0.0, 10.0)], ["P1"])
    gt = root / "P1" / "P1GroundTruthVP_CamParams.mat"
    nested = _matrix("", 6, (1, 1), _element(9, struct.pack("<d", 1.0)))
    for _ in range(3):
        nested = _matrix("", 1, (1, 1), nested)
    cases = {
        "an unknown data type": (_mat5(_matrix("vp", 6, (3, 3), _element(8, bytes(72)))),
                                 "'vp' stores its data as type 8, which this class does not use"),
        "nested cells": (_mat5(_matrix("vp", 1, (1, 1), nested)), "is a cell within a cell"),
        "a huge char": (_mat5(_matrix("vp", 4, (15000, 15000), _element(16, b""))),
                        r"'vp' declares dimensions \(15000, 15000\) \(at most 65536 elements are read\)"),
        "many cells": (_mat5(_matrix("vp", 1, (1, 10**8))), r"declares dimensions \(1, 100000000\)"),
        "a struct": (_mat5(_matrix("vp", 2, (3, 3))), "'vp' is a struct"),
        "short data": (_mat5(_matrix("vp", 6, (3, 3), _element(9, bytes(64)))), "'vp' holds 64 bytes of data for 9"),
        "trailing bytes": (_mat5(_matrix("vp", 6, (3, 3), _element(9, bytes(72)), _element(9, bytes(8)))),
                           "'vp' does not end where its size says"),
        "an odd header": (_mat5(_matrix("vp", 6, (3, 3), _element(9, bytes(72))), endian=b"XX"),
                          "no MAT v5 header"),
        "a v4-looking text": (b"MA\0LAB" + _mat5(_matrix("vp", 6, (3, 3), _element(9, bytes(72))))[6:],
                              "no MAT v5 header"),                  # scipy would read it as MAT v4
        "an empty array without data": (_mat5(_matrix("vp", 1, (2, 1), _matrix("", 6, (0, 0)),
                                                      _matrix("", 6, (1, 1), _element(9, bytes(8))))),
                                        "an element's tag at byte 232 is cut short"),   # scipy would read the
                                                                        # next element's tag as its data's and crash
        "five dimensions": (_mat5(_matrix("vp", 6, (3, 3, 1, 1, 1), _element(9, bytes(72)))),
                            "'vp' has 5 dimensions"),
    }
    for label, (data, cause) in cases.items():
        gt.write_bytes(data)
        with pytest.raises(DatasetError, match=cause):
            read_dataset("yud", root)
    # The same builder's valid matrix reads (so the refusals are of the structure, not of the builder), beside
    # variables that are not read: a MATLAB object (no dimensions), a struct, a five-dimensional array.
    opaque = _element(14, _element(6, struct.pack("<II", 17, 0)) + _element(1, b"note") + _element(1, b"MCOS"))
    others = (opaque, _matrix("s", 2, (1, 1)), _matrix("cube", 6, (1, 1, 1, 1, 2), _element(9, bytes(16))))
    gt.write_bytes(_mat5(*others, _matrix("vp", 6, (3, 3), _element(9, np.eye(3).tobytes(order="F")))))
    assert read_dataset("yud", root)[0][0].gt.up == pytest.approx((0.0, -1.0, 0.0))
    # Values a structure allows but ground truth cannot have.
    savemat(gt, {"vp": np.ones((3, 3), bool)})
    with pytest.raises(DatasetError, match="columns 1 and 2 of 'vp' are 0.0° apart, not the near-orthogonal"):
        read_dataset("yud", root)
    savemat(gt, {"vp": np.eye(3)})
    lists = root / "ECCV_TrainingAndTestImageNumbers.mat"
    for index, shown in ((np.array([[1.5]]), "1.5"), (np.array([[2**62]], np.int64), "4.61169e+18"),
                         (np.array([[0]]), "0")):
        savemat(lists, {"trainingSetIndex": index, "testSetIndex": np.zeros((0, 1))})
        with pytest.raises(DatasetError, match=f"'trainingSetIndex' holds {re.escape(shown)}, not an image number "
                                               "from 1 to 1"):
            read_dataset("yud", root)
    savemat(lists, {"trainingSetIndex": np.array([[1]]), "testSetIndex": np.array([[1]])})   # the last won
    with pytest.raises(DatasetError, match="image 1 is in both 'trainingSetIndex' and 'testSetIndex'"):
        read_dataset("yud", root)


def test_yud_reader_names_what_is_wrong(tmp_path):
    root = tmp_path / "yud"
    _write_yud(root, [_yud_camera(0.0, 0.0, 10.0)], ["P1"])
    savemat(root / "P1" / "P1GroundTruthVP_CamParams.mat", {"vp": np.eye(2)})
    with pytest.raises(DatasetError, match=r"'vp' has shape \(2, 2\)"):
        read_dataset("yud", root)
    gt = root / "P1" / "P1GroundTruthVP_CamParams.mat"
    # A matrix stored flat (MATLAB's vp(:), by column) is not read in the wrong order; a frame skewed
    # beyond 10° is no Manhattan frame (the distributed ones are within 1°).
    skewed = np.eye(3)
    skewed[:, 2] = [0.0, math.sin(math.radians(20)), math.cos(math.radians(20))]
    for vp, cause in ((np.eye(3).reshape(9, 1), r"'vp' has shape \(9, 1\), expected \(3, 3\)"),
                      (skewed, "columns 2 and 3 of 'vp' are 70.0° apart")):
        savemat(gt, {"vp": vp})
        with pytest.raises(DatasetError, match=cause):
            read_dataset("yud", root)
    # What a file holds is checked before it is used: text, complex numbers, a zero direction.
    for vp, cause in (("abcdefghi", "'vp' holds text, not real numbers"),
                      (np.eye(3) * 1j, "is refused: 'vp' holds complex numbers"),
                      (np.diag([1.0, 0.0, 1.0]), "column 2 of 'vp' is zero, not a direction")):
        savemat(gt, {"vp": vp})
        with pytest.raises(DatasetError, match=re.escape(f"{gt}") + r"(:| is refused:) " + re.escape(cause.split(": ")[-1])):
            read_dataset("yud", root)
    # A file of compressed zeros that would inflate to 72 MB (scipy would allocate them all), and one
    # larger than any annotation file: refused before scipy reads them.
    savemat(gt, {"vp": np.eye(3), "junk": np.zeros((3000, 3000))}, do_compression=True)
    assert gt.stat().st_size < 200_000
    with pytest.raises(DatasetError, match="its compressed data inflate to more than 4194304 bytes"):
        read_dataset("yud", root)
    savemat(gt, {"vp": np.eye(3), "junk": np.zeros((400, 400))})
    with pytest.raises(DatasetError, match="is larger than an annotation file's 1048576 bytes; refused"):
        read_dataset("yud", root)
    savemat(gt, {"vp": np.eye(3), "junk": np.zeros((3, 3))}, do_compression=True)   # small, compressed: read
    assert read_dataset("yud", root)[0][0].gt.up == pytest.approx((0.0, -1.0, 0.0))
    # The names list points at folders under the root, nowhere else; its entries must be strings.
    names = root / "Manhattan_Image_DB_Names.mat"
    for cells, cause in ((np.array(["..\\"], dtype=object), r"entry 1 of 'Manhattan_Image_DB_Names' is '..\\\\'"),
                         (np.array(["P1/../../x"], dtype=object), "entry 1 .* is 'P1/../../x', not the name of a folder"),
                         (np.array([1.0, 2.0]), "'Manhattan_Image_DB_Names' holds float64 values, not strings")):
        savemat(names, {"Manhattan_Image_DB_Names": cells})
        with pytest.raises(DatasetError, match=cause):
            read_dataset("yud", root)
    names.unlink()
    (root / "cameraParameters.mat").write_bytes(b"not a mat file")
    with pytest.raises(DatasetError, match="not a readable MATLAB file"):
        read_dataset("yud", root)
    with pytest.raises(DatasetError, match="YUD folder"):
        read_dataset("yud", tmp_path)


def test_a_pixel_horizon_scores_the_same_however_it_is_written(tmp_path):
    # y = 60 in a 320x240 image, written with a unit normal and scaled down: the official b clamp (1e-6)
    # used to act on the written b, so (0, 1e-7, -6e-6) read as y = 6 and (0, 1e-9, -6e-8) as y = 0.06.
    for scale in (1.0, 1e-7, 1e-9, 1e6):
        assert M.horizon_y_pixels(np.array([0.0, scale, -60.0 * scale]), 320, 240) == pytest.approx([-60, -60])
    with pytest.raises(ValueError, match="is not a line"):
        M.horizon_y_pixels(np.array([0.0, 0.0, 1.0]), 320, 240)
    # The reader stores the unit-normal line (1e307·(1, −1, 0), NaN errors before, is y = x); one whose
    # c overflows when the normal is made unit is refused, named.
    _write_ecd(tmp_path / "a", [(0.0, 1e-9, -6e-8)])
    assert read_dataset("ecd", tmp_path / "a")[0][0].gt.horizon_px == pytest.approx((0.0, 1.0, -60.0))
    run = evaluate(read_dataset("ecd", tmp_path / "a")[0], LevelCentre())
    assert run.rows[0]["hl-err"] == pytest.approx(60 / 240)
    _write_ecd(tmp_path / "b", [(1e307, -1e307, 0.0)])
    assert read_dataset("ecd", tmp_path / "b")[0][0].gt.horizon_px == pytest.approx((0.5 ** 0.5, -0.5 ** 0.5, 0.0))
    _write_ecd(tmp_path / "c", [(5e-324, 0.0, 1.0)])
    with pytest.raises(DatasetError, match=r"gt.csv:2: the horizon \(5e-324, 0.0, 1.0\) is not a line"):
        read_dataset("ecd", tmp_path / "c")


def test_annotation_numbers_beyond_an_images_are_refused_and_no_nan_reaches_the_summary(tmp_path):
    # HLW points at 1e200 px overflowed the cross product into NaN errors; the image is now a named failure.
    root = tmp_path / "hlw"
    (root / "images").mkdir(parents=True)
    for name in ("a", "b"):
        cv2.imwrite(str(root / "images" / f"{name}.jpg"), synth.sample(3, 1, 320, 240).image)
    (root / "hlw_test.csv").write_text("images/a.jpg,1e200,1e200,2e200,2e200\nimages/b.jpg,-160,10,160,10\n")
    items, _ = read_dataset("hlw", root)
    assert "lie beyond 1e+07 px of the centre" in items[0].problem and not items[1].problem
    assert items[1].lines == root / "images" / "b_line.csv"
    run = evaluate(items, LevelCentre())
    assert [r["filename"] for r in run.rows] == ["images/b"] and len(run.failures) == 1
    # A GSV-layout focal of 1e308 px (f_n = inf, then inf·0 = NaN) is refused with its row.
    (tmp_path / "g").mkdir()
    (tmp_path / "g" / "gsv.csv").write_text("x.jpg,x_line.csv,60,0,0,1e308,0,0,0,0\n")
    with pytest.raises(DatasetError, match=r"gsv.csv:1: FoV 60° and focal 1e\+308 px .* at most 1e\+07 px"):
        read_dataset("gsv", tmp_path / "g", tmp_path / "g" / "gsv.csv")
    # Strict JSON: every image failing leaves the AUC over the ones that ran undefined, written as null.
    summary = summarize(evaluate(items[:1], LevelCentre()), auc_rule="trapezoid", dataset="hlw")
    assert math.isnan(summary["auc_ran"]["0.25"])
    paths = write_outputs(evaluate(items[:1], LevelCentre()), summary, tmp_path / "out")
    saved = json.loads(paths["summary"].read_text(), parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    assert saved["auc_ran"]["0.25"] is None and saved["auc"]["0.25"] == 0.0


def test_non_finite_errors_make_the_image_a_miss_not_a_nan(tmp_path):
    # A backstop below the readers' bounds: a result whose errors are not finite (here a NaN FoV on a
    # camera-annotated set) is that image's failure, and the statistics stay numbers.
    root = tmp_path / "yud"
    cams = [_yud_camera(0.0, 0.0, 10.0), _yud_camera(2.0, 1.0, 20.0)]
    _write_yud(root, cams, ["P1", "P2"])

    class Broken(LevelCentre):
        calls = 0

        def calibrate(self, image, segments=None, **kw):
            cal = super().calibrate(image, segments, **kw)
            Broken.calls += 1
            if Broken.calls == 1:
                object.__setattr__(cal, "vfov", math.nan)
            return cal

    run = evaluate(read_dataset("yud", root)[0], Broken())
    assert [r["filename"] for r in run.rows] == ["P2"]
    assert run.failures == [("P1", "P1: fovy-err, pred-fovy are not finite numbers (the annotation or the result "
                                   "is out of range); the image is counted as a miss.")]
    summary = summarize(run, auc_rule="trapezoid", dataset="yud")
    # (one image left: its std is undefined, as pandas' ddof=1 gives it)
    assert all(math.isfinite(stats[k]) for stats in summary["errors"].values() for k in ("mean", "median", "max"))


def test_yud_camera_parameters_beyond_a_cameras_are_refused(tmp_path):
    root = tmp_path / "yud"
    _write_yud(root, [_yud_camera(0.0, 0.0, 10.0)], ["P1"])
    cam = root / "cameraParameters.mat"
    for fields, cause in (({"pixelSize": 1e-310}, r"is inf px, not a camera's \(0.001–1e\+07 px"),
                          ({"focal": 1e-300}, r"px, not a camera's"),
                          ({"pp": np.array([[1e300, 1e300]])}, r"the principal point pp \(1e\+300, 1e\+300\) lies beyond")):
        savemat(cam, {"focal": YUD_FOCAL_MM, "pixelSize": YUD_PIXEL_MM, "pp": np.array([YUD_PP]), **fields})
        with pytest.raises(DatasetError, match=re.escape(str(cam)) + ": .*" + cause):
            read_dataset("yud", root)


def test_eval_cli_refuses_what_cannot_run_before_the_first_image(tmp_path, capsys):
    _write_ecd(tmp_path / "ecd", [_line_through(0, 108, 320, 108)])
    base = ["eval", "--dataset", "ecd", "--root", str(tmp_path / "ecd"), "--model", "classical"]
    # ECD ships no line files: --official-lines used to raise TypeError on the first image, writing nothing.
    assert cli.main([*base, "--official-lines", "--out", str(tmp_path / "o1")]) == 2
    assert "--official-lines: the ecd layout ships no line files" in capsys.readouterr().err
    assert not (tmp_path / "o1").exists()
    assert cli.main([*base, "--limit", "0", "--out", str(tmp_path / "o2")]) == 2
    assert "--limit must be at least 1 (got 0)" in capsys.readouterr().err
    # An --out that is a file is found before any image is calibrated (it used to be after all of them).
    (tmp_path / "o3").write_text("a file")
    assert cli.main([*base, "--out", str(tmp_path / "o3")]) == 2
    err = capsys.readouterr().err
    assert "--out " + str(tmp_path / "o3") + ": cannot make the folder" in err and "Traceback" not in err
    # Every image failing is "nothing could run": exit 2, and the summary is still written (strict JSON).
    (tmp_path / "ecd" / "images" / "001.jpg").write_bytes(b"not a JPEG")
    assert cli.main([*base, "--out", str(tmp_path / "o4")]) == 2
    assert json.loads((tmp_path / "o4" / "summary.json").read_text())["auc_ran"]["0.25"] is None


def test_line_files_take_a_bom_and_empty_ones_are_zero_segments_quietly(tmp_path, recwarn):
    path = tmp_path / "x_line.csv"
    path.write_bytes(b"\xef\xbb\xbf1,2,3,4\n5,6,7,8\n")
    np.testing.assert_array_equal(datasets.read_segments(path), [[1, 2, 3, 4], [5, 6, 7, 8]])
    path.write_text("\n\n")
    assert datasets.read_segments(path).shape == (0, 4) and not recwarn.list
    path.write_text("1,2,3,nan\n")
    with pytest.raises(DatasetError, match="a segment's endpoint is not a finite number"):
        datasets.read_segments(path)
    with pytest.raises(DatasetError, match="this dataset ships no line files"):
        datasets.read_segments(None)


def test_subset_aucs_group_in_one_pass():
    from runtime.evaluation.evaluate import subset_aucs

    rows = [{"hl-err": 0.0, "subset": f"s{i % 500}"} for i in range(1000)] + [{"hl-err": 0.1, "subset": ""}]
    out = subset_aucs(rows, "trapezoid")
    assert len(out) == 500 and out["s7"] == {"images": 2, "auc@0.25": pytest.approx(100.0)}


def test_per_image_csv_never_hands_a_spreadsheet_a_formula(tmp_path):
    """A dataset's file names reach per_image.csv; one that starts like a formula ("=HYPERLINK(…)", "@SUM",
    "-2+3") would run when the CSV is opened in a spreadsheet. Such cells get a leading ', which spreadsheets
    hide; the numbers (negative ones too) and the other names are written as they are."""
    _write_ecd(tmp_path, [_line_through(0, 72, 320, 144)] * 4)
    names = ['=HYPERLINK("x","y").jpg', "@SUM(A1).jpg", "-2+3.jpg", "plain=name.jpg"]
    rows = list(csv.reader((tmp_path / "gt.csv").open()))
    for row, name in zip(rows[1:], names):
        (tmp_path / row[0]).rename(tmp_path / name)
        row[0] = name
    with open(tmp_path / "gt.csv", "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    run = evaluate(read_dataset("ecd", tmp_path)[0], LevelCentre())
    stems = [n[:-4] for n in names]                        # the rows name an image by its stem, as SOFI's do
    assert [r["filename"] for r in run.rows] == stems and not run.failures
    write_outputs(run, summarize(run, dataset="ecd"), tmp_path / "out")
    written = list(csv.DictReader((tmp_path / "out" / "per_image.csv").open()))
    assert [r["filename"] for r in written] == ["'" + n for n in stems[:3]] + stems[3:]
    assert [float(r["hl-err"]) for r in written] == [r["hl-err"] for r in run.rows]     # exact, as before


def test_an_image_listed_twice_is_scored_twice_and_said_so(tmp_path, capsys):
    """The official scripts walk the split's rows, so a repeated row is scored again (it weighs double in
    the AUC); eval does the same, and says on stderr that the split repeats images."""
    _write_ecd(tmp_path, [_line_through(0, 108, 320, 108)] * 2)
    rows = list(csv.reader((tmp_path / "gt.csv").open()))
    with open(tmp_path / "gt.csv", "w", newline="") as fh:
        csv.writer(fh).writerows(rows + [rows[1]])               # images/001.jpg again, as row 4
    assert cli.main(["eval", "--dataset", "ecd", "--root", str(tmp_path), "--model", "classical",
                     "--out", str(tmp_path / "out"), "--no-progress"]) in (0, 1)
    err = capsys.readouterr().err
    assert f"1 image(s) are listed more than once in {tmp_path / 'gt.csv'} (images/001.jpg 2 times)" in err
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    scored = [r["filename"] for r in csv.DictReader((tmp_path / "out" / "per_image.csv").open())]
    assert scored == ["images/001", "images/002", "images/001"] and summary["images"] == 3


def test_eval_results_replace_links_and_fifos_at_their_names(tmp_path):
    """An --out used before may hold a symlink at per_image.csv (written through: a file outside the folder
    overwritten) or a FIFO at summary.json (the run hung at its end): each result now replaces its name."""
    _write_ecd(tmp_path / "ecd", [_line_through(0, 72, 320, 144)])
    run = evaluate(read_dataset("ecd", tmp_path / "ecd")[0], LevelCentre())
    out, precious = tmp_path / "out", tmp_path / "precious.txt"
    out.mkdir()
    precious.write_text("keep me")
    (out / "per_image.csv").symlink_to(precious)
    os.mkfifo(out / "summary.json")
    paths = write_outputs(run, summarize(run, dataset="ecd"), out)
    assert precious.read_text() == "keep me" and not paths["csv"].is_symlink()
    assert [r["filename"] for r in csv.DictReader(paths["csv"].open())] == ["images/001"]
    assert json.loads(paths["summary"].read_text())["images"] == 1
    assert sorted(p.name for p in out.iterdir()) == ["cumulative_errors.png", "per_image.csv", "summary.json"]
