"""Crafted and malformed inputs through the runtime and the CLI (issue 13).

Each case is a real file (model, image, video) written here, run through the real
onnxruntime/OpenCV path: it must give a clear error naming the cause, per input where
the input is at fault, exit 2 where the model is, and never a crash or a lost batch.
"""
from __future__ import annotations

import json
import os
import re
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

from runtime import Calibrator, ClassicalCalibrator
from runtime import constants as C
from runtime.archs import ARCHS
from runtime.errors import (InvalidOptionError, ImageReadError, InputTooLargeError, InvalidSegmentsError, ModelLoadError,
                            ModelMetadataError, ModelRunError)
from runtime.pipeline.image import decode_image, load_bgr, max_file_bytes
from runtime.pipeline.image_header import declared_size
from runtime.pipeline.limits import check_max_pixels, check_threads, max_threads
from runtime.pipeline.metadata import ModelSpec
from runtime.pipeline.metadata_schema import SCHEMA
from runtime.pipeline.model_props import read_metadata_props
from runtime.pipeline.session import open_model, read_spec
from runtime.pipeline.sources import expand_inputs, printable

from tests.support import REPO
from tests.support.heap import HEAP_MEASURED, heap_growth
from tests.support.photos import photo, write_clip
from tests.support.runtime_models import model_with_head_sliced, toy_model


def cli(args: list, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "runtime.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, timeout=180, env={**os.environ, "PYTHONPATH": str(REPO), **env})


def stderr_lines(res: subprocess.CompletedProcess) -> list[str]:
    """stderr's lines, less the note naming the engine the CLI picked."""
    return [line for line in res.stderr.splitlines()
            if line.strip() and not line.startswith("sofi-edge calibrate: engine ")]


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("hostile")
    cv2.imwrite(str(root / "rocket.jpg"), photo("rocket"))
    return {"root": root, "rocket": root / "rocket.jpg", "model": toy_model(root / "toy.onnx", "ctrlc")}


# --------------------------------------------------------------------------- crafted MSDeformAttn tables

def crafted_msda_model(path: Path, shapes: list[tuple[int, int]], starts: list[int], S: int, batch: int = 1) -> Path:
    """A toy CTRL-C model plus one MSDeformAttn node whose level table is baked in as initializers; ``batch``
    the value's batch axis (-1: it follows the image's, as in a real export)."""
    model = onnx.load(str(toy_model(path, "ctrlc")))
    g = model.graph
    g.initializer.extend([
        numpy_helper.from_array(np.asarray(shapes, np.int64).reshape(-1, 2), "spatial_shapes"),
        numpy_helper.from_array(np.asarray(starts, np.int64), "level_start_index"),
        numpy_helper.from_array(np.array([batch, S, 1, 1], np.int64), "value_shape"),
        numpy_helper.from_array(np.full((1, 8, 1, len(shapes), 1, 2), 0.5, np.float32), "sampling_locations"),
        numpy_helper.from_array(np.ones((1, 8, 1, len(shapes), 1), np.float32), "attention_weights"),
        numpy_helper.from_array(np.array([0], np.int64), "zero_i"),
        numpy_helper.from_array(np.array([S], np.int64), "s_i")])
    # value depends on the image input, so no constant folding can run the node at load.
    g.node.extend([
        helper.make_node("Flatten", ["image"], ["image_flat"], axis=1),
        helper.make_node("Slice", ["image_flat", "zero_i", "s_i", "s_i"], ["value_flat"], name="slice_value"),
        helper.make_node("Reshape", ["value_flat", "value_shape"], ["value"]),
        helper.make_node(C.MSDA_OP, ["value", "spatial_shapes", "level_start_index", "sampling_locations",
                                     "attention_weights"], ["msda_out"], domain=C.MSDA_DOMAIN)])
    g.node[-3].input[3] = "one_axis"
    g.initializer.append(numpy_helper.from_array(np.array([1], np.int64), "one_axis"))
    g.output.append(helper.make_tensor_value_info("msda_out", onnx.TensorProto.FLOAT, None))
    model.opset_import.append(helper.make_opsetid(C.MSDA_DOMAIN, 1))
    props = {p.key: p.value for p in model.metadata_props}
    props["sofi_edge.outputs"] = json.dumps(json.loads(props["sofi_edge.outputs"]) + ["msda_out"])
    props["sofi_edge.msda"] = "custom"
    del model.metadata_props[:]
    for key, value in props.items():
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))
    return path


CRAFTED = {"hw_wraps_to_0": ([(2**32, 2**32)], [0], 16), "start_wraps_negative": ([(1, 64)], [2**63 - 64], 64)}


@pytest.mark.parametrize("name", sorted(CRAFTED))
def test_crafted_level_table_is_a_model_error_in_api_and_cli(name, files, msda_library, tmp_path):
    path = crafted_msda_model(tmp_path / f"{name}.onnx", *CRAFTED[name])
    good = crafted_msda_model(tmp_path / "good.onnx", [(4, 4)], [0], 16)
    assert Calibrator(good, threads=1).calibrate(files["rocket"]).raw["msda_out"].shape == (8, 1)
    calibrator = Calibrator(path, threads=1)
    with pytest.raises(ModelRunError, match=r"MSDeformAttn: level 0 .* does not fit in value's S"):
        calibrator.calibrate_batch([files["rocket"]], errors="return")
    res = cli(["calibrate", files["rocket"], files["rocket"], "--model", path])
    assert res.returncode == 2, res.stderr
    (line,) = stderr_lines(res)
    assert line.startswith("sofi-edge calibrate: error: ") and "does not fit in value's S" in line


# --------------------------------------------------------------------------- metadata

def model_with_props(path: Path, graph_arch: str = "ctrlc", /, **changes: str | None) -> Path:
    """A toy ``graph_arch`` model whose ``sofi_edge.<key>`` props are replaced (None removes the key)."""
    model = onnx.load(str(toy_model(path, graph_arch)))
    props = {p.key: p.value for p in model.metadata_props}
    for key, value in changes.items():
        if value is None:
            props.pop("sofi_edge." + key, None)
        else:
            props["sofi_edge." + key] = value
    del model.metadata_props[:]
    for key, value in props.items():
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))
    return path


MALFORMED = [  # key, raw value, what the message says
    ("inputs", "123", "must be a list of 1 to 4 names"),
    ("inputs", '["image", "lines"', "is not valid JSON"),
    ("inputs", '["image", "lines", "line_mask", "bogus"]', "may only name"),
    ("inputs", '["image", "image"]', "distinct"),
    ("outputs", '"pred_zvp"', "must be a list"),
    ("outputs", "[]", "must be a list of 1 to 1024 names"),
    ("min_line_length", '"ten"', "must be a finite number"),
    ("min_line_length", "NaN", "is not valid JSON"),
    ("min_line_length", "-1", "must be in [0, 1e+06]"),
    ("num_lines", "-5", "must be in [1, 65536]"),
    ("num_lines", "5.5", "must be an integer"),
    ("num_lines", "true", "must be an integer"),
    ("input_size", "200000", "must be in [32, 4096]"),
    ("mean", "[0.5]", "must be a list of 3 numbers"),
    ("mean", '[0.5, 0.5, "x"]', "must be a finite number"),
    ("std", "[0.2, 0, 0.2]", "must be in [0.001, 10]"),
    ("std", "[1e-300, 1, 1]", "must be in [0.001, 10]"),      # 0 in float32: NaN cameras for every image
    ("std", "[1e400, 1, 1]", "must be a finite number"),
    ("samples_per_segment", "0", "must be in [1, 1024]"),
    ("msda", "cuda", "must be one of"),
    ("arch", "resnet", "must be one of"),
    ("opset", "{}", "must be an integer"),
    ("random_weights", '"yes"', "must be true or false"),
    ("aux_layers", "1000", "must be in [0, 64]"),
    ("checkpoint_sha256", "abc", "64 lowercase hex"),
    ("output_semantics", '{"zvp": "degrees"}', "['zvp'] must be one of"),
    ("output_semantics", '{"colour": "red"}', "unknown key 'colour'"),
    ("output_semantics", "[1, 2]", "must be an object"),
    ("schema_version", '"one"', "must be an integer"),
    ("exporter_version", "x" * 200, "at most 128 characters"),
    ("outputs", "[" * 100000, "at most 65536 characters"),
    ("outputs", "[" * 5000 + "]" * 5000, "is not valid JSON"),
]


@pytest.mark.parametrize("key, raw, why", MALFORMED, ids=[f"{k}-{i}" for i, (k, _, _) in enumerate(MALFORMED)])
def test_each_malformed_metadata_key_is_named_at_load(key, raw, why, tmp_path):
    path = model_with_props(tmp_path / "m.onnx", **{key: raw})
    with pytest.raises(ModelMetadataError) as info:
        open_model(path)
    message = str(info.value)
    assert f"metadata key 'sofi_edge.{key}' " in message and why in message and "\n" not in message


@pytest.mark.parametrize("key, raw", [("num_lines", "-5"), ("inputs", "123"), ("mean", "[0.5]"),
                                      ("input_size", "200000"), ("min_line_length", '"ten"'), ("outputs", "{")])
def test_malformed_metadata_exits_2_with_one_line(key, raw, files, tmp_path):
    res = cli(["calibrate", files["rocket"], "--model", model_with_props(tmp_path / "m.onnx", **{key: raw})])
    assert res.returncode == 2
    (line,) = stderr_lines(res)
    assert line.startswith("sofi-edge calibrate: error: ") and f"'sofi_edge.{key}'" in line


def test_future_schema_version_and_missing_keys(tmp_path):
    with pytest.raises(ModelMetadataError, match=r"newer sofi-edge \(metadata schema 2 > 1\); upgrade"):
        open_model(model_with_props(tmp_path / "a.onnx", schema_version="2", num_lines="-5"))
    with pytest.raises(ModelMetadataError, match=r"incomplete sofi-edge metadata \(missing sofi_edge.outputs\)"):
        open_model(model_with_props(tmp_path / "b.onnx", outputs=None))
    # Keys this version does not know are ignored; a good file is unchanged by the schema.
    spec = open_model(model_with_props(tmp_path / "c.onnx", future_key="[1]")).spec
    assert spec == open_model(toy_model(tmp_path / "d.onnx", "ctrlc")).spec


def test_schema_declares_every_spec_field_and_accepts_what_export_writes():
    assert set(SCHEMA) == set(ModelSpec.__dataclass_fields__)
    for arch in ARCHS:
        spec = ModelSpec(arch=arch, inputs=("image", "lines", "line_mask"), outputs=("pred_zvp",), aux_layers=5,
                         checkpoint_sha256="ab" * 32, exporter_version="1.0", random_weights=True)
        assert ModelSpec.from_props(spec.to_props()) == spec


def test_graph_outputs_are_checked_against_the_metadata(files, tmp_path):
    # A SOFI graph carrying CTRL-C metadata: refused at load, not on the first image.
    sofi = onnx.load(str(toy_model(tmp_path / "sofi.onnx", "sofi")))
    ctrlc = onnx.load(str(files["model"]))
    del sofi.metadata_props[:]
    sofi.metadata_props.extend(ctrlc.metadata_props)
    onnx.save(sofi, str(tmp_path / "mixed_all.onnx"))
    with pytest.raises(ModelLoadError, match=r"the graph has inputs \['segs'\] its metadata does not declare"):
        open_model(tmp_path / "mixed_all.onnx")
    for prop in sofi.metadata_props:             # even with SOFI's inputs declared, the outputs differ
        if prop.key == "sofi_edge.inputs":
            prop.value = '["image", "lines", "line_mask", "segs"]'
    onnx.save(sofi, str(tmp_path / "mixed.onnx"))
    with pytest.raises(ModelLoadError, match=r"ctrlc metadata needs outputs \['pred_vline_logits', "
                                             r"'pred_hline_logits'\] that the graph lacks"):
        open_model(tmp_path / "mixed.onnx")
    res = cli(["calibrate", files["rocket"], "--model", tmp_path / "mixed.onnx"])
    assert res.returncode == 2 and len(stderr_lines(res)) == 1 and "pred_vline_logits" in res.stderr
    # Declared aux layers must exist too.
    with pytest.raises(ModelLoadError, match=r"pred_zvp_aux0"):
        open_model(model_with_props(tmp_path / "aux.onnx", aux_layers="2"))
    # A graph input the metadata does not declare (the runtime would not feed it).
    with pytest.raises(ModelLoadError, match=r"the graph has inputs \['segs'\] its metadata does not declare"):
        open_model(model_with_props(tmp_path / "in.onnx", "sofi", inputs='["image", "lines", "line_mask"]'))


# --------------------------------------------------------------------------- images

def png_declaring(path: Path, width: int, height: int) -> Path:
    """A valid PNG header (8-bit gray) declaring ``width`` × ``height``, with a few rows of data."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    rows = zlib.compress(b"\x00" * (min(width, 4096) + 1) * 4)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
                     + chunk(b"IDAT", rows) + chunk(b"IEND", b""))
    return path


def test_tiny_png_declaring_a_huge_size_is_refused_before_decoding(files, tmp_path):
    huge = png_declaring(tmp_path / "huge.png", 20000, 20000)
    assert huge.stat().st_size < 1000
    with pytest.raises(InputTooLargeError, match=r"huge.png: the image is 20000x20000 = 400.0 MP, over the limit "
                                                 r"of 100 MP; refused before decoding"):
        load_bgr(huge)
    calibrator = Calibrator(files["model"], threads=1)
    bad, good = calibrator.calibrate_batch([huge, files["rocket"]], errors="return")
    assert isinstance(bad, InputTooLargeError) and good.image_size == (640, 427)
    res = cli(["calibrate", huge, files["rocket"], "--model", files["model"], "--json"])
    assert res.returncode == 1 and "huge.png: the image is 20000x20000" in res.stderr
    assert json.loads(res.stdout)["image_size"] == [640, 427]
    # The limit is an option: 0.2 MP refuses the 640x427 photo too, per file.
    res = cli(["calibrate", files["rocket"], "--model", files["model"], "--max-pixels", "2e5"])
    assert res.returncode == 1 and "over the limit of 0.2 MP" in res.stderr


def test_image_bytes_get_the_same_limit_and_messages_as_files(tmp_path):
    # Ray datasets of image bytes are decoded on the workers: the same check before decoding.
    from runtime.collection.worker import decode_bytes

    huge = png_declaring(tmp_path / "huge.png", 20000, 20000).read_bytes()
    with pytest.raises(InputTooLargeError, match=r"^k.png: the image is 20000x20000 = 400.0 MP, over the limit "
                                                 r"of 100 MP; refused before decoding"):
        decode_bytes("k.png", huge)
    with pytest.raises(ImageReadError, match=r"^k.jpg: not a readable image"):
        decode_bytes("k.jpg", b"not an image")
    ok, encoded = cv2.imencode(".png", photo("rocket"))
    assert ok and np.array_equal(decode_bytes("r.png", encoded.tobytes()), photo("rocket"))


def test_opencv_limit_holds_only_without_ours_and_only_if_set_before_opencv_loads(tmp_path):
    # OpenCV reads OPENCV_IO_MAX_IMAGE_PIXELS once, when it is loaded: set before the process starts it
    # holds (max_pixels=None turns ours off); set after `import cv2` it does nothing — so no limit of
    # ours may rest on it (a 9 MB Radiance file named .jpg decoded to 144 MP under --max-pixels 1e6).
    code = ("import cv2, numpy as np, os, sys; from runtime.pipeline.image import load_bgr\n"
            "cv2.imwrite(sys.argv[1], np.zeros((300, 400, 3), np.uint8))\n"
            "os.environ['OPENCV_IO_MAX_IMAGE_PIXELS'] = '1000'\n"
            "try:\n    print(load_bgr(sys.argv[1], max_pixels=None).shape)\nexcept Exception as e:\n"
            "    print(type(e).__name__, e)\n")
    for env, out in (({"OPENCV_IO_MAX_IMAGE_PIXELS": "1000"}, "InputTooLargeError"), ({}, "(300, 400, 3)")):
        res = subprocess.run([sys.executable, "-c", code, str(tmp_path / "a.pam")], capture_output=True, text=True,
                             cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO), **env})
        assert res.stdout.startswith(out), res.stdout + res.stderr
    assert "more pixels than OpenCV's own limit (OPENCV_IO_MAX_IMAGE_PIXELS" in subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "a.pam")], capture_output=True, text=True, cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO), "OPENCV_IO_MAX_IMAGE_PIXELS": "1000"}).stdout


@pytest.mark.parametrize("ext", [".pam", ".pfm", ".hdr", ".ras", ".jp2", ".gif"])
def test_header_probe_reads_every_other_format_opencv_decodes(ext, tmp_path):
    path = tmp_path / f"a{ext}"
    image = np.full((123, 457, 3), 100, np.uint8)
    assert cv2.imwrite(str(path), image.astype(np.float32) / 255 if ext in (".pfm", ".hdr") else image)
    assert declared_size(path.read_bytes()) == (457, 123)
    assert load_bgr(path).shape == (123, 457, 3)
    # ... so each is held to the limit before it is decoded.
    with pytest.raises(InputTooLargeError, match=r"is 457x123 = 0.1 MP, over the limit of 0.05 MP"):
        load_bgr(path, max_pixels=50_000)


@pytest.mark.parametrize("data", [
    b"P7\nWIDTH 20\nHEIGHT 20\nWIDTH 60000\nHEIGHT 60000\nDEPTH 3\nMAXVAL 255\nTUPLTYPE RGB\nENDHDR\n",
    b"PF\n60000 60000\n-1.0\n",
    b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 60000 +X 60000\n",
    b"\x59\xa6\x6a\x95" + struct.pack(">IIIIIII", 60000, 60000, 24, 0, 1, 0, 0),
    b"\xff\x4f\xff\x51\x00\x2f\x00\x00" + struct.pack(">IIIIIIIIH", 60000, 60000, 0, 0, 60000, 60000, 0, 0, 3),
    # A JP2 whose header box says 10x10 while its codestream (what OpenJPEG allocates) says 60000².
    b"\x00\x00\x00\x0cjP  \r\n\x87\n" + struct.pack(">I4s", 20, b"ftyp") + b"jp2 " + bytes(4) + b"jp2 "
    + struct.pack(">I4sI4s", 30, b"jp2h", 22, b"ihdr") + struct.pack(">IIHBBBB", 10, 10, 3, 7, 7, 0, 0)
    + struct.pack(">I4s", 0, b"jp2c") + b"\xff\x4f\xff\x51\x00\x2f\x00\x00"
    + struct.pack(">IIIIIIIIH", 60000, 60000, 0, 0, 60000, 60000, 0, 0, 3),
])
def test_crafted_headers_of_the_other_formats_declaring_huge_sizes_are_refused(data, tmp_path):
    w, h = declared_size(data)
    assert w * h == 60000 * 60000
    path = tmp_path / "crafted.jpg"                        # the name says nothing: the bytes do
    path.write_bytes(data + bytes(64))
    with pytest.raises(InputTooLargeError, match="over the limit of 100 MP"):
        load_bgr(path)


def test_a_file_whose_size_cannot_be_read_before_decoding_is_refused(tmp_path):
    # A PNG cut inside its header, an HDR without a resolution line, a JP2 without a codestream: OpenCV
    # might decode what it can; under a pixel limit such a file is not decoded at all.
    ok, png = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))
    for data in (png.tobytes()[:20], b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n", b"\x00\x00\x00\x0cjP  \r\n\x87\n"):
        (tmp_path / "x.jpg").write_bytes(data)
        with pytest.raises(ImageReadError, match=r"x.jpg: not a readable image \(its header is not that of a JPEG, "
                                                 "PNG, .* file whose pixel size can be checked before decoding"):
            load_bgr(tmp_path / "x.jpg")


@pytest.mark.parametrize("ext", [".png", ".jpg", ".bmp", ".webp", ".tif", ".ppm", ".pgm"])
def test_header_probe_reads_what_opencv_writes(ext, tmp_path):
    path = tmp_path / f"a{ext}"
    image = np.zeros((123, 457, 3), np.uint8)
    assert cv2.imwrite(str(path), image if ext != ".pgm" else image[:, :, 0])
    assert declared_size(path.read_bytes()) == (457, 123)


@pytest.mark.parametrize("data", [
    b"\xff\xd8\xff\xc0\x00\x11\x08\xff\xff\xff\xff\x03",             # JPEG SOF0 65535 x 65535
    b"BM" + bytes(12) + struct.pack("<Iii", 40, 70000, -70000),      # BMP, top-down
    b"GIF89a" + struct.pack("<HH", 65535, 65535),
    b"RIFF\x00\x00\x00\x00WEBPVP8X" + bytes(8) + (2**24 - 1).to_bytes(3, "little") * 2,
    b"P6\n# a comment\n60000 60000\n255\n",
    b"II*\x00\x08\x00\x00\x00\x02\x00" + struct.pack("<HHII", 256, 4, 1, 90000) + struct.pack("<HHII", 257, 4, 1, 90000),
])
def test_crafted_headers_declaring_huge_sizes_are_refused(data, tmp_path):
    w, h = declared_size(data)
    assert w * h > 10**9
    path = tmp_path / "crafted.img"
    path.write_bytes(data + bytes(64))
    with pytest.raises(InputTooLargeError, match="over the limit of 100 MP"):
        load_bgr(path)


def test_a_tiff_whose_ifd_follows_its_image_data_is_held_to_the_pixel_limit(tmp_path):
    # libtiff writes the first IFD after the strips: beyond any head of the file, so the probe reads it
    # where it lies — else --max-pixels would not hold for such files.
    image = np.zeros((300, 400, 3), np.uint8)
    pixels = image.tobytes()
    entries = [(256, 4, struct.pack("<I", 400)), (257, 4, struct.pack("<I", 300)), (258, 3, struct.pack("<H", 8)),
               (259, 3, struct.pack("<H", 1)), (262, 3, struct.pack("<H", 2)), (273, 4, struct.pack("<I", 8)),
               (277, 3, struct.pack("<H", 3)), (278, 4, struct.pack("<I", 300)),
               (279, 4, struct.pack("<I", len(pixels)))]
    ifd = struct.pack("<H", len(entries)) + b"".join(struct.pack("<HHI", t, k, 1) + v.ljust(4, b"\x00")
                                                      for t, k, v in entries) + struct.pack("<I", 0)
    late = b"II*\x00" + struct.pack("<I", 8 + len(pixels)) + pixels + ifd
    path = tmp_path / "late.tif"
    path.write_bytes(late)
    assert declared_size(late[:65536]) is None and declared_size(late) == (400, 300)
    np.testing.assert_array_equal(load_bgr(path), image)                       # a TIFF OpenCV decodes
    with pytest.raises(InputTooLargeError, match="400x300 = 0.1 MP, over the limit of 0.05 MP; refused before"):
        load_bgr(path, max_pixels=50_000)
    # One that declares 90000×90000 there, with 70 KB in front of it.
    huge = b"II*\x00" + struct.pack("<I", 70008) + bytes(70000) + struct.pack("<H", 2) \
        + struct.pack("<HHII", 256, 4, 1, 90000) + struct.pack("<HHII", 257, 4, 1, 90000) + struct.pack("<I", 0)
    (tmp_path / "huge.tif").write_bytes(huge)
    with pytest.raises(InputTooLargeError, match="90000x90000 = 8100.0 MP, over the limit of 100 MP"):
        load_bgr(tmp_path / "huge.tif")
    # Its IFD declaring more entries than the file holds: the size in the entries it does hold still counts.
    cut = huge[:70008] + struct.pack("<H", 900) + huge[70010:-4]
    assert declared_size(cut) == (90000, 90000)
    (tmp_path / "cut.tif").write_bytes(cut)
    with pytest.raises(InputTooLargeError, match="90000x90000"):
        load_bgr(tmp_path / "cut.tif")


def test_a_jpeg_cannot_hide_its_frame_header_from_the_pixel_limit(tmp_path):
    # libjpeg skips stray bytes between segments and any number of metadata segments before the frame
    # header; the probe walks them as it does, beyond its head where it must, so --max-pixels holds for each.
    image = cv2.resize(photo("brick"), (400, 300))
    ok, jpg = cv2.imencode(".jpg", image)
    jpg = jpg.tobytes()
    app0_end = 4 + struct.unpack(">H", jpg[4:6])[0]
    pads = b"".join(b"\xff\xed" + struct.pack(">H", 60002) + bytes(60000) for _ in range(3))
    crafted = {"stray": jpg[:app0_end] + b"\x00\x42\x00" + jpg[app0_end:],
               "short": jpg[:2] + b"\xff\xfe\x00\x00\xff\xed\x00\x01" + jpg[2:],   # lengths 0 and 1: skipped as 2
               "late": jpg[:2] + pads + jpg[2:],
               "fill": jpg[:2] + pads + b"\xff" * 70000 + jpg[2:]}
    assert declared_size(crafted["late"][:65536]) is None
    for name, data in crafted.items():
        path = tmp_path / f"{name}.jpg"
        path.write_bytes(data)
        np.testing.assert_array_equal(load_bgr(path), cv2.imdecode(np.frombuffer(jpg, np.uint8), 1))   # real JPEGs
        with pytest.raises(InputTooLargeError, match="400x300 = 0.1 MP, over the limit of 0.05 MP; refused before"):
            load_bgr(path, max_pixels=50_000)
    # One that declares 60000×60000 behind 180 KB of segments is refused as such, not left to OpenCV's limit.
    huge = jpg[:2] + pads + b"\xff\xc0\x00\x11\x08" + struct.pack(">HH", 60000, 60000) + bytes(10)
    (tmp_path / "huge.jpg").write_bytes(huge)
    with pytest.raises(InputTooLargeError, match="60000x60000 = 3600.0 MP, over the limit of 100 MP"):
        load_bgr(tmp_path / "huge.jpg")
    # A header of 70 000 parameterless markers (TEM) cannot be walked to its end in bounded time: refused with
    # the cause, unless the limit is off (OpenCV then decodes it).
    tem = jpg[:2] + b"\xff\x01" * 70000 + jpg[2:]
    (tmp_path / "tem.jpg").write_bytes(tem)
    with pytest.raises(ImageReadError, match="its JPEG header has more than 65536 markers before the image data"):
        load_bgr(tmp_path / "tem.jpg")
    assert load_bgr(tmp_path / "tem.jpg", max_pixels=None).shape == (300, 400, 3)


def test_a_jpeg_of_endless_scans_is_refused_before_decoding(tmp_path):
    # Each scan of a progressive JPEG is a pass over the whole image: a 220 KB file repeating one tiny scan
    # 20 000 times decoded for 37 s at 4000x4000. A real progressive photo (~10 scans) decodes as before.
    image = cv2.resize(photo("brick"), (256, 192))
    ok, jpg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    jpg = jpg.tobytes()
    scans = jpg.count(b"\xff\xda")
    assert 2 < scans <= 20
    path = tmp_path / "progressive.jpg"
    path.write_bytes(jpg)
    np.testing.assert_array_equal(load_bgr(path), cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR))
    last = jpg.rindex(b"\xff\xda")                     # the last scan, repeated before the end of the image
    bomb = jpg[:last] + jpg[last:-2] * 600 + b"\xff\xd9"
    path.write_bytes(bomb)
    with pytest.raises(ImageReadError, match="refused: the JPEG has more than 500 scans"):
        load_bgr(path)
    with pytest.raises(ImageReadError, match="more than 500 scans"):
        decode_image(np.frombuffer(bomb, np.uint8), "bytes")
    assert load_bgr(path, max_pixels=None).shape == (192, 256, 3)      # the limit off: a file you trust


def test_a_small_file_is_read_without_reserving_the_limits_bytes(tmp_path):
    # f.read(limit + 1) reserved 1.6 GB at the default 100 MP limit: with memory capped (a container, a
    # strict-overcommit host) every small image failed as "out of memory".
    path = tmp_path / "small.jpg"
    cv2.imwrite(str(path), np.full((64, 64, 3), 128, np.uint8))
    script = (
        "import resource, sys\n"
        "from runtime.pipeline.image import load_bgr\n"
        "vm = int(open('/proc/self/status').read().split('VmSize:')[1].split()[0]) << 10\n"
        "cap = vm + (1 << 30)\n"                                          # 1 GiB to spare, under the 1.6 GB
        "resource.setrlimit(resource.RLIMIT_AS, (cap, cap))\n"
        "print(load_bgr(sys.argv[1]).shape)\n")
    res = subprocess.run([sys.executable, "-c", script, str(path)], capture_output=True, text=True, cwd=REPO,
                         timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "(64, 64, 3)", res.stderr[-2000:]


def test_a_pnm_cannot_hide_its_size_behind_comments(tmp_path):
    # OpenCV reads a PNM's size after comments of any length; the probe does too, and a number that the
    # head's end cuts ("1000 10|00") is read where it ends, not as the smaller one the head shows.
    pixels = np.full((300, 400, 3), 90, np.uint8)
    body = b"\n400 300\n255\n" + pixels[:, :, ::-1].tobytes()
    files = {"long": b"P6\n#" + b"x" * 70000 + body,
             "many": b"P6\n" + b"# a comment\n" * 10000 + body,
             "cut": b"P6\n#" + b"x" * (65536 - 3 - 1 - 6 - 1) + b"\n400 30" + body[7:]}
    assert declared_size(files["cut"][:65536]) is None
    for name, data in files.items():
        assert declared_size(data) == (400, 300), name
        (tmp_path / f"{name}.ppm").write_bytes(data)
        np.testing.assert_array_equal(load_bgr(tmp_path / f"{name}.ppm"), pixels)
        with pytest.raises(InputTooLargeError, match="400x300 = 0.1 MP, over the limit of 0.05 MP"):
            load_bgr(tmp_path / f"{name}.ppm", max_pixels=50_000)
    assert declared_size(b"P6\n" + b"9" * 5000 + b" 5\n") == (10**9, 5)   # no int of 5000 digits is parsed
    # OpenCV takes the byte that ends a number with it, so a "#" there starts no comment; leading zeros count
    # for nothing.
    for header in (b"P6\n400#300 255\n", b"P6\n0000000000400 300\n255\n"):
        data = header + pixels[:, :, ::-1].tobytes()
        assert declared_size(data) == (400, 300), header
        (tmp_path / "odd.ppm").write_bytes(data)
        np.testing.assert_array_equal(load_bgr(tmp_path / "odd.ppm"), pixels)
        with pytest.raises(InputTooLargeError, match="400x300 = 0.1 MP"):
            load_bgr(tmp_path / "odd.ppm", max_pixels=50_000)


@pytest.mark.skipif(not HEAP_MEASURED, reason="the heap is measured with glibc's mallinfo2 (glibc 2.33+)")
def test_a_batch_of_crafted_files_leaves_the_heap_as_it_found_it(tmp_path):
    from runtime.classical.calibrator import ClassicalCalibrator

    ok, jpg = cv2.imencode(".jpg", cv2.resize(photo("brick"), (320, 240)))
    exif = b"Exif\x00\x00II*\x00\x08\x00\x00\x00\x01\x00" + struct.pack("<HHII", 0x8769, 4, 1, 10**6)
    files = {"photo.jpg": jpg.tobytes(), "cut.jpg": jpg.tobytes()[:3000],
             "header.png": b"\x89PNG\r\n\x1a\n" + bytes(30),
             "bad-exif.jpg": jpg.tobytes()[:2] + b"\xff\xe1" + struct.pack(">H", len(exif) + 2) + exif + jpg.tobytes()[2:],
             "huge.gif": b"GIF89a" + struct.pack("<HH", 65535, 65535) + bytes(64)}
    paths = []
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
        paths.append(tmp_path / name)
    cal = ClassicalCalibrator()
    results = cal.calibrate_batch(paths, errors="return")
    assert [type(r).__name__ for r in results] == ["ClassicalCalibration", "ImageReadError", "ImageReadError",
                                                   "ClassicalCalibration", "InputTooLargeError"]
    assert results[3].exif.startswith("ignored: ") and "Exif IFD offset 1000000" in results[3].exif
    # Crafted files and a photo decoded, read for EXIF and calibrated, 6 × 30 times: the heap's floor stays
    # (a leak of 50 bytes per file would raise it by 7.5 KB a window).
    assert heap_growth(lambda: cal.calibrate_batch(paths, errors="return"), 30, warmup=10) <= 4 * 1024


@pytest.mark.parametrize("data", [b"", b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff", b"BM", b"P6\n", b"II*\x00\xff\xff\xff\xff",
                                  b"RIFF\x00\x00\x00\x00WEBPVP8 ", bytes(100)])
def test_truncated_headers_say_nothing_and_fail_as_unreadable(data, tmp_path):
    assert declared_size(data) is None
    path = tmp_path / "short.png"
    path.write_bytes(data)
    with pytest.raises(ImageReadError, match="not a readable image"):
        load_bgr(path)


def test_jpeg_with_a_huge_exif_block_and_absurd_orientation_decodes_normally(tmp_path):
    # An APP1 block of 60 KB of garbage EXIF before the frame: the probe skips it, OpenCV too.
    ok, jpeg = cv2.imencode(".jpg", photo("rocket"))
    body = jpeg.tobytes()
    exif = b"Exif\x00\x00II*\x00\x08\x00\x00\x00\x01\x00" + struct.pack("<HHIHH", 0x0112, 3, 1, 65535, 0)
    exif += os.urandom(60000)
    crafted = body[:2] + b"\xff\xe1" + struct.pack(">H", len(exif) + 2) + exif + body[2:]
    (tmp_path / "exif.jpg").write_bytes(crafted)
    assert declared_size(crafted) == (640, 427)
    assert load_bgr(tmp_path / "exif.jpg").shape[:2] in ((427, 640), (640, 427))


# --------------------------------------------------------------------------- options

def test_seed_sizes_and_principal_point_are_checked_where_they_are_given(files):
    """A seed numpy would refuse failed per image, at calibrate time, only with --selection official;
    decode_outputs took a width of 0 (ZeroDivisionError) or −320 (a negative focal, silently); a set as
    the principal point was unpacked in its own order ({100, 200} → (200, 100))."""
    from runtime import decode_outputs

    for seed in (-1, 2**32, 1.5, "x", True):
        with pytest.raises(InvalidOptionError, match=r"seed must be None or an integer from 0 to 2\^32 - 1"):
            Calibrator(files["model"], selection="official", seed=seed)
    assert Calibrator(files["model"], selection="official", seed=2**32 - 1).seed == 2**32 - 1
    good = {"pred_zvp": [[0.05, -1, 0.1]], "pred_fovy": [[1.0]], "pred_hl": [[0, -1, 0.1]]}
    for w, h in ((0, 240), (-320, 240), (float("nan"), 240), (320.5, 240), (320, True)):
        with pytest.raises(InvalidOptionError, match=r"(width|height) must be the image's size in pixels"):
            decode_outputs("sofi", good, w, h)
    with pytest.raises(InvalidOptionError, match=r"index 5 is outside the batch of 1 in 'pred_zvp'"):
        decode_outputs("sofi", good, 320, 240, index=5)
    assert decode_outputs("sofi", good, np.int64(320), 240).image_size == (320, 240)
    for point in ({100, 200}, {100: 1, 200: 2}):
        with pytest.raises(InvalidOptionError, match="principal_point must be two numbers"):
            ClassicalCalibrator(principal_point=point)
    assert ClassicalCalibrator(principal_point=np.array([100, 200])).principal_point == (100.0, 200.0)


def test_threads_and_pixel_limit_are_range_checked(files):
    assert check_threads(None) is None and check_threads(0) is None and check_threads(2) == 2
    for bad in (-1, max_threads() + 1, 100000, 1.5, True, "4"):
        with pytest.raises(InvalidOptionError, match="threads must be"):
            check_threads(bad)
    with pytest.raises(InvalidOptionError, match=r"threads must be between 1 and \d+"):
        Calibrator(files["model"], threads=-1)
    assert check_max_pixels(0) is None and check_max_pixels(1e8) == 10**8
    for bad in (-5, 10, float("nan"), float("inf"), True):
        with pytest.raises(InvalidOptionError, match="max_pixels must be"):
            check_max_pixels(bad)
    for flag in (["--threads", "100000"], ["--threads", "-1"], ["--max-pixels", "-3"]):
        res = cli(["calibrate", files["rocket"], "--model", files["model"], *flag])
        assert res.returncode == 2 and len(stderr_lines(res)) == 1, res.stderr
        assert "must be" in res.stderr


# --------------------------------------------------------------------------- video

def test_truncated_video_is_a_failed_input_with_its_frame_count(files, tmp_path):
    video = write_clip(tmp_path / "clip.avi", photo("rocket"), 6, shift=5)
    full = video.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(full[:len(full) // 2])               # the index stays at the front: it still says 6
    res = cli(["calibrate", video, "--model", files["model"], "--json"])
    assert res.returncode == 0 and len(res.stdout.splitlines()) == 6
    res = cli(["calibrate", cut, files["rocket"], "--model", files["model"], "--json"])
    assert res.returncode == 1
    rows = [json.loads(line) for line in res.stdout.splitlines()]
    read = [r["frame"] for r in rows if "frame" in r]
    assert 0 < len(read) < 6 and rows[-1]["input"].endswith("rocket.jpg")
    assert f"cut.avi: the video is truncated or corrupt: {len(read)} of the 6 frames" in res.stderr
    assert "1 input(s) failed" in res.stderr
    # Frames over the pixel limit: refused from the container's frame size, before any is decoded.
    res = cli(["calibrate", video, "--model", files["model"], "--json", "--max-pixels", "5e4"])
    assert res.returncode == 1 and res.stdout == ""
    assert "clip.avi: each video frame is 320x240 = 0.1 MP, over the limit of 0.05 MP" in res.stderr


def test_bad_videos_get_the_one_line_message_without_opencvs_own_logs(tmp_path):
    # OpenCV and FFmpeg printed their own lines beside ours ("[ WARN:0@0.2] global cap.cpp:212 …", "moov atom
    # not found", "[mjpeg @ 0x…] overread 8"); the CLI now quiets them unless OPENCV_LOG_LEVEL is set.
    clip = write_clip(tmp_path / "clip.avi", photo("rocket"), 6, shift=5)
    (tmp_path / "cut.avi").write_bytes(clip.read_bytes()[:clip.stat().st_size // 2])
    (tmp_path / "junk.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(100))
    res = cli(["calibrate", tmp_path / "cut.avi", tmp_path / "junk.mp4", "--json"])
    assert res.returncode == 1
    assert stderr_lines(res) == [
        f"sofi-edge calibrate: {tmp_path / 'cut.avi'}: the video is truncated or corrupt: 3 of the 6 frames its "
        "container declares could be read; skipped",
        f"sofi-edge calibrate: {tmp_path / 'junk.mp4'}: OpenCV cannot open this video; check the file or convert it "
        "to MP4; skipped",
        "sofi-edge calibrate: 2 input(s) failed, 3 calibrated"], res.stderr
    loud = cli(["calibrate", tmp_path / "junk.mp4"], OPENCV_LOG_LEVEL="INFO")
    assert "global cap.cpp" in loud.stderr                    # a user's own setting is kept


def test_a_closed_stdout_is_refused_not_a_silent_loss(tmp_path):
    # With stdout closed (>&-) print() did nothing: exit 0, every result gone.
    image = tmp_path / "rocket.jpg"
    cv2.imwrite(str(image), photo("rocket"))
    res = subprocess.run([sys.executable, "-m", "runtime.cli", "calibrate", str(image), "--json"],
                         capture_output=False, stdout=None, stderr=subprocess.PIPE, text=True, cwd=REPO, timeout=180,
                         env={**os.environ, "PYTHONPATH": str(REPO)}, preexec_fn=lambda: os.close(1))
    assert res.returncode == 2
    assert res.stderr.strip() == ("sofi-edge: standard output is closed; the results would be lost (redirect it to a "
                                  "file or /dev/null instead)")


# --------------------------------------------------------------------------- names, folders, --draw

def _not_utf8(folder: Path, name: bytes) -> Path:
    """``folder / name`` for a name that is not UTF-8 (Python holds its bytes as surrogates)."""
    return folder / os.fsdecode(name)


def test_printable_shows_name_bytes_and_control_characters():
    assert printable(os.fsdecode(b"a\xff\xfe.jpg")) == "a\\xff\\xfe.jpg"
    assert printable("c\nd\t.jpg") == "c\\x0ad\\x09.jpg" and printable("ü ok.jpg") == "ü ok.jpg"
    assert printable("\ud800") == "\\ud800"               # a surrogate no name's byte gives


def test_names_that_are_not_utf8_fail_or_pass_alone(files, tmp_path):
    # OpenCV's binding crashed (SIGSEGV) on a video or --draw name that is not UTF-8, losing the batch; a
    # photo of such a name is read by Python and calibrates. Names are printed with their bytes as \xNN
    # even where stdout is strict UTF-8 (a UnicodeEncodeError lost the rest of the table).
    clip = write_clip(tmp_path / "clip.avi", photo("rocket"), 2)
    os.rename(clip, _not_utf8(tmp_path, b"v\xff.avi"))
    photo_copy = _not_utf8(tmp_path, b"p\xff.jpg")
    photo_copy.write_bytes(files["rocket"].read_bytes())
    newline = tmp_path / "n\nl.jpg"
    newline.write_bytes(files["rocket"].read_bytes())
    drawn = tmp_path / "drawn"
    res = cli(["calibrate", _not_utf8(tmp_path, b"v\xff.avi"), photo_copy, newline, files["rocket"], "--draw", drawn],
              PYTHONIOENCODING="utf-8")
    assert res.returncode == 1, res.stderr
    table = res.stdout.splitlines()
    assert [line.split()[-1] for line in table[1:]] == [f"{tmp_path}/p\\xff.jpg", f"{tmp_path}/n\\x0al.jpg",
                                                        str(files["rocket"])]
    assert f"{tmp_path}/v\\xff.avi: its name is not valid UTF-8, which OpenCV cannot open as a video" in res.stderr
    assert "1 input(s) failed, 3 calibrated" in res.stderr
    assert sorted(os.listdir(os.fsencode(drawn))) == [b"n\nl.jpg", b"p\xff.jpg", b"rocket.jpg"]
    assert cv2.imread(str(drawn / "rocket.jpg")).shape == photo("rocket").shape


def test_draw_never_writes_over_an_input(files, tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    original = files["rocket"].read_bytes()
    (folder / "a.jpg").write_bytes(original)
    (folder / "b.jpg").write_bytes(original)                # another photo, not an input of this run
    cv2.imwrite(str(folder / "b.png"), photo("rocket"))
    res = cli(["calibrate", folder / "a.jpg", folder / "b.png", "--draw", folder])
    assert res.returncode == 0, res.stderr
    assert (folder / "a.jpg").read_bytes() == original and (folder / "a_2.jpg").is_file()
    assert (folder / "b.jpg").read_bytes() == original and (folder / "b_2.jpg").is_file()
    # A --draw path that is a file, or lies under one: an option error before anything runs.
    for target in (folder / "a.jpg", folder / "a.jpg" / "sub"):
        res = cli(["calibrate", folder, "--draw", target])
        assert res.returncode == 2 and res.stdout == "" and len(stderr_lines(res)) == 1, res.stderr
        assert f"--draw {target}: cannot make that folder" in res.stderr


def test_folders_deep_or_unreadable_and_names_too_long_are_that_paths_failure(files, tmp_path):
    # A tree 1500 folders deep (rglob raised RecursionError), a symlink loop, and an argument longer than
    # the system's name limit (OSError: File name too long lost the batch): each is skipped or reported
    # alone, the photo beside them is calibrated.
    deep = tmp_path / "deep"
    deep.mkdir()
    fd = os.open(deep, os.O_RDONLY)
    for _ in range(1500):
        os.mkdir("d", dir_fd=fd)
        inner = os.open("d", os.O_RDONLY, dir_fd=fd)
        os.close(fd)
        fd = inner
    (tmp_path / "loop").symlink_to(deep)
    os.symlink("../..", "up", dir_fd=fd)
    fd_image = os.open("x.jpg", os.O_WRONLY | os.O_CREAT, 0o644, dir_fd=fd)
    os.write(fd_image, files["rocket"].read_bytes())
    os.close(fd_image)
    os.close(fd)
    try:
        sources, bad = expand_inputs([str(deep), str(tmp_path / "loop"), "x" * 300, str(files["rocket"])])
    finally:                                            # pytest's own cleanup (shutil.rmtree) recurses too
        bottom = deep.joinpath(*["d"] * 1500)
        (bottom / "up").unlink()
        (bottom / "x.jpg").unlink()
        for level in range(1500, 0, -1):
            os.rmdir(deep.joinpath(*["d"] * level))
    assert [s.path.name for s in sources] == ["x.jpg", "x.jpg", "rocket.jpg"]
    assert len(sources[0].path.parts) > 1500 and bad == [("x" * 300, "File name too long")]
    os.mkfifo(tmp_path / "pipe.jpg")
    (tmp_path / "dangling.jpg").symlink_to(tmp_path / "nowhere.jpg")
    assert expand_inputs([str(tmp_path / "pipe.jpg"), str(tmp_path / "dangling.jpg")])[1] == [
        (str(tmp_path / name), "not a regular file or folder (a pipe, a device or a broken link?)")
        for name in ("pipe.jpg", "dangling.jpg")]
    # Inside a folder, entries named as images that are no file to read are said too (they got no row and
    # no message), beside the folder's images.
    odd = tmp_path / "odd"
    odd.mkdir()
    os.link(files["rocket"], odd / "good.jpg")
    os.mkfifo(odd / "fifo.jpg")
    (odd / "dangling.jpg").symlink_to(odd / "nowhere.jpg")
    (odd / "loop.jpg").symlink_to(odd / "loop.jpg")
    (odd / "dir.jpg").symlink_to(tmp_path)
    (odd / "notes.txt").symlink_to(odd / "nowhere.txt")        # not named as an image: not looked at
    sources, bad = expand_inputs([str(odd)])
    assert [s.path.name for s in sources] == ["good.jpg"]
    assert [(Path(p).name, why.split(" (")[0]) for p, why in bad] == [
        ("dangling.jpg", "cannot be read"), ("dir.jpg", "not a regular file"), ("fifo.jpg", "not a regular file"),
        ("loop.jpg", "cannot be read")]
    res = cli(["calibrate", "x" * 300, files["rocket"]])
    assert res.returncode == 1 and res.stdout.splitlines()[-1].endswith("rocket.jpg")
    assert f"{'x' * 300}: File name too long; skipped" in res.stderr


def test_an_image_file_longer_than_the_pixel_limit_allows_is_not_read(files, tmp_path):
    # 8 bytes a pixel plus 16 MiB of metadata: a 1.2 GB file of junk was read whole before being refused.
    big = tmp_path / "big.jpg"
    with open(big, "wb") as fh:
        fh.write(files["rocket"].read_bytes())
        fh.truncate(max_file_bytes(10**6) + 1)
    with pytest.raises(InputTooLargeError, match=rf"big.jpg: the file is over {max_file_bytes(10**6)} bytes"):
        load_bgr(big, 10**6)
    assert load_bgr(big, None).shape == photo("rocket").shape       # no limit: the JPEG is read, the rest ignored
    assert load_bgr(big, 2 * 10**6).shape == photo("rocket").shape


# --------------------------------------------------------------------------- given segments

@pytest.mark.parametrize("segments, why", [
    ([[0, 0, float("inf"), 5], [10, 10, 100, 10]], r"segment 0 has coordinates .* must be finite"),
    ([[10, 10, 100, 10], [float("nan"), 0, 50, 5]], r"segment 1 has coordinates \[nan"),
    ([[1e308, -1e308, 1e308, 1e308]], r"within ±1e\+07 px"),
    (np.zeros((4, 3)), r"must be \[N, 4\]"),
    (np.zeros((2, 2, 4)), r"must be \[N, 4\]"),
    ([["a", "b", "c", "d"]], r"must be a numeric \[N, 4\] array"),
    ([[1, 2, 3, 4], [1, 2]], r"must be a numeric \[N, 4\] array"),
    ([[10, 10, 100, 10], [10**400, 0, 0, 0]], r"must be a numeric \[N, 4\] array.*int too large"),  # JSON's ints
    ({"x1": 0}, r"must be a numeric \[N, 4\] array"),
    (5, r"must be \[N, 4\] .*got shape \(\)"),
    ([[10, 10, 100, 10]] * 3 + [[0, 0, 1e300, 0]], r"segment 3 has coordinates"),
])
@pytest.mark.parametrize("kind", ["network", "classical"])
def test_crafted_segments_are_refused_per_image(segments, why, kind, files, tmp_path):
    # Segments read from a JSON file a user was given: one NaN or inf would reach every output. The
    # classical calibrator checked only the first row: a later inf raised a bare "Probabilities contain
    # NaN" ValueError that lost the batch, a later 1e300 gave a flagged prior camera with inf segments.
    path = tmp_path / "segments.json"
    path.write_text(json.dumps(segments.tolist() if isinstance(segments, np.ndarray) else segments)
                    .replace("Infinity", "1e999"))
    loaded = json.loads(path.read_text())
    calibrator = Calibrator(files["model"], threads=1) if kind == "network" else ClassicalCalibrator()
    good = [[10.0, 10.0, 300.0, 12.0], [50.0, 20.0, 52.0, 400.0]]
    bad, ok = calibrator.calibrate_batch([files["rocket"]] * 2, segments=[loaded, good], errors="return")
    assert isinstance(bad, InvalidSegmentsError) and isinstance(bad, ValueError)
    assert re.search(why, str(bad)), str(bad)
    assert np.isfinite(ok.pitch) and ok.segments.shape == (2, 4)


# --------------------------------------------------------------------------- graph output shapes

@pytest.mark.parametrize("head, keep, axis, shape", [("pred_zvp", 2, 1, r"\[1, 2\]"),
                                                     ("pred_vline_logits", 3, 1, r"\[1, 3, 1\]")])
def test_graph_output_of_the_wrong_shape_is_a_model_error(head, keep, axis, shape, files, tmp_path):
    path = model_with_head_sliced(tmp_path / "m.onnx", head, keep, axis)
    with pytest.raises(ModelRunError, match=rf"output '{head}' is float32{shape}, the decoder needs"):
        Calibrator(path, threads=1).calibrate(files["rocket"])
    res = cli(["calibrate", files["rocket"], "--model", path])
    assert res.returncode == 2 and len(stderr_lines(res)) == 1 and f"output '{head}'" in res.stderr



def model_with_output_cast(path: Path, output: str, elem_type: int) -> Path:
    """The toy CTRL-C model with graph output ``output`` cast to ``elem_type`` (ONNX's TensorProto enum); an
    output that is not already one gets added."""
    model = onnx.load(str(toy_model(path, "ctrlc")))
    graph = model.graph
    source = output if any(o.name == output for o in graph.output) else "pred_zvp"
    for node in graph.node:
        node.output[:] = [f"{o}_raw" if o == output else o for o in node.output]
    renamed = f"{source}_raw" if source == output else source
    graph.node.append(helper.make_node("Cast", [renamed], [output], to=elem_type))
    if source == output:
        next(o for o in graph.output if o.name == output).type.tensor_type.elem_type = elem_type
    else:
        graph.output.append(helper.make_tensor_value_info(output, elem_type, None))
    onnx.save(model, str(path))
    return path


@pytest.mark.parametrize("engine", ["onnxruntime", "openvino"])
@pytest.mark.parametrize("output, elem_type, why", [
    # onnxruntime raised a RuntimeError per image ("No corresponding Numpy type"); OpenVINO handed out the
    # raw bits (float8 as uint8, bfloat16 as float16) and the decoder read them as a camera.
    ("pred_zvp", onnx.TensorProto.BFLOAT16, r"graph output\(s\) 'pred_zvp' is (bfloat16|bf16), a type the runtime"),
    ("pred_fovy", onnx.TensorProto.FLOAT8E4M3FN, r"'pred_fovy' is (float8e4m3fn|f8e4m3), a type the runtime"),
    ("extra_int4", onnx.TensorProto.INT4, r"'extra_int4' is (int4|i4), a type the runtime cannot read"),
    # A float64 head runs at float32 on OpenVINO's CPU: the engines would give two cameras.
    ("pred_hl", onnx.TensorProto.DOUBLE, r"head output\(s\) 'pred_hl' is float64; the decoder reads float32 or"),
])
def test_outputs_of_types_the_runtime_cannot_read_are_refused_at_load(engine, output, elem_type, why, files,
                                                                      tmp_path):
    path = model_with_output_cast(tmp_path / "m.onnx", output, elem_type)
    with pytest.raises(ModelLoadError, match=why):
        Calibrator(path, threads=1, engine=engine)
    res = cli(["calibrate", files["rocket"], "--model", path, "--engine", engine])
    assert res.returncode == 2 and len(stderr_lines(res)) == 1 and repr(output) in res.stderr, res.stderr


def test_a_float16_head_and_a_float64_extra_output_still_run(files, tmp_path):
    cal = Calibrator(model_with_output_cast(tmp_path / "h.onnx", "pred_fovy", onnx.TensorProto.FLOAT16), threads=1)
    want = Calibrator(files["model"], threads=1).calibrate(files["rocket"])
    got = cal.calibrate(files["rocket"])
    # float16 keeps about 3 decimal digits: the field of view to ~0.03°, the pitch (decoded with it) to ~0.001°
    assert abs(got.vfov - want.vfov) < 0.03 and abs(got.pitch - want.pitch) < 0.002 and got.vfov != want.vfov
    extra = Calibrator(model_with_output_cast(tmp_path / "x.onnx", "extra_f64", onnx.TensorProto.DOUBLE), threads=1)
    assert extra.calibrate(files["rocket"]).pitch == pytest.approx(want.pitch, abs=1e-9)

def _msda_node_changed(path: Path, case: str) -> Path:
    model = onnx.load(str(crafted_msda_model(path, [(4, 4)], [0], 16)))
    node = next(n for n in model.graph.node if n.op_type == C.MSDA_OP)
    if case.endswith("_table"):                             # read as int64 by OpenVINO's check: UB for a float
        at = next(i for i, t in enumerate(model.graph.initializer) if t.name == "spatial_shapes")
        table = np.array([[1e30, np.nan]], np.float32) if case == "float_table" else np.array([[4, 4]], np.int16)
        model.graph.initializer[at].CopyFrom(numpy_helper.from_array(table, "spatial_shapes"))
    elif case == "4_inputs":
        del node.input[4]
    else:
        node.input.append("attention_weights")
    onnx.save(model, str(path))
    return path


MSDA_NODE_CASES = {  # case: (onnxruntime's cause, OpenVINO's)
    "int16_table": ("Type 'tensor\\(int16\\)' of input parameter \\(spatial_shapes\\)",
                    "node is invalid \\(MSDeformAttn: spatial_shapes must be int64, got i16\\)"),
    "float_table": ("Type 'tensor\\(float\\)' of input parameter \\(spatial_shapes\\)",
                    "node is invalid \\(MSDeformAttn: spatial_shapes must be int64, got f32\\)"),
    "4_inputs": ("MSDeformAttn:1\\) has input size 4 not in range \\[min=5, max=5\\]",
                 "node is invalid \\(MSDeformAttn: the node must have 5 inputs .*it has 4\\)"),
    "6_inputs": ("has input size 6", "node is invalid \\(MSDeformAttn: the node must have 5 inputs .*it has 6\\)")}


@pytest.mark.parametrize("case", sorted(MSDA_NODE_CASES))
def test_a_malformed_msda_node_is_a_model_error_on_both_engines(case, files, msda_library, openvino_extension,
                                                               tmp_path):
    # Before round 14: OpenVINO called 4 or 6 inputs an extension that "did not convert it" (build it), and so
    # did onnxruntime for 6 inputs; a float level table was converted to int64 out of range.
    path = _msda_node_changed(tmp_path / "m.onnx", case)
    for engine, cause in zip(("onnxruntime", "openvino"), MSDA_NODE_CASES[case]):
        with pytest.raises(ModelLoadError, match=cause):
            Calibrator(path, threads=1, engine=engine)


def test_metadata_props_are_read_from_the_protobuf_as_onnx_reads_them(tmp_path):
    # Entries in file order, whatever surrounds them: a graph of any size is skipped by its length.
    model = onnx.load(str(toy_model(tmp_path / "m.onnx", "sofi", custom_node=True)))
    model.metadata_props.add(key="üñí", value="x" * 70000)
    model.doc_string = "d" * 100000
    onnx.save(model, str(tmp_path / "m.onnx"))
    assert read_metadata_props(tmp_path / "m.onnx") == [(p.key, p.value) for p in model.metadata_props]
    for junk in (b"", b"\x00" * 10, b"\xff" * 20, b"\x72\xff\xff\xff\xff\x0f"):   # none, or a length past the end
        (tmp_path / "j.onnx").write_bytes(junk)
        assert read_metadata_props(tmp_path / "j.onnx") == []


def _field(number: int, payload: bytes) -> bytes:
    """A length-delimited protobuf field."""
    def varint(n: int) -> bytes:
        out = b""
        while True:
            out += bytes([(n & 0x7F) | (0x80 if n > 0x7F else 0)])
            n >>= 7
            if not n:
                return out
    return varint(number << 3 | 2) + varint(len(payload)) + payload


def _entry_bytes(key: bytes, value: bytes, extra: bytes = b"") -> bytes:
    return _field(14, _field(1, key) + extra + _field(2, value))


HIDDEN_REPEATS = {  # how the repeated key is hidden from a walker, as protobuf still reads it
    "plain": b"",
    "padded": _field(3, b"\0" * (1 << 21)),                # an entry over 1 MiB in all
    "group_before": bytes([(100 << 3 | 3) & 0x7F | 0x80, (100 << 3 | 3) >> 7, (100 << 3 | 4) & 0x7F | 0x80,
                           (100 << 3 | 4) >> 7]),           # an unknown top-level group
    "filler": b"".join(_entry_bytes(f"x{i}".encode(), b"") for i in range(5000)),
    "wrapped_tag": None,   # field 14's tag in 5 bytes with high bits set: onnxruntime keeps its low 32 bits
}


@pytest.mark.parametrize("hidden", sorted(HIDDEN_REPEATS))
@pytest.mark.parametrize("engine", ["onnxruntime", "openvino"])
def test_a_repeated_key_is_found_however_it_is_hidden(hidden, engine, tmp_path):
    path = toy_model(tmp_path / "m.onnx", "ctrlc")
    extra = HIDDEN_REPEATS[hidden] or b""
    tail = _entry_bytes(b"sofi_edge.mean", b"[0.1, 0.2, 0.3]", extra if hidden == "padded" else b"")
    if hidden == "wrapped_tag":                 # onnx's own parser refuses it; onnxruntime reads it
        tail = bytes([0xF2, 0x80, 0x80, 0x80, 0x10]) + tail[1:]
    path.write_bytes(path.read_bytes() + (b"" if hidden == "padded" else extra) + tail)
    if hidden != "wrapped_tag":
        assert [p.key for p in onnx.load(str(path)).metadata_props].count("sofi_edge.mean") == 2
    with pytest.raises(ModelMetadataError, match="metadata key 'sofi_edge.mean' appears more than once"):
        Calibrator(path, threads=1, engine=engine)


@pytest.mark.parametrize("engine", ["onnxruntime", "openvino"])
def test_metadata_that_is_not_utf8_is_a_metadata_error(engine, tmp_path):
    # Anyone's key or value: onnxruntime's map and OpenVINO's rt_info raised UnicodeDecodeError (exit 1).
    path = toy_model(tmp_path / "m.onnx", "ctrlc")
    path.write_bytes(path.read_bytes() + _entry_bytes(b"author", b"\xff"))
    with pytest.raises(ModelMetadataError, match="its metadata holds text that is not UTF-8"):
        Calibrator(path, threads=1, engine=engine)


@pytest.mark.parametrize("engine", ["onnxruntime", "openvino"])
def test_a_repeated_metadata_key_is_refused_by_both_engines(engine, tmp_path):
    # onnxruntime's map keeps the last, OpenVINO's rt_info the first: the file read two ways (random_weights
    # false under one engine, true under the other; an arch one engine refused, the other ran).
    model = onnx.load(str(toy_model(tmp_path / "m.onnx", "ctrlc")))
    model.metadata_props.add(key="sofi_edge.random_weights", value="false")
    onnx.save(model, str(tmp_path / "m.onnx"))
    with pytest.raises(ModelMetadataError, match="metadata key 'sofi_edge.random_weights' appears more than once"):
        Calibrator(tmp_path / "m.onnx", threads=1, engine=engine)
    assert read_spec(toy_model(tmp_path / "ok.onnx", "ctrlc")).arch == "ctrlc"


# --------------------------------------------------------------------------- graph inputs

def model_with_inputs_changed(path: Path, case: str) -> Path:
    """The toy CTRL-C model with its graph inputs declared otherwise than its metadata makes the runtime feed."""
    model = onnx.load(str(toy_model(path, "ctrlc")))
    image = model.graph.input[0].type.tensor_type
    if case == "float64":
        image.elem_type = onnx.TensorProto.DOUBLE
        model.graph.node.insert(0, helper.make_node("Cast", ["image"], ["image_f32"], to=onnx.TensorProto.FLOAT))
        for node in model.graph.node[1:]:
            node.input[:] = ["image_f32" if name == "image" else name for name in node.input]
    elif case == "size":
        image.shape.dim[2].dim_value = image.shape.dim[3].dim_value = 256
    elif case == "no_shape":
        image.ClearField("shape")
    elif case == "rank":
        image.shape.dim.add().dim_value = 1
    else:                                                   # a fixed batch
        for graph_input in model.graph.input:
            graph_input.type.tensor_type.shape.dim[0].dim_value = int(case)
    onnx.save(model, str(path))
    return path


INPUT_CASES = {"float64": "graph input 'image' is float64; the runtime feeds float32",
               "size": r"graph input 'image' takes \[batch, 3, 256, 256\]; its metadata makes the runtime feed "
                       r"\[batch, 3, 512, 512\]",
               "no_shape": r"graph input 'image' has no declared shape; the runtime feeds \[batch, 3, 512, 512\]",
               "rank": "graph input 'image' has rank 5",
               "0": "graph input 'image' has a fixed batch of 0; an export's is 1 to 1024",     # range(0, n, 0)
               "5000": "graph input 'image' has a fixed batch of 5000"}     # each call padded to 5000 copies


@pytest.mark.parametrize("engine", ["onnxruntime", "openvino"])
@pytest.mark.parametrize("case", sorted(INPUT_CASES))
def test_graph_inputs_that_do_not_take_the_feeds_are_a_model_error_at_load(case, engine, files, tmp_path):
    # Before round 14: onnxruntime raised IndexError (no shape) or ValueError (batch 0); OpenVINO failed each
    # image alone (exit 1), under --engine auto too.
    path = model_with_inputs_changed(tmp_path / "m.onnx", case)
    with pytest.raises(ModelLoadError, match=INPUT_CASES[case]):
        Calibrator(path, threads=1, engine=engine)
    res = cli(["calibrate", files["rocket"], "--model", path, "--engine", engine])
    assert res.returncode == 2 and len(stderr_lines(res)) == 1 and re.search(INPUT_CASES[case], res.stderr)


def test_a_sequence_output_is_a_model_error_at_load(files, tmp_path):
    model = onnx.load(str(toy_model(tmp_path / "m.onnx", "ctrlc")))
    next(n for n in model.graph.node if n.output[0] == "pred_zvp").output[0] = "zvp"
    model.graph.node.append(helper.make_node("SequenceConstruct", ["zvp", "pred_fovy"], ["pred_zvp"]))
    model.graph.output[0].CopyFrom(helper.make_tensor_sequence_value_info("pred_zvp", onnx.TensorProto.FLOAT, None))
    onnx.save(model, str(tmp_path / "m.onnx"))
    with pytest.raises(ModelLoadError, match=r"graph output 'pred_zvp' is seq\(tensor\(float\)\), not a tensor"):
        Calibrator(tmp_path / "m.onnx", threads=1, engine="onnxruntime")
    with pytest.raises(ModelLoadError, match="OpenVINO cannot read .* No conversion rule found for operations"):
        Calibrator(tmp_path / "m.onnx", threads=1, engine="openvino")


# --------------------------------------------------------------------------- external data

@pytest.mark.parametrize("engine", ["onnxruntime", "openvino"])
@pytest.mark.parametrize("where", ["absolute", "parent", "symlink", "inside"])
def test_external_data_outside_the_model_folder_is_refused(where, engine, tmp_path):
    # An initializer stored "externally" can name any file; onnxruntime (1.32) and OpenVINO (2026.5)
    # both refuse paths that leave the model's folder, symlinks included, so a model cannot read
    # /etc/... into a tensor. OpenVINO's cause follows its source locations, which the message leaves out.
    folder = tmp_path / "model"
    folder.mkdir()
    secret = tmp_path / "secret.txt"
    secret.write_bytes(b"secret!!")
    (folder / "weights.bin").write_bytes(b"weights!")
    (folder / "link.bin").symlink_to(secret)
    location = {"absolute": str(secret), "parent": "../secret.txt", "symlink": "link.bin", "inside": "weights.bin"}
    model = onnx.load(str(toy_model(folder / "m.onnx", "ctrlc")))
    tensor = onnx.TensorProto(name="blob", data_type=onnx.TensorProto.UINT8, dims=[1, 8],
                              data_location=onnx.TensorProto.EXTERNAL)
    for key, value in (("location", location[where]), ("offset", "0"), ("length", "8")):
        tensor.external_data.add(key=key, value=value)
    model.graph.initializer.append(tensor)
    model.graph.node.append(helper.make_node("Identity", ["blob"], ["blob_out"]))
    model.graph.output.append(helper.make_tensor_value_info("blob_out", onnx.TensorProto.UINT8, [1, 8]))
    onnx.save(model, str(folder / "m.onnx"))
    if where == "inside":
        raw = Calibrator(folder / "m.onnx", threads=1, engine=engine).calibrate(photo("rocket")).raw
        blob = raw["blob_out"] if "blob_out" in raw else raw["blob"]    # OpenVINO may keep the Identity's input name
        assert bytes(blob) == b"weights!"      # raw holds this input's row of each output: the file's bytes
        return
    why = "External data path" if engine == "onnxruntime" else "which is outside the base directory"
    with pytest.raises(ModelLoadError, match=why) as err:
        Calibrator(folder / "m.onnx", threads=1, engine=engine)
    assert "\n" not in str(err.value) and "core.cpp" not in str(err.value)
    res = cli(["calibrate", photo("rocket"), "--model", folder / "m.onnx", "--engine", engine])
    assert res.returncode == 2 and len(stderr_lines(res)) == 1 and re.search(why, res.stderr)


# --------------------------------------------------------------------------- memory

_OOM = """
import resource, sys
from pathlib import Path
import cv2, numpy as np
from runtime import Calibrator, ClassicalCalibrator
from tests.support.photos import photo
from tests.support.runtime_models import toy_model
big = Path(sys.argv[2])
yy, xx = np.mgrid[0:9000, 0:9000]
cv2.imwrite(str(big), ((xx // 300 + yy // 300) % 2 * 200 + 20).astype(np.uint8))   # 81 MP, under the limit
del yy, xx
cal = Calibrator(toy_model(big.with_suffix(".onnx"), "ctrlc"), threads=1)
cal.calibrate(photo("rocket"))
vm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmSize")) * 1024
resource.setrlimit(resource.RLIMIT_AS, (vm + int(sys.argv[1]) * 2**20, resource.RLIM_INFINITY))
bad, good = cal.calibrate_batch([big, photo("rocket")], errors="return")
print(type(bad).__name__, "|", bad, "|", type(good).__name__, good.image_size)
"""


# With 300 MB to spare OpenCV cannot allocate the 243 MB decoded image; with 600 MB numpy's
# MemoryError comes later, in LSD. Where exactly depends on the allocator, so either is accepted.
@pytest.mark.parametrize("headroom_mb", [300, 600])
def test_out_of_memory_in_one_input_is_that_inputs_error(headroom_mb, tmp_path):
    res = subprocess.run([sys.executable, "-c", _OOM, str(headroom_mb), str(tmp_path / "big.png")],
                         capture_output=True, text=True, cwd=REPO, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert res.returncode == 0, res.stderr[-2000:]
    kind, message, rest = res.stdout.strip().split(" | ")
    assert kind == "InputTooLargeError" and message.endswith(
        "big.png: out of memory while calibrating this image; downscale it or lower the pixel limit "
        "(max_pixels / --max-pixels)"), res.stdout
    assert rest == "Calibration (640, 427)"                  # the next image of the batch is calibrated


@pytest.mark.parametrize("batch", [1, -1])
@pytest.mark.parametrize("name", sorted(CRAFTED))
def test_crafted_level_table_is_refused_by_the_openvino_engine_too(name, batch, files, openvino_extension, tmp_path):
    # The OpenVINO extension shares validate.h: the baked table is refused when the model is read, or, where
    # the value's batch follows the image's (a real export), when it is compiled for batch 1 at load (before
    # round 14 that refusal sent it to the dynamic graph, which failed each image alone: exit 1, not 2).
    path = crafted_msda_model(tmp_path / f"{name}.onnx", *CRAFTED[name], batch=batch)
    with pytest.raises(ModelLoadError, match=r"its MSDeformAttn node is invalid \(MSDeformAttn: level 0 .* does "
                                             r"not fit in value's S"):
        Calibrator(path, threads=1, engine="openvino")
    good = crafted_msda_model(tmp_path / "good.onnx", [(4, 4)], [0], 16)
    assert Calibrator(good, threads=1, engine="openvino").calibrate(files["rocket"]).raw["msda_out"].shape == (8, 1)


def test_what_the_api_is_given_instead_of_an_image_is_named(tmp_path):
    class Where(os.PathLike):
        def __fspath__(self):
            return str(tmp_path / "p.png")

    gray = photo("rocket")[:, :, 1]
    assert cv2.imwrite(str(tmp_path / "p.png"), gray)
    assert load_bgr(Where()).shape == gray.shape + (3,)                  # any os.PathLike is a path
    assert np.array_equal(load_bgr(gray[:, :, None]), load_bgr(gray))    # [H, W, 1] is gray
    for given, cause in ((str(tmp_path / "p.png").encode(), "the image is given as bytes: pass a path as str or Path"),
                         (None, "the image is None; pass a path or a uint8 BGR array"),
                         (tmp_path, f"{tmp_path}: a folder, not an image file; check the path"),
                         (tmp_path / ("x" * 300 + ".jpg"), r"x\.jpg: (cannot read it \(File name too long\)|no such file)")):
        with pytest.raises(ImageReadError, match=cause if "(" in cause else re.escape(cause)):
            load_bgr(given)


def test_running_out_of_memory_on_one_input_loses_no_other_result():
    # A zero-stride view of 2.7 GB: OpenCV's binding segfaulted copying it under a memory limit; the copy is
    # ours now, and running out of memory is that input's InputTooLargeError, in the classical calibrator too.
    code = """
import resource
import numpy as np
from runtime.classical.calibrator import ClassicalCalibrator
from tests.support.photos import photo
good = photo("rocket")
cal = ClassicalCalibrator()
cal.calibrate(good)
vm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmSize:")) * 1024
resource.setrlimit(resource.RLIMIT_AS, (vm + 800_000_000, vm + 800_000_000))
huge = np.broadcast_to(good[:1, :1], (30000, 30000, 3))
out = cal.calibrate_batch([huge, good], errors="return")
print(type(out[0]).__name__, "|", out[0], "|", type(out[1]).__name__, round(out[1].vfov, 6) == round(cal.calibrate(good).vfov, 6))
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
                         env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split(" | ") == ["InputTooLargeError", "out of memory while calibrating this image; downscale "
                                       "it or lower the pixel limit (max_pixels / --max-pixels)",
                                       "ClassicalCalibration True\n"]


def test_images_of_more_than_8_bits_use_the_range_their_data_fill(tmp_path):
    # IMREAD_COLOR drops a 16-bit image's low byte: 12-bit data stored in 16 bits decoded to a maximum
    # of 15 and gave no segments. A full-range one decodes exactly as before; floats span their range.
    rocket = photo("rocket")
    gray = cv2.cvtColor(rocket, cv2.COLOR_BGR2GRAY)
    cv2.imwrite(str(tmp_path / "full.png"), gray.astype(np.uint16) * 257)
    cv2.imwrite(str(tmp_path / "twelve.png"), gray.astype(np.uint16) * 16)
    cv2.imwrite(str(tmp_path / "unit.pfm"), rocket.astype(np.float32) / 255)
    before = cv2.imdecode(np.fromfile(tmp_path / "full.png", np.uint8), cv2.IMREAD_COLOR)
    assert np.array_equal(load_bgr(tmp_path / "full.png"), before)
    assert np.array_equal(load_bgr(tmp_path / "twelve.png")[:, :, 0], gray)
    assert np.abs(load_bgr(tmp_path / "unit.pfm").astype(int) - rocket).max() <= 1
    assert cv2.imdecode(np.fromfile(tmp_path / "twelve.png", np.uint8), cv2.IMREAD_COLOR).max() == 15
    nan = np.full((20, 30, 3), np.nan, np.float32)
    cv2.imwrite(str(tmp_path / "nan.pfm"), nan)
    with pytest.raises(ImageReadError, match="nan.pfm: the image holds NaN or infinite values"):
        load_bgr(tmp_path / "nan.pfm")



_JP2 = b"\x00\x00\x00\x0cjP  \r\n\x87\n"


def _animated_avif_declaring(tmp_path, width: int, height: int) -> Path:
    """An animated AVIF (cv2.imwritemulti: meta and moov) whose track header and AV1 sample entry say
    ``width`` × ``height`` while its ispe keeps the frames' 96×64 (libavif sizes a sequence by its track)."""
    path = tmp_path / "seq.avif"
    assert cv2.imwritemulti(str(path), [np.full((64, 96, 3), 40 * i, np.uint8) for i in range(3)])
    d = bytearray(path.read_bytes())
    i = d.find(b"tkhd")
    at = i + 8 + (32 if d[i + 4] == 1 else 20) + 16 + 36
    d[at:at + 8] = struct.pack(">II", width << 16, height << 16)
    j = d.find(b"av01", d.find(b"stsd"))
    d[j + 28:j + 32] = struct.pack(">HH", width, height)
    path.write_bytes(bytes(d))
    return path


def _bigtiff(width: int, height: int) -> bytes:
    """A BigTIFF (64-bit offsets, 20-byte IFD entries) of ``width`` × ``height`` 8-bit gray pixels."""
    entries = [(256, 3, width), (257, 3, height), (258, 3, 8), (259, 3, 1), (262, 3, 1), (273, 16, 0),
               (277, 3, 1), (278, 3, height), (279, 16, width * height)]
    data_at = 16 + 8 + 20 * len(entries) + 8
    ifd = struct.pack("<Q", len(entries))
    for tag, kind, value in entries:
        value = data_at if tag == 273 else value
        ifd += struct.pack("<HHQ", tag, kind, 1) + (struct.pack("<H", value) + bytes(6) if kind == 3 else
                                                      struct.pack("<Q", value))
    return b"II+\x00" + struct.pack("<HHQ", 8, 0, 16) + ifd + bytes(8) + bytes(range(256)) * (width * height // 256)


def test_the_other_formats_cannot_hide_a_size_from_the_probe(tmp_path):
    # Each file is decoded by OpenCV at the size on the right; the probe must read at least that.
    cases = {
        "zeros.pam": (b"P7\nWIDTH 0000000000004000\nHEIGHT 0000000000004000\nDEPTH 3\nMAXVAL 255\nENDHDR\n",
                      (4000, 4000)),
        "token.pfm": (b"Pf\n2500x1 2500\n-1.0\n", (2500, 2500)),          # OpenCV's atoi reads 2500x1 as 2500
        # OpenCV takes any whitespace before a PAM value and skips comments; it reads 2048 bytes of a
        # PFM token and the rest as the next number.
        "vtab.pam": (b"P7\n# WIDTH 1\n# HEIGHT 1\nWIDTH\x0b3000\nHEIGHT\x0c3000\nDEPTH 3\nMAXVAL 255\nENDHDR\n",
                     (3000, 3000)),
        "comment.pam": (b"P7\n# WIDTH 1 HEIGHT 1 ENDHDR\nWIDTH 3000\nHEIGHT 3000\nDEPTH 3\nMAXVAL 255\nENDHDR\n",
                        (3000, 3000)),
        "long.pfm": (b"Pf\n3000" + b"x" * 2044 + b"3000 1\n-1.0\n", (3000, 3000)),
    }
    for name, (header, size) in cases.items():
        assert declared_size(header) == size, name
        (tmp_path / name).write_bytes(header + bytes(64))
        with pytest.raises(InputTooLargeError, match=f"{name}: the image is {size[0]}x{size[1]}"):
            load_bgr(tmp_path / name, max_pixels=1_000_000)
    # libtiff keeps the first of a repeated tag: the probe takes the largest, and a size in a type it does
    # not read (here FLOAT) makes the file refused rather than read small.
    def tiff(entries):
        ifd = struct.pack("<H", len(entries)) + b"".join(struct.pack("<HHII", *e) for e in entries) + bytes(4)
        return b"II*\x00" + struct.pack("<I", 8) + ifd
    assert declared_size(tiff([(256, 4, 1, 3000), (256, 4, 1, 1), (257, 4, 1, 3000)])) == (3000, 3000)
    assert declared_size(tiff([(256, 9, 1, 3000), (257, 4, 1, 3000)])) == (3000, 3000)      # SLONG
    assert declared_size(tiff([(256, 11, 1, 3000), (257, 4, 1, 3000)])) is None
    # An AVIF's decoded size is its AV1 stream's, which its boxes need not match (an animated one sized by
    # its track decoded to 8000x8000 from 1 KB under 1 MP; a 1x1 ispe let dav1d allocate 219 MiB): refused
    # under a limit, decoded without one.
    seq = _animated_avif_declaring(tmp_path, 8000, 8000)
    with pytest.raises(ImageReadError, match="seq.avif: an AVIF, whose decoded size is set inside its AV1 stream"):
        load_bgr(seq)
    assert cv2.imwrite(str(tmp_path / "a.avif"), np.full((64, 96, 3), 90, np.uint8))
    assert load_bgr(tmp_path / "a.avif", max_pixels=None).shape == (64, 96, 3)
    # A JPEG 2000 of more components than an image has: OpenJPEG would hold each at full size.
    j2k = b"\xff\x4f\xff\x51\x00\x2f\x00\x00" + struct.pack(">IIIIIIIIH", 100, 100, 0, 0, 100, 100, 0, 0, 16384)
    assert declared_size(j2k) is None
    # A nest of empty boxes is given up early, whatever the file's length.
    nest = _JP2 + struct.pack(">I4s", 8, b"free") * 500_000
    with pytest.raises(ImageReadError, match=r"not a readable image \(its header is not that of"):
        decode_image(np.frombuffer(nest, np.uint8), "nest.jp2")
    # A PAM header of repeated names is read in linear time (it took seconds per 64 KiB).
    slow = b"P7\n" + b"WIDTH" * 13000 + b"\nENDHDR\n"
    start = time.perf_counter()
    assert declared_size(slow) is None and time.perf_counter() - start < 0.5


def test_bigtiff_and_gray_pfm_decode_as_before(tmp_path):
    # BigTIFF is read by the probe (it was refused under any limit once unknown sizes were), and a gray
    # PFM, which OpenCV decodes to one channel even for IMREAD_COLOR, becomes BGR like every image.
    big = _bigtiff(32, 16)
    assert declared_size(big) == (32, 16) and decode_image(np.frombuffer(big, np.uint8), "b.tif").shape == (16, 32, 3)
    assert cv2.imwrite(str(tmp_path / "g.pfm"), np.random.default_rng(0).random((20, 30), np.float32))
    assert load_bgr(tmp_path / "g.pfm").shape == (20, 30, 3)


def test_polyglots_and_palettes_cannot_slip_past_the_probe(tmp_path):
    # A PAM field name followed by NUL is that field to OpenCV (strncmp): it must not leave a comment's 1x1.
    pam = b"P7\n# WIDTH 1 HEIGHT 1\nWIDTH\x00 2000\nHEIGHT\x00 2000\nDEPTH 3\nMAXVAL 255\nENDHDR\n"
    assert declared_size(pam) == (2000, 2000)
    # "ftyp" at bytes 4..8 is OpenCV's AVIF reader's, checked before its HDR, JPEG and TIFF readers: a
    # Radiance header in front (an ftyp box of 0x233F0000 bytes starts with "#?") must not vouch for it.
    polyglot = struct.pack(">I4s4s", 0x233F0000, b"ftyp", b"avif") + b"\n\n-Y 1 +X 1\n" + bytes(64)
    assert declared_size(polyglot) == (1, 1)
    with pytest.raises(ImageReadError, match="poly.hdr: an AVIF, whose decoded size is set inside its AV1 stream"):
        decode_image(np.frombuffer(polyglot, np.uint8), "poly.hdr")
    # A JP2 palette of 255 channels: OpenJPEG holds each at full size (485 MiB for 0.5 MP).
    siz = b"\xff\x4f\xff\x51\x00\x2f\x00\x00" + struct.pack(">IIIIIIIIH", 1000, 500, 0, 0, 1000, 500, 0, 0, 1)
    pclr = struct.pack(">I4sHB", 11, b"pclr", 2, 255)
    ihdr = struct.pack(">I4sIIHBBBB", 22, b"ihdr", 500, 1000, 1, 7, 7, 0, 0)
    jp2 = _JP2 + struct.pack(">I4s", 8 + len(ihdr) + len(pclr), b"jp2h") + ihdr + pclr + struct.pack(">I4s", 0, b"jp2c") + siz
    assert declared_size(jp2) is None
    assert declared_size(jp2.replace(pclr, struct.pack(">I4sHB", 11, b"pclr", 2, 3))) == (1000, 500)


# --------------------------------------------------------------------------- model files (round 16 review)

@pytest.mark.parametrize("case", ["ir_named_onnx", "text"])
def test_openvino_reads_only_onnx(case, files, tmp_path):
    # Core.read_model tries every reader OpenVINO has: an IR saved as m.onnx ran, reading the m.bin beside it
    # (a FIFO hung it; a link read a file outside the folder), and a text file went through TensorFlow's parser.
    import openvino as ov

    path = tmp_path / "m.onnx"
    if case == "ir_named_onnx":
        ov.save_model(ov.Core().read_model(str(toy_model(tmp_path / "toy.onnx", "ctrlc"))), str(tmp_path / "ir.xml"))
        (tmp_path / "ir.xml").rename(path)
        (tmp_path / "ir.bin").rename(tmp_path / "m.bin")
    else:
        path.write_text('node { name: "x" op: "Const" }\n')
    with pytest.raises(ModelLoadError, match="OpenVINO cannot read .*m.onnx: it is not an ONNX model"):
        Calibrator(path, threads=1, engine="openvino")
    res = cli(["calibrate", files["rocket"], "--model", path])       # auto: onnxruntime refuses it too
    assert res.returncode == 2 and "onnxruntime cannot load" in res.stderr
    assert "tensorflow" not in res.stderr.lower() and len(stderr_lines(res)) == 1


def _model_bytes_with(path: Path, extra_output: str, value: np.ndarray | None = None, batch: int | None = None) -> bytes:
    """The toy CTRL-C model (``batch``: fixed) with one more graph output: an Identity of pred_zvp, or ``value``
    as a constant."""
    model = onnx.load(str(toy_model(path, "ctrlc", batch=batch)))
    if value is None:
        model.graph.node.append(helper.make_node("Identity", ["pred_zvp"], [extra_output]))
    else:
        model.graph.node.append(helper.make_node("Constant", [], [extra_output], value=numpy_helper.from_array(value)))
    model.graph.output.append(helper.make_tensor_value_info(extra_output, onnx.TensorProto.FLOAT, None))
    return model.SerializeToString()


@pytest.mark.parametrize("engine", ["onnxruntime", "openvino"])
def test_a_graph_name_that_is_not_utf8_is_a_model_error(engine, files, tmp_path):
    # Each engine decodes names as they are read: a UnicodeDecodeError reached the user as a traceback.
    path = tmp_path / "m.onnx"
    path.write_bytes(_model_bytes_with(tmp_path / "toy.onnx", "extraQ").replace(b"extraQ", b"extra\xff"))
    with pytest.raises(ModelLoadError, match="names an input or output in text that is not UTF-8"):
        Calibrator(path, threads=1, engine=engine)


@pytest.mark.parametrize("engine", ["onnxruntime", "openvino"])
@pytest.mark.parametrize("value", [np.array(1.0, np.float32), np.ones(1, np.float32)], ids=["scalar", "one_row"])
def test_an_output_that_is_not_batched_is_a_model_error(engine, value, files, tmp_path):
    # raw keeps each input's row of every output: a scalar raised IndexError per image (a traceback), and a
    # [1] output at batch 2 an IndexError for the second image.
    path = tmp_path / "m.onnx"
    path.write_bytes(_model_bytes_with(tmp_path / "toy.onnx", "extra", value))
    cal = Calibrator(path, threads=1, engine=engine)
    with pytest.raises(ModelRunError, match=r"output 'extra' is \[(1)?\], not one row per input of the batch of 2"):
        cal.calibrate_batch([files["rocket"], files["rocket"]], errors="return")
    # A graph with a fixed batch: each padded chunk is checked before its rows are sliced off (a scalar
    # raised IndexError there, before the check).
    fixed = tmp_path / "fixed.onnx"
    fixed.write_bytes(_model_bytes_with(tmp_path / "toy2.onnx", "extra", value, batch=2))
    with pytest.raises(ModelRunError, match=r"output 'extra' is \[(1)?\], not one row per input of the batch of 2"):
        Calibrator(fixed, threads=1, engine=engine).calibrate(files["rocket"])


def test_nan_line_logits_fail_that_input_not_the_json(files, tmp_path):
    # NaN compared false: every line came out horizontal, and --json --include-lines printed NaN scores.
    model = onnx.load(str(toy_model(tmp_path / "toy.onnx", "ctrlc")))
    for node in model.graph.node:
        if node.output[0] == "pred_vline_logits":
            node.output[0] = "v_ok"
    model.graph.node.extend([
        helper.make_node("Constant", [], ["nan"], value=numpy_helper.from_array(np.array(np.nan, np.float32))),
        helper.make_node("Mul", ["v_ok", "nan"], ["pred_vline_logits"])])
    onnx.save(model, str(tmp_path / "m.onnx"))
    res = cli(["calibrate", files["rocket"], "--model", tmp_path / "m.onnx", "--json", "--include-lines"])
    assert res.returncode == 1 and "line logits for this input hold NaN" in res.stderr
    assert "NaN" not in res.stdout and "score" not in res.stdout       # no row for it, rather than a wrong one


@pytest.mark.parametrize("engine", ["onnxruntime", "openvino"])
def test_inputs_whose_batch_axes_differ_are_refused_at_load(engine, tmp_path):
    # onnxruntime refused such a graph at the first image, OpenVINO ran it with its batch rewritten.
    model = onnx.load(str(toy_model(tmp_path / "toy.onnx", "ctrlc")))
    lines = next(i for i in model.graph.input if i.name == "lines")
    lines.type.tensor_type.shape.dim[0].ClearField("dim_param")
    lines.type.tensor_type.shape.dim[0].dim_value = 2
    onnx.save(model, str(tmp_path / "m.onnx"))
    with pytest.raises(ModelLoadError, match=r"its inputs' batch axes differ \(image: dynamic, lines: 2"):
        Calibrator(tmp_path / "m.onnx", threads=1, engine=engine)


def test_the_metadata_walk_reads_a_bounded_number_of_fields(tmp_path):
    # 10 M repeated one-byte fields in front of a valid model took 18 s to walk (onnxruntime opens it in 0.1 s).
    good = toy_model(tmp_path / "toy.onnx", "ctrlc").read_bytes()
    (tmp_path / "m.onnx").write_bytes(b"\x08\x0a" * 200_000 + good)
    start = time.perf_counter()
    with pytest.raises(ModelMetadataError, match="more than 65536 top-level protobuf fields"):
        read_metadata_props(tmp_path / "m.onnx")
    assert time.perf_counter() - start < 5
    assert read_metadata_props(tmp_path / "toy.onnx")            # an export's few fields are read as before


@pytest.mark.parametrize("engine", ["onnxruntime", "openvino", "auto"])
def test_a_model_path_that_is_no_file_says_what_it_is(engine, tmp_path):
    # auto read the file's metadata to choose (a FIFO blocked it forever) before an engine said what it is.
    os.mkfifo(tmp_path / "fifo.onnx")
    (tmp_path / "folder.onnx").mkdir()
    for name, why in (("missing.onnx", "model file not found"), ("folder.onnx", "is a folder, not a model file"),
                      ("fifo.onnx", r"is not a regular file \(a FIFO, device or socket\)")):
        with pytest.raises(ModelLoadError, match=why):
            Calibrator(tmp_path / name, threads=1, engine=engine)


def test_a_session_that_fails_to_build_prints_nothing_on_stdout(files, tmp_path):
    # A node whose op type is not UTF-8 fails session creation with a RuntimeError; onnxruntime's Python layer
    # then retried on its fallback providers (the same CPU) and printed an "EP Error" banner on stdout, into
    # the --json output.
    model = onnx.load(str(toy_model(tmp_path / "toy.onnx", "ctrlc")))
    model.graph.node.append(helper.make_node("ZzzOp", ["pred_zvp"], ["zz"]))
    model.graph.output.append(helper.make_tensor_value_info("zz", onnx.TensorProto.FLOAT, None))
    (tmp_path / "m.onnx").write_bytes(model.SerializeToString().replace(b"ZzzOp", b"Zzz\xffp"))
    res = cli(["calibrate", files["rocket"], "--model", tmp_path / "m.onnx", "--engine", "onnxruntime", "--json"])
    assert res.returncode == 2 and "onnxruntime cannot load" in res.stderr
    assert res.stdout == "" and "EP Error" not in res.stderr
