"""``eval`` end to end: a network replaced by its ground truth scores zero on every layout; a real ONNX
graph through the CLI (final vs. aux4 layer, official line files vs. LSD); the outputs written."""
from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import math
import os
import re
import statistics
import zipfile
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from runtime import decode_outputs

from runtime.cli import main as cli
from runtime.cli.evaluate import parse_seeds

from runtime.evaluation import synth
from runtime import constants as C
from runtime.errors import DatasetError, EvaluationError
from runtime.evaluation.datasets import read_dataset
from runtime.evaluation.evaluate import CSV_COLUMNS, evaluate, summarize, write_outputs
from runtime.pipeline.metadata import OUTPUT_SEMANTICS, ModelSpec


# --------------------------------------------------------------------------- the oracle

def perfect_outputs(pitch: float, roll: float, focal: float, w: int, h: int, unit: bool) -> dict:
    """What a perfect network outputs: the official GT encoding (ctrlc-mscc.md §1.9), written out here."""
    p, r = math.radians(pitch), math.radians(roll)
    up = np.array([-math.sin(r) * math.cos(p), -math.cos(r) * math.cos(p), math.sin(p)])
    f_n = focal * 2 / min(w, h)
    z = up if up[2] >= 0 else -up
    zvp = np.array([f_n * z[0] / max(z[2], 1e-7), f_n * z[1] / max(z[2], 1e-7), 1.0])
    hl = np.array([up[0], up[1], f_n * up[2]])
    if unit:
        zvp, hl = zvp / np.linalg.norm(zvp), hl / np.linalg.norm(hl)
    return {"pred_zvp": zvp[None], "pred_fovy": np.array([[2 * math.atan(min(w, h) / (2 * focal))]]),
            "pred_hl": hl[None]}


def _key(image: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest()


class Oracle:
    """A predictor that answers each image's ground-truth camera, decoded by the runtime's postprocessing."""

    def __init__(self, cameras: dict[str, tuple[float, float, float]], arch: str = "sofi") -> None:
        self.cameras, self.arch = cameras, arch
        self.lines_backend = None

    def calibrate(self, image: np.ndarray, segments=None):
        h, w = image.shape[:2]
        out = perfect_outputs(*self.cameras[_key(image)], w, h, unit=self.arch != "sofi")
        return decode_outputs(self.arch, out, w, h, protocol="crop")


def _gsv_cameras(root: Path) -> dict[str, tuple[float, float, float]]:
    """Image hash → (pitch, roll, focal) read straight from the GSV-layout CSV (columns 3, 4, 5)."""
    cams = {}
    for row in csv.reader(open(root / synth.CSV_NAME)):
        cams[_key(cv2.imread(str(root / row[0])))] = (float(row[3]), float(row[4]), float(row[5]))
    return cams


@pytest.fixture(scope="module")
def square_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("square")
    synth.write_dataset(root, 3, seed=4, width=256, height=256)
    return root


def _assert_zero(summary: dict, columns, float32: bool = False) -> None:
    """Zero errors and AUC 100 up to rounding: float64 outputs, or an ONNX graph's float32 ones (~1e-7 relative).

    The up-direction error is acos of a cosine ≈ 1, so a 1e-16 rounding becomes ~1e-6°.
    """
    tol = 1e-5 if float32 else 1e-9
    for col in columns:
        limit = max(tol, 2e-6) if col == "angle-err" else tol
        assert summary["errors"][col]["max"] < limit, (col, summary["errors"][col])
    for t, value in summary["auc"].items():
        assert value == pytest.approx(100.0, abs=1e-3 if float32 else 1e-9), t


@pytest.mark.parametrize("arch", ["sofi", "ctrlc"])
def test_ground_truth_predictor_scores_zero_on_synthetic(square_set, tmp_path, arch):
    items, split = read_dataset("synthetic", square_set)
    run = evaluate(items, Oracle(_gsv_cameras(square_set), arch), official_lines=True)
    summary = summarize(run, dataset="synthetic")
    assert summary["images"] == 3 and summary["failed"] == 0
    _assert_zero(summary, ("angle-err", "pitch-err", "roll-err", "fovy-err", "hl-err"))
    paths = write_outputs(run, summary, tmp_path / "out")
    rows = list(csv.DictReader(open(paths["csv"])))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == 3
    assert rows[0]["filename"] == "images/synth_000000"
    # The compared values: pitch as in the CSV, roll its negative (official decomposition).
    first = next(csv.reader(open(split)))
    assert float(rows[0]["gt-pitch"]) == pytest.approx(float(first[3]), abs=1e-9)
    assert float(rows[0]["gt-roll"]) == pytest.approx(-float(first[4]), abs=1e-9)
    assert float(rows[0]["pred-fovy"]) == pytest.approx(float(rows[0]["gt-fovy"]), abs=1e-9)
    assert json.loads(paths["summary"].read_text())["auc"]["0.25"] == pytest.approx(100.0, abs=1e-9)
    plot = cv2.imread(str(paths["plot"]))
    assert plot.shape == (480, 1280, 3) and plot.min() < 100         # two panels with curves and text


def test_ground_truth_predictor_scores_zero_on_hlw_layout(tmp_path):
    """HLW: landscape images, the horizon given as centred y-up endpoints at x = ±5000."""
    src = tmp_path / "src"
    synth.write_dataset(src, 2, seed=8, width=320, height=240)
    root = tmp_path / "hlw" / "images"
    (root / "sub").mkdir(parents=True)
    rows = []
    for row in csv.reader(open(src / synth.CSV_NAME)):
        name = f"sub/{Path(row[0]).name}"
        (root / name).write_bytes((src / row[0]).read_bytes())
        (root / name.replace(".jpg", "_line.csv")).write_bytes((src / row[1]).read_bytes())
        pitch, roll, focal = (float(v) for v in row[3:6])
        # Horizon of this camera in centred pixels, y down: Y(X) = −tan r·X + f·tan p / cos r; HLW flips y.
        p, r = math.radians(pitch), math.radians(roll)
        y = [-(-math.tan(r) * x + focal * math.tan(p) / math.cos(r)) for x in (-5000.0, 5000.0)]
        rows.append(f"{name},-5000,{y[0]!r},5000,{y[1]!r}")
    (root / "hlw_test.csv").write_text("\n".join(rows) + "\n")
    items, _ = read_dataset("hlw", root)
    assert items[0].lines == root / "sub" / "synth_000000_line.csv"
    run = evaluate(items, Oracle(_gsv_cameras(src)), official_lines=True)
    summary = summarize(run, dataset="hlw")
    assert set(summary["errors"]) == {"hl-err"} and summary["failed"] == 0
    _assert_zero(summary, ("hl-err",))
    paths = write_outputs(run, summary, tmp_path / "out")
    assert cv2.imread(str(paths["plot"])).shape == (480, 640, 3)     # horizon panel only
    # Two coincident points are no line (the official code would score a level horizon through the
    # centre): that image fails, named, and the others are scored.
    (root / "hlw_test.csv").write_text("\n".join([rows[0], f"{rows[1].split(',')[0]},7,3,7,3"]) + "\n")
    items, _ = read_dataset("hlw", root)
    assert not items[0].problem
    assert items[1].problem == f"{root / 'hlw_test.csv'}:2: the horizon's two points coincide (7, 3); no line."


def test_ground_truth_predictor_scores_zero_on_holicity_layout(tmp_path):
    """Holicity: roll 0, the vertical FoV in the geo npz, f_n = 1/tan(fov/2)."""
    src = tmp_path / "src"
    synth.write_dataset(src, 2, seed=9, width=256, height=256, ranges=synth.SynthRanges(roll=(0.0, 0.0)))
    root = tmp_path / "holicity"
    ids = []
    for i, row in enumerate(csv.reader(open(src / synth.CSV_NAME))):
        ident = f"2018-01/loc{i}_LD_000_0{i}"
        for sub in ("image", "geo", "line"):
            (root / sub / "2018-01").mkdir(parents=True, exist_ok=True)
        (root / "image" / f"{ident}_imag.jpg").write_bytes((src / row[0]).read_bytes())
        (root / "line" / f"{ident}_line.csv").write_bytes((src / row[1]).read_bytes())
        vfov = math.degrees(2 * math.atan(128 / float(row[5])))
        np.savez(root / "geo" / f"{ident}_camr.npz", pitch=float(row[3]), fov=vfov, yaw=0.0)
        ids.append(ident)
    (root / "holicity-test-split.csv").write_text("\n".join(ids) + "\n")
    items, _ = read_dataset("holicity", root)
    assert [i.name for i in items] == ids and items[0].gt.roll == 0.0
    # split/filelist.txt, when there, gives the order (CRLF or LF), and keeps only the ids the split lists.
    (root / "split").mkdir()
    (root / "split" / "filelist.txt").write_bytes("\r\n".join([ids[1], "2018-01/other_LD_000_07", ids[0]]).encode())
    assert [i.name for i in read_dataset("holicity", root)[0]] == [ids[1], ids[0]]
    # An id it repeats is scored once; one of the split that it lacks fails, named, and is not dropped.
    (root / "split" / "filelist.txt").write_text("\n".join([ids[1], ids[1]]))
    got = read_dataset("holicity", root)[0]
    assert [i.name for i in got] == [ids[1], ids[0]] and not got[0].problem
    assert got[1].problem == f"{root / 'split' / 'filelist.txt'} does not list {ids[0]!r}, which " \
                             f"{root / 'holicity-test-split.csv'} does"
    (root / "split" / "filelist.txt").unlink()
    run = evaluate(items, Oracle(_gsv_cameras(src)), official_lines=False)
    summary = summarize(run, dataset="holicity")
    _assert_zero(summary, ("angle-err", "pitch-err", "roll-err", "fovy-err", "hl-err"))
    # A camera file that is no npz, holds no scalars, or inflates beyond a camera file: named, not loaded.
    geo = root / "geo" / f"{ids[0]}_camr.npz"
    huge = io.BytesIO()                                 # a .npy header declaring 2^45 float64s (256 TiB)
    np.lib.format.write_array_header_1_0(huge, {"descr": "<f8", "fortran_order": False, "shape": (2**45,)})

    def crafted_npz() -> None:
        with zipfile.ZipFile(geo, "w") as archive:
            archive.writestr("pitch.npy", huge.getvalue() + bytes(8))
            archive.writestr("fov.npy", huge.getvalue() + bytes(8))

    for write, cause in ((lambda: geo.write_bytes(b"PK\x03\x04 not a zip"), "is not a Holicity camera file"),
                         (lambda: np.savez(geo, pitch=np.zeros(3), fov=60.0), r"pitch is float64 of shape \(3,\)"),
                         (lambda: np.savez(geo, pitch="high", fov=60.0), "pitch is <U4 of shape"),
                         (lambda: np.savez(geo, pitch=True, fov=60.0), "pitch is bool of shape"),
                         (lambda: np.savez(geo, pitch=5.0, fov=0.0), "pitch 5° and fov 0° are not a camera's"),
                         (lambda: np.savez(geo, pitch=float("nan"), fov=60.0), "pitch nan° and fov 60°"),
                         (lambda: np.savez(geo, fov=60.0), "is not a Holicity camera file .*pitch"),
                         (lambda: np.savez_compressed(geo, pitch=np.zeros(10**6), fov=60.0),
                          "pitch.npy is 8000128 bytes inflated"),
                         (crafted_npz, r"pitch is float64 of shape \(35184372088832,\), not one number"),
                         (lambda: np.savez(geo, pitch=5.0, fov=60.0, pad=np.zeros(1 << 17)),
                          r"_camr.npz is \d+ bytes; a Holicity camera file holds a few numbers")):
        write()
        bad, good = read_dataset("holicity", root)[0]
        assert re.search(cause, bad.problem) and bad.problem.startswith(str(geo)) and not good.problem
    # That image is the run's failure; the other is still scored. Every camera file bad: the layout is wrong.
    run = evaluate([bad, good], Oracle(_gsv_cameras(src)), official_lines=False)
    assert [f[0] for f in run.failures] == [ids[0]] and [r["filename"] for r in run.rows] == [ids[1]]
    (root / "geo" / f"{ids[1]}_camr.npz").unlink()
    with pytest.raises(DatasetError, match=r"none of the 2 annotations could be read; the first: .*_camr.npz is \d+ bytes"):
        read_dataset("holicity", root)


# --------------------------------------------------------------------------- a real ONNX model through the CLI

PITCH, ROLL, HFOV, SIZE = 3.0, -2.0, 64.0, 256
FOCAL = (SIZE / 2) / math.tan(math.radians(HFOV) / 2)


def toy_aux_model(path: Path, aux: bool = True) -> Path:
    """A CTRL-C-like ONNX graph: constant camera heads, final = pitch + 5°, aux4 (if ``aux``) = the truth."""
    final = perfect_outputs(PITCH + 5.0, ROLL, FOCAL, SIZE, SIZE, unit=True)
    truth = perfect_outputs(PITCH, ROLL, FOCAL, SIZE, SIZE, unit=True)
    def const(name: str, v, dtype=np.float32) -> onnx.NodeProto:
        return helper.make_node("Constant", [], [name], value=numpy_helper.from_array(np.asarray(v, dtype), name))

    def ints(name: str, v) -> onnx.NodeProto:
        return const(name, v, np.int64)

    nodes = [ints("ax_img", [1, 2, 3]), helper.make_node("ReduceMean", ["image", "ax_img"], ["m"], keepdims=0),
             ints("ax1", [1]), helper.make_node("Unsqueeze", ["m", "ax1"], ["m1"]), const("zero", 0.0),
             helper.make_node("Mul", ["m1", "zero"], ["zb"]),                               # [B, 1] zeros
             ints("ax2", [2]), helper.make_node("ReduceSum", ["lines", "ax2"], ["ls"], keepdims=1),
             helper.make_node("Mul", ["ls", "zero"], ["zl"])]                               # [B, L, 1] zeros
    b, outputs = "batch", []
    layers = [("", final)] + ([(f"_aux{i}", truth if i == 4 else final) for i in range(5)] if aux else [])
    for suffix, cam in layers:
        for key, width in (("pred_zvp", 3), ("pred_fovy", 1), ("pred_hl", 3)):
            nodes += [const(f"{key}{suffix}_c", cam[key].reshape(1, width)),
                      helper.make_node("Add", ["zb", f"{key}{suffix}_c"], [key + suffix])]
            outputs.append(helper.make_tensor_value_info(key + suffix, TensorProto.FLOAT, [b, width]))
        for key in ("pred_vline_logits", "pred_hline_logits"):
            nodes.append(helper.make_node("Identity", ["zl"], [key + suffix]))
            outputs.append(helper.make_tensor_value_info(key + suffix, TensorProto.FLOAT, [b, C.NUM_LINES, 1]))
    shapes = {"image": [3, C.INPUT_SIZE, C.INPUT_SIZE], "lines": [C.NUM_LINES, 3], "line_mask": [C.NUM_LINES, 1]}
    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [b] + s) for n, s in shapes.items()]
    model = helper.make_model(helper.make_graph(nodes, "toy_aux", inputs, outputs),
                              opset_imports=[helper.make_opsetid("", C.DEFAULT_OPSET)])
    model.ir_version = 10
    spec = ModelSpec(arch="ctrlc", inputs=tuple(shapes), outputs=tuple(o.name for o in outputs), msda="none",
                     output_semantics=OUTPUT_SEMANTICS["ctrlc"], random_weights=True, aux_layers=5 if aux else 0)
    for key, value in spec.to_props().items():
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))
    return path


@pytest.fixture(scope="module")
def fixed_camera_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("fixed")
    ranges = synth.SynthRanges(pitch=(PITCH, PITCH), roll=(ROLL, ROLL), hfov=(HFOV, HFOV))
    synth.write_dataset(root, 2, seed=2, width=SIZE, height=SIZE, ranges=ranges)
    return root


def test_a_line_file_larger_than_any_official_one_is_that_images_failure(tmp_path):
    from runtime.classical.calibrator import ClassicalCalibrator
    from runtime.evaluation.datasets import MAX_LINE_FILE_BYTES

    root = tmp_path / "set"
    synth.write_dataset(root, 2, seed=2, width=SIZE, height=SIZE)
    items, _ = read_dataset("synthetic", root)
    with open(items[0].lines, "ab") as fh:               # np.loadtxt would take ~8x its size in memory
        fh.truncate(MAX_LINE_FILE_BYTES + 1)
    run = evaluate(items, ClassicalCalibrator(), official_lines=True)
    assert [r["filename"] for r in run.rows] == [str(Path(items[1].name).with_suffix(""))]
    assert run.failures == [(items[0].name, f"{items[0].lines} is {MAX_LINE_FILE_BYTES + 1} bytes, more than a line "
                             f"file's {MAX_LINE_FILE_BYTES} (the official ones hold a few hundred segments); drop "
                             "--official-lines to use LSD.")]


def test_cli_aux4_layer_with_official_lines_scores_zero(fixed_camera_set, tmp_path, capsys):
    model = toy_aux_model(tmp_path / "toy.onnx")
    out = tmp_path / "aux4"
    code = cli.main(["eval", "--dataset", "synthetic", "--root", str(fixed_camera_set), "--model", str(model),
                     "--layer", "aux4", "--official-lines", "--out", str(out), "--no-progress"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["layer"] == "aux4" and summary["lines"] == "official line files" and summary["images"] == 2
    assert summary["protocol"] == "crop"
    _assert_zero(summary, ("angle-err", "pitch-err", "roll-err", "fovy-err", "hl-err"), float32=True)
    text = capsys.readouterr().out
    assert "horizon AUC (step) @0.10: 100.00  @0.15: 100.00  @0.25: 100.00" in text and "images/s" in text



def test_aux4_results_name_the_engine_that_ran(fixed_camera_set, tmp_path):
    from runtime.evaluation.evaluate import load_predictor

    model = toy_aux_model(tmp_path / "toy.onnx")
    image = next((fixed_camera_set / "images").iterdir())
    for engine in ("onnxruntime", "auto"):
        predictor = load_predictor(str(model), "aux4", lines="native", engine=engine, threads=1)
        final = predictor.calibrator.calibrate(str(image))
        aux = predictor.calibrate(str(image))
        assert aux.engine == final.engine == predictor.calibrator.engine
        assert aux.to_dict()["model"]["engine"] == predictor.calibrator.engine
        assert aux.pitch != pytest.approx(final.pitch, abs=1.0)     # another layer was decoded (5° apart)

def test_cli_final_layer_with_lsd_gives_the_known_errors(fixed_camera_set, tmp_path):
    model = toy_aux_model(tmp_path / "toy.onnx")
    out = tmp_path / "final"
    code = cli.main(["eval", "--dataset", "synthetic", "--root", str(fixed_camera_set), "--model", str(model),
                     "--out", str(out), "--no-progress", "--limit", "1"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["images"] == 1 and summary["lines"].startswith("LSD (")
    e = summary["errors"]
    assert e["angle-err"]["mean"] == pytest.approx(5.0, abs=1e-4)     # the final head is 5° off in pitch
    assert e["pitch-err"]["mean"] == pytest.approx(5.0, abs=1e-4)
    assert e["roll-err"]["mean"] == pytest.approx(0.0, abs=1e-4)
    assert e["fovy-err"]["mean"] == pytest.approx(0.0, abs=1e-4)
    # Both horizons have slope −tan r; their offset is f·(tan 8° − tan 3°)/cos r px at either border.
    p0, p1, r = math.radians(PITCH), math.radians(PITCH + 5), math.radians(ROLL)
    hl = FOCAL * (math.tan(p1) - math.tan(p0)) / math.cos(r) / SIZE
    assert e["hl-err"]["max"] == pytest.approx(hl, rel=1e-5)
    for t, v in summary["auc"].items():                  # one error e < T: AA = (T − e)/T·100
        assert v == pytest.approx((float(t) - hl) / float(t) * 100 if hl < float(t) else 0.0, rel=1e-4)
    rows = list(csv.DictReader(open(out / "per_image.csv")))
    assert int(rows[0]["num-segs"]) > 10


def test_cli_aux4_needs_an_aux_export(fixed_camera_set, tmp_path, capsys):
    model = toy_aux_model(tmp_path / "noaux.onnx", aux=False)
    code = cli.main(["eval", "--dataset", "synthetic", "--root", str(fixed_camera_set), "--model", str(model),
                     "--layer", "aux4", "--out", str(tmp_path / "o")])
    assert code == 2
    assert "--aux" in capsys.readouterr().err


def test_cli_reports_missing_dataset_files(tmp_path, capsys):
    assert cli.main(["eval", "--dataset", "gsv", "--root", str(tmp_path), "--model", "classical"]) == 2
    assert "--split" in capsys.readouterr().err
    assert cli.main(["eval", "--dataset", "synthetic", "--root", str(tmp_path), "--model", "classical"]) == 2
    assert "sofi-edge synth" in capsys.readouterr().err
    # A GSV row whose numbers are no camera's: named by file, line and column, exit 2.
    for row, cause in (("a.jpg,a.csv,60,nan,0,500,1,2,3,4", "gsv.csv:1: column 3 is 'nan', not a finite number"),
                       ("a.jpg,a.csv,60,1,0,0,1,2,3,4", "gsv.csv:1: FoV 60° and focal 0 px must be positive"),
                       ("a.jpg,a.csv,inf,1,0,500,1,2,3,4", "gsv.csv:1: column 2 is 'inf', not a finite number")):
        (tmp_path / "gsv.csv").write_text(row + "\n")
        assert cli.main(["eval", "--dataset", "gsv", "--root", str(tmp_path), "--split", str(tmp_path / "gsv.csv"),
                         "--model", "classical"]) == 2
        assert cause in capsys.readouterr().err


def test_cli_classical_model(fixed_camera_set, tmp_path):
    out = tmp_path / "classical"
    code = cli.main(["eval", "--dataset", "synthetic", "--root", str(fixed_camera_set), "--model", "classical",
                     "--official-lines", "--out", str(out), "--no-progress"])
    summary = json.loads((out / "summary.json").read_text())
    assert code == (1 if summary["failed"] else 0)
    assert summary["images"] + summary["failed"] == 2 and summary["protocol"] == "none"
    assert (summary["seed"], summary["ensemble"]) == (0, 1)
    # An --out folder whose name is not UTF-8: the plot was written by cv2.imwrite, which segfaulted on it.
    odd = tmp_path / os.fsdecode(b"out\xff")
    cli.main(["eval", "--dataset", "synthetic", "--root", str(fixed_camera_set), "--model", "classical",
              "--official-lines", "--out", str(odd), "--no-progress"])
    assert (odd / "cumulative_errors.png").stat().st_size > 1000


def test_cli_classical_seed_and_ensemble(fixed_camera_set, tmp_path, capsys):
    """--seed reseeds the classical RANSAC and --ensemble takes the medoid of that many seeds: the per-image
    rows are those of ClassicalCalibrator(params=VPParams(seed=1), ensemble=2) on the same lines."""
    from runtime.classical.calibrator import ClassicalCalibrator
    from runtime.classical.vanishing import VPParams

    out = tmp_path / "e2"
    code = cli.main(["eval", "--dataset", "synthetic", "--root", str(fixed_camera_set), "--model", "classical",
                     "--official-lines", "--seed", "1", "--ensemble", "2", "--out", str(out), "--no-progress"])
    summary = json.loads((out / "summary.json").read_text())
    assert code == (1 if summary["failed"] else 0) and (summary["seed"], summary["ensemble"]) == (1, 2)
    items, _ = read_dataset("synthetic", fixed_camera_set)
    direct = evaluate(items, ClassicalCalibrator(params=VPParams(seed=1), ensemble=2), official_lines=True)
    rows = list(csv.DictReader((out / "per_image.csv").open()))
    assert [float(r["hl-err"]) for r in rows] == pytest.approx([r["hl-err"] for r in direct.rows], rel=1e-9)
    for argv in (["eval", "--dataset", "synthetic", "--root", str(fixed_camera_set), "--model", "m.onnx"],
                 ["calibrate", str(tmp_path), "--model", "m.onnx"]):
        assert cli.main(argv + ["--ensemble", "2"]) == 2
        assert "--ensemble is for the classical calibrator" in capsys.readouterr().err
    assert cli.main(["calibrate", str(tmp_path), "--ensemble", "0"]) == 2
    assert "--ensemble must be from 1 to 32, got 0" in capsys.readouterr().err


def test_cli_classical_with_the_known_camera(fixed_camera_set, tmp_path):
    """--focal-px and --principal-point reach the classical calibrator: with the renders' focal the FoV error
    is 0 on every image, and both are recorded in the summary."""
    focal = (SIZE / 2) / math.tan(math.radians(HFOV) / 2)
    out = tmp_path / "known"
    code = cli.main(["eval", "--dataset", "synthetic", "--root", str(fixed_camera_set), "--model", "classical",
                     "--official-lines", "--focal-px", f"{focal!r}", "--principal-point", f"{SIZE / 2},{SIZE / 2}",
                     "--out", str(out), "--no-progress"])
    summary = json.loads((out / "summary.json").read_text())
    assert code == (1 if summary["failed"] else 0) and summary["images"] >= 1
    assert summary["focal_px"] == focal and summary["principal_point"] == [SIZE / 2, SIZE / 2]
    rows = list(csv.DictReader((out / "per_image.csv").open()))
    assert [float(r["fovy-err"]) for r in rows] == pytest.approx([0.0] * len(rows), abs=1e-9)
    # A principal point 20 px off the renders' true one reaches the calibrator too: every horizon moves.
    moved = tmp_path / "moved"
    cli.main(["eval", "--dataset", "synthetic", "--root", str(fixed_camera_set), "--model", "classical",
              "--official-lines", "--focal-px", f"{focal!r}", "--principal-point", f"{SIZE / 2 + 20},{SIZE / 2}",
              "--out", str(moved), "--no-progress"])
    other = {r["filename"]: float(r["hl-err"]) for r in csv.DictReader((moved / "per_image.csv").open())}
    assert other and all(abs(other[r["filename"]] - float(r["hl-err"])) > 1e-4 for r in rows if r["filename"] in other)


def test_cli_classical_with_each_images_own_camera(fixed_camera_set, tmp_path, capsys):
    """--camera dataset gives each image the focal of its annotation: the FoV error is 0 on every image, the
    rows are those of the API's with_camera, and the flag is refused where it cannot apply."""
    from runtime.classical.calibrator import ClassicalCalibrator
    from runtime.evaluation.evaluate import dataset_camera

    out = tmp_path / "own"
    code = cli.main(["eval", "--dataset", "synthetic", "--root", str(fixed_camera_set), "--model", "classical",
                     "--official-lines", "--camera", "dataset", "--out", str(out), "--no-progress"])
    summary = json.loads((out / "summary.json").read_text())
    assert code == (1 if summary["failed"] else 0) and summary["camera"] == "dataset" and summary["images"] >= 1
    rows = list(csv.DictReader((out / "per_image.csv").open()))
    assert [float(r["fovy-err"]) for r in rows] == pytest.approx([0.0] * len(rows), abs=1e-9)
    items, _ = read_dataset("synthetic", fixed_camera_set)
    camera = dataset_camera(items[0], SIZE, SIZE)
    assert camera == {"focal_px": items[0].gt.focal_px, "principal_point": None}
    direct = evaluate(items, ClassicalCalibrator(), official_lines=True, camera="dataset")
    assert [float(r["hl-err"]) for r in rows] == pytest.approx([r["hl-err"] for r in direct.rows], rel=1e-9)
    rough = tmp_path / "own-rough"                     # the annotated focal as a prior of σ 5 %
    assert cli.main(["eval", "--dataset", "synthetic", "--root", str(fixed_camera_set), "--model", "classical",
                     "--official-lines", "--camera", "dataset", "--focal-sigma", "0.05", "--out", str(rough),
                     "--no-progress"]) == code
    rough_summary = json.loads((rough / "summary.json").read_text())
    assert rough_summary["focal_sigma"] == 0.05
    rough_fov = [float(r["fovy-err"]) for r in csv.DictReader((rough / "per_image.csv").open())]
    blind_fov = [r["fovy-err"] for r in evaluate(items, ClassicalCalibrator(), official_lines=True).rows]
    assert len(rough_fov) == len(blind_fov) == len(rows) == 2
    # Image 1: the segments do not fix the focal (blind: the default FoV, 6.1° off); the prior brings it to 0.15°.
    assert 0.0 < rough_fov[0] < 0.1 * blind_fov[0], (rough_fov, blind_fov)
    # Image 2: they fix it (σ 0.5 %, 0.06° off); beside a prior the frame counts at σ ≥ 10 % (round 8): 0.75°.
    assert 0.0 < rough_fov[1] < 1.0 and blind_fov[1] < 0.2, (rough_fov, blind_fov)
    seeds = tmp_path / "own-seeds"                     # --seeds records the camera beside the spread
    assert cli.main(["eval", "--dataset", "synthetic", "--root", str(fixed_camera_set), "--model", "classical",
                     "--official-lines", "--camera", "dataset", "--focal-sigma", "0.05", "--seeds", "0,1", "--out",
                     str(seeds), "--no-progress"]) == code
    report = json.loads((seeds / "seeds.json").read_text())
    assert (report["camera"], report["focal_px"], report["principal_point"], report["focal_sigma"]) == \
        ("dataset", None, None, 0.05)
    assert report["per_seed"]["0"]["auc"] == rough_summary["auc"]
    for argv, message in [(["--model", "m.onnx"], "--camera dataset is for the classical calibrator"),
                          (["--model", "classical", "--focal-px", "500"], "leave out --focal-px"),
                          (["--model", "classical", "--dataset", "ecd"], "ecd gives only the horizon"),
                          (["--model", "m.onnx", "--focal-sigma", "0.1"], "are for the classical calibrator"),
                          (["--model", "classical", "--engine", "openvino"],
                           "the classical calibrator runs no inference engine")]:
        base = ["eval", "--dataset", "synthetic", "--root", str(fixed_camera_set), "--camera", "dataset"]
        assert cli.main(base + argv) == 2
        assert message in capsys.readouterr().err
    with pytest.raises(EvaluationError, match="unknown camera"):
        evaluate(items, ClassicalCalibrator(), camera="exif")
    alone = ["eval", "--dataset", "synthetic", "--root", str(fixed_camera_set), "--model", "classical",
             "--focal-sigma", "0.1"]
    assert cli.main(alone) == 2 and "give --focal-px too" in capsys.readouterr().err


def test_dataset_camera_of_each_annotation_kind(tmp_path):
    from runtime.evaluation.datasets import GroundTruth, Item
    from runtime.evaluation.evaluate import dataset_camera

    holicity = Item("a", tmp_path / "a.jpg", None, GroundTruth(pitch=1.0, roll=0.0, fov=60.0))
    assert dataset_camera(holicity, 640, 480) == {"focal_px": pytest.approx(240 / math.tan(math.radians(30))),
                                                  "principal_point": None}
    hlw = Item("b", tmp_path / "b.jpg", None, GroundTruth(horizon_hlw=(-1.0, 0.0, 1.0, 0.0)))
    with pytest.raises(EvaluationError, match="no camera"):
        dataset_camera(hlw, 640, 480)


def test_cli_seeds_reports_the_spread_of_the_separate_runs(fixed_camera_set, tmp_path, capsys):
    """--seeds A-B runs one evaluation per seed into OUT/seed-S — each the same as --seed S alone — and
    writes the mean ± sd of the AUCs over them to OUT/seeds.json."""
    base = ["eval", "--dataset", "synthetic", "--root", str(fixed_camera_set), "--model", "classical",
            "--official-lines", "--no-progress"]
    out = tmp_path / "seeds"
    out.mkdir()
    (tmp_path / "outside.txt").write_text("keep me")
    (out / "seeds.json").symlink_to(tmp_path / "outside.txt")     # replaced, not written through
    code = cli.main(base + ["--seeds", "1-3", "--out", str(out)])
    assert (tmp_path / "outside.txt").read_text() == "keep me" and not (out / "seeds.json").is_symlink()
    text = capsys.readouterr().out
    report = json.loads((out / "seeds.json").read_text())
    assert report["seeds"] == [1, 2, 3] and report["ensemble"] == 1
    assert (report["focal_px"], report["principal_point"], report["camera"]) == (None, None, None)
    aucs = []
    for seed in (1, 2, 3):
        single = tmp_path / f"single-{seed}"
        assert cli.main(base + ["--seed", str(seed), "--out", str(single)]) == code
        alone = json.loads((single / "summary.json").read_text())
        in_seeds = json.loads((out / f"seed-{seed}" / "summary.json").read_text())
        assert in_seeds["seed"] == seed and in_seeds["auc"] == alone["auc"]
        assert report["per_seed"][str(seed)]["auc"] == alone["auc"]
        aucs.append(alone["auc"]["0.25"])
    spread = report["spread"]["auc@0.25"]
    assert spread["mean"] == pytest.approx(sum(aucs) / 3, rel=1e-12)
    assert spread["std"] == pytest.approx(statistics.stdev(aucs), rel=1e-12, abs=1e-12)
    assert (spread["min"], spread["max"]) == (min(aucs), max(aucs))
    assert f"auc@0.25 over 3 seeds: {spread['mean']:.2f} ± {spread['std']:.2f}" in text


def test_cli_seeds_rejects_bad_specs_and_stops_when_nothing_can_run(tmp_path, capsys):
    assert parse_seeds("0-3") == [0, 1, 2, 3] and parse_seeds("5,2,9") == [5, 2, 9] and parse_seeds("7") == [7]
    for spec in ("3-1", "a-b", "1,1", "-1", "", "0-100"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_seeds(spec)
    base = ["eval", "--dataset", "synthetic", "--root", str(tmp_path), "--model", "classical"]
    assert cli.main(base + ["--seeds", "0-2", "--seed", "4"]) == 2
    assert "not both" in capsys.readouterr().err
    assert cli.main(base + ["--seeds", "0-2"]) == 2                  # no dataset: said once, not once per seed
    assert capsys.readouterr().err.count("sofi-edge synth") == 1


def test_cli_synth(tmp_path, capsys):
    out = tmp_path / "s"
    assert cli.main(["synth", "--out", str(out), "--n", "2", "--seed", "3", "--size", "200x150", "--no-progress"]) == 0
    assert "images/s" in capsys.readouterr().out
    items, _ = read_dataset("synthetic", out)
    assert len(items) == 2 and cv2.imread(str(items[1].image)).shape == (150, 200, 3)
    with pytest.raises(SystemExit):
        cli.main(["synth", "--out", str(out), "--n", "2", "--size", "200"])


def test_classical_options_leave_the_defaults_out():
    """A default classical run records only --lines, as earlier versions did (collection runs resume), and the
    options build the calibrator they describe."""
    import argparse

    from runtime.classical.calibrator import ClassicalCalibrator
    from runtime.classical.vanishing import VPParams
    from runtime.cli.common import classical_options

    assert classical_options(argparse.Namespace(lines="auto", seed=0, ensemble=1)) == {"lines": "auto"}
    opts = classical_options(argparse.Namespace(lines="native", seed=4, ensemble=3))
    assert opts == {"lines": "native", "params": VPParams(seed=4), "ensemble": 3}
    cal = ClassicalCalibrator(**opts)
    assert (cal.params.seed, cal.ensemble, cal.lines_backend) == (4, 3, "native")
