"""A photo's EXIF focal: the reader (``runtime.pipeline.exif``), the classical calibrator's prior, the CLI and eval."""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import struct
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

from runtime.classical.calibrator import EXIF_FOCAL_SIGMA, ClassicalCalibrator
from runtime.cli.main import main
from runtime.collection.worker import CalibratorWorker
from runtime.errors import InvalidOptionError
from runtime.pipeline.exif import (FRAME_35MM_DIAGONAL, MAX_CHUNKS, ExifError, ExifFocal, exif_reading,
                                   read_exif_focal)

from tests.support.manhattan import BLANK, manhattan_frame, project_segments
from tests.support.photos import photo

W, H = 640, 480
FAR = 1 << 18                                         # beyond the head of a file a reader might take
FOCAL_35, FOCAL_MM, PLANE_X, PLANE_UNIT, PIXEL_X, PIXEL_Y = 0xA405, 0x920A, 0xA20E, 0xA210, 0xA002, 0xA003


def pil_exif(**tags: float) -> Image.Exif:
    """An EXIF block written by Pillow (its own writer, not ours) with these Exif-IFD tags."""
    names = {"f35": FOCAL_35, "focal": FOCAL_MM, "plane": PLANE_X, "unit": PLANE_UNIT, "px": PIXEL_X, "py": PIXEL_Y,
             "zoom": 0xA404}
    exif = Image.Exif()
    exif[0x010F] = "sofi-edge test"                   # Make, so that IFD0 holds more than the pointer
    ifd = exif.get_ifd(0x8769)
    for key, value in tags.items():
        ifd[names[key]] = value
    return exif


def encoded(image: np.ndarray, fmt: str, exif: Image.Exif | bytes) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(cv2.cvtColor(image, cv2.COLOR_BGR2RGB)).save(buf, fmt, exif=exif)
    return buf.getvalue()


def tiff_block(end: str, entries: list[tuple[int, int, int, bytes]], exif_offset: int | None = None) -> bytes:
    """A hand-built EXIF block (TIFF byte order ``end``): IFD0 with the ExifIFD pointer, then the Exif IFD
    whose ``(tag, type, count, inline value)`` entries are given."""
    head = (b"II*\x00" if end == "<" else b"MM\x00*") + struct.pack(end + "I", 8)
    ifd0 = struct.pack(end + "H", 1) + struct.pack(end + "HHI", 0x8769, 4, 1) \
        + struct.pack(end + "I", 26 if exif_offset is None else exif_offset) + struct.pack(end + "I", 0)
    exif = struct.pack(end + "H", len(entries)) + b"".join(
        struct.pack(end + "HHI", tag, kind, count) + value.ljust(4, b"\x00") for tag, kind, count, value in entries)
    return head + ifd0 + exif + struct.pack(end + "I", 0)


def with_app1(jpeg: bytes, block: bytes) -> bytes:
    """``jpeg`` with ``block`` as an APP1 ``Exif`` segment right after its start (the pixels untouched)."""
    body = b"Exif\x00\x00" + block
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body + jpeg[2:]


def jpeg_with_app1(block: bytes) -> bytes:
    """A small real JPEG with ``block`` as its APP1 ``Exif`` segment."""
    ok, jpg = cv2.imencode(".jpg", np.full((48, 64, 3), 128, np.uint8))
    return with_app1(jpg.tobytes(), block)


# --------------------------------------------------------------------------- the reader

@pytest.mark.parametrize("fmt", ["JPEG", "PNG", "WEBP", "TIFF"])
def test_the_35mm_focal_is_read_from_jpeg_png_webp_and_tiff_as_pillow_writes_them(fmt):
    data = encoded(photo("brick")[:240, :320], fmt, pil_exif(f35=28, px=320, py=240).tobytes())
    exif = read_exif_focal(data)
    assert exif == ExifFocal(focal_35mm=28.0, pixel_size=(320, 240))
    focal, how = exif.focal_px(320, 240)
    assert focal == pytest.approx(28.0 * 400.0 / FRAME_35MM_DIAGONAL, rel=1e-12)     # the diagonals' ratio
    assert how == "EXIF FocalLengthIn35mmFilm 28 mm"
    # A resized copy keeps the 35 mm equivalent: the focal scales with the image; one turned by its
    # Orientation tag is the same (without the tag, the inverse aspect is a crop).
    assert exif.focal_px(160, 120)[0] == pytest.approx(focal / 2, rel=1e-12)
    assert dataclasses.replace(exif, orientation=8).focal_px(240, 320)[0] == pytest.approx(focal, rel=1e-12)
    assert exif.focal_px(240, 320)[0] is None


def test_the_focal_and_the_sensor_density_give_the_focal_at_the_recorded_size():
    # A compact's fields: 5.8 mm at 3000 px per inch on a 1024×768 image → 5.8·3000/25.4 px there.
    exif = read_exif_focal(encoded(BLANK[:96, :128], "JPEG", pil_exif(focal=5.8, plane=3000.0, unit=2, px=1024,
                                                                        py=768)))
    assert exif.focal_mm == pytest.approx(5.8) and exif.plane_px_per_mm == pytest.approx(3000 / 25.4)
    at_recorded = 5.8 * 3000 / 25.4
    assert exif.focal_px(1024, 768)[0] == pytest.approx(at_recorded, rel=1e-12)
    assert exif.focal_px(640, 480)[0] == pytest.approx(at_recorded * 640 / 1024, rel=1e-12)
    centimetres = read_exif_focal(encoded(BLANK[:96, :128], "JPEG", pil_exif(focal=5.8, plane=1200.0, unit=3,
                                                                             px=1024, py=768)))
    assert centimetres.focal_px(1024, 768)[0] == pytest.approx(5.8 * 120.0, rel=1e-12)
    # Turned by its Orientation tag, the decoded image is 768×1024 and its focal the same.
    turned = ExifFocal(focal_mm=5.8, plane_px_per_mm=3000 / 25.4, pixel_size=(1024, 768), orientation=6)
    assert turned.focal_px(768, 1024)[0] == pytest.approx(at_recorded, rel=1e-12)
    # A digital zoom: whether the density counts the zoomed pixels is not settled, so no prior.
    zoomed = read_exif_focal(encoded(BLANK[:96, :128], "JPEG", pil_exif(focal=5.8, plane=3000.0, unit=2, px=1024,
                                                                        py=768, zoom=2.0)))
    assert zoomed.digital_zoom == 2.0
    assert zoomed.focal_px(1024, 768) == (None, "EXIF DigitalZoomRatio 2: the sensor density may or may not "
                                                "include it")
    # Without the recorded size the density's scale is unknown: no focal.
    bare = read_exif_focal(encoded(BLANK[:96, :128], "JPEG", pil_exif(focal=5.8, plane=3000.0)))
    assert bare.focal_px(640, 480) == (None, "EXIF holds no focal (FocalLengthIn35mmFilm, or FocalLength with "
                                             "FocalPlaneXResolution)")


def test_a_cropped_photo_gives_no_focal_and_says_why():
    exif = ExifFocal(focal_35mm=26.0, pixel_size=(4032, 3024))
    assert exif.focal_px(4032, 3024)[0] == pytest.approx(26.0 * 5040 / FRAME_35MM_DIAGONAL)
    focal, why = exif.focal_px(3000, 3000)
    assert focal is None and why == ("EXIF records a 4032x3024 image and this one is 3000x3000: cropped, so its "
                                     "focal is not the recorded one")
    # A portrait crop of a landscape photo (the inverse aspect) is a crop too, unless the Orientation tag
    # turned it: then it is the photo itself.
    assert ExifFocal(focal_35mm=26.0, pixel_size=(4000, 3000)).focal_px(2250, 3000)[0] is None
    turned = ExifFocal(focal_35mm=26.0, pixel_size=(4000, 3000), orientation=6).focal_px(3000, 4000)
    assert turned == (pytest.approx(26.0 * 5000 / FRAME_35MM_DIAGONAL), "EXIF FocalLengthIn35mmFilm 26 mm")
    assert ExifFocal(focal_35mm=26.0, pixel_size=(4000, 3000), orientation=3).focal_px(3000, 4000)[0] is None


@pytest.mark.parametrize("fields, cause", [({"pixel_size": (0, 10)}, "pixel_size must be two integers"),
                                           ({"focal_35mm": 10**400}, "focal_35mm must be a finite number > 0"),
                                           ({"focal_mm": float("inf")}, "focal_mm must be a finite number > 0"),
                                           ({"plane_px_per_mm": -1.0}, "plane_px_per_mm must be"),
                                           ({"orientation": 6.0}, "orientation must be an integer"),
                                           ({"focal_35mm": True}, "focal_35mm must be a finite number > 0"),
                                           ({"orientation": True}, "orientation must be an integer"),
                                           ({"pixel_size": (True, True)}, "pixel_size must be two integers")])
def test_a_caller_built_reading_with_impossible_values_is_refused(fields, cause):
    with pytest.raises(InvalidOptionError, match=cause):
        ExifFocal(**fields)
    assert ExifFocal(focal_35mm=26.0).focal_px(0, 0) == (None, "a 0x0 image has no focal")


@pytest.mark.parametrize("end", ["<", ">"])
def test_both_byte_orders_and_every_numeric_type_are_read(end):
    entries = [(FOCAL_35, 3, 1, struct.pack(end + "H", 35)),              # SHORT, inline
               (PIXEL_X, 4, 1, struct.pack(end + "I", 4000)),             # LONG
               (PIXEL_Y, 3, 1, struct.pack(end + "H", 3000))]
    exif = read_exif_focal(jpeg_with_app1(tiff_block(end, entries)))
    assert exif == ExifFocal(focal_35mm=35.0, pixel_size=(4000, 3000))


def test_an_ifd_pointer_png_chunk_with_the_jpeg_prefix_and_a_large_webp_are_read(tmp_path):
    # The ExifIFD pointer may be written with TIFF type 13 (IFD) instead of LONG.
    entries = [(FOCAL_35, 3, 1, struct.pack("<H", 50))]
    block = bytearray(tiff_block("<", entries))
    block[12:14] = struct.pack("<H", 13)
    assert read_exif_focal(jpeg_with_app1(bytes(block))) == ExifFocal(focal_35mm=50.0)
    # A PNG eXIf chunk that starts with JPEG's "Exif\0\0" (some writers do).
    ok, png = cv2.imencode(".png", BLANK[:16, :16])
    body = b"Exif\x00\x00" + tiff_block("<", entries)
    chunk = struct.pack(">I4s", len(body), b"eXIf") + body + struct.pack(">I", 0)
    png = png.tobytes()
    assert read_exif_focal(png[:33] + chunk + png[33:]) == ExifFocal(focal_35mm=50.0)   # after IHDR (8 + 25)
    # A WebP's EXIF chunk follows the image data, beyond any head of the file: it is found by walking the chunks.
    noise = np.random.default_rng(0).integers(0, 256, (768, 1024, 3), np.uint8)
    data = encoded(noise, "WEBP", pil_exif(f35=24, px=1024, py=768))
    assert len(data) > FAR and data.rindex(b"EXIF") > FAR
    path = tmp_path / "large.webp"
    path.write_bytes(data)
    assert exif_reading(path) == ExifFocal(focal_35mm=24.0, pixel_size=(1024, 768)) == exif_reading(data)


def tiff_file(bgr: np.ndarray, lens: list[tuple[int, int, int, bytes]], exif_ifd: bool = True) -> bytes:
    """An uncompressed RGB TIFF laid out as libtiff writes it: the image data first, then IFD0 and the Exif
    IFD after it (so beyond a head of the file), the ``lens`` entries in the Exif IFD or, as TIFF/EP has
    them, in IFD0 itself."""
    h, w = bgr.shape[:2]
    pixels = np.ascontiguousarray(bgr[:, :, ::-1]).tobytes()
    ifd0_at = 8 + len(pixels)
    ifd0_at += ifd0_at & 1                            # IFDs start on a word boundary

    def ifd(entries: list[tuple[int, int, int, bytes]]) -> bytes:
        return struct.pack("<H", len(entries)) + b"".join(
            struct.pack("<HHI", tag, kind, count) + value.ljust(4, b"\x00") for tag, kind, count, value in
            sorted(entries)) + struct.pack("<I", 0)

    base = [(256, 4, 1, struct.pack("<I", w)), (257, 4, 1, struct.pack("<I", h)),
            (258, 3, 1, struct.pack("<H", 8)), (259, 3, 1, struct.pack("<H", 1)), (262, 3, 1, struct.pack("<H", 2)),
            (273, 4, 1, struct.pack("<I", 8)), (277, 3, 1, struct.pack("<H", 3)), (278, 4, 1, struct.pack("<I", h)),
            (279, 4, 1, struct.pack("<I", len(pixels)))]
    n0 = len(base) + (1 if exif_ifd else len(lens))
    exif_at = ifd0_at + 2 + 12 * n0 + 4
    first = ifd(base + [(0x8769, 4, 1, struct.pack("<I", exif_at))] if exif_ifd else base + lens)
    tail = ifd(lens) if exif_ifd else b""
    return b"II*\x00" + struct.pack("<I", ifd0_at) + pixels + bytes(ifd0_at - 8 - len(pixels)) + first + tail


def test_a_tiff_whose_ifds_follow_the_image_data_and_a_png_exif_after_it_are_read(tmp_path):
    bgr = cv2.resize(photo("coffee"), (400, 300))
    f35 = [(FOCAL_35, 3, 1, struct.pack("<H", 35))]
    data = tiff_file(bgr, f35)
    assert data.index(struct.pack("<HHI", FOCAL_35, 3, 1)) > FAR
    path = tmp_path / "libtiff.tif"
    path.write_bytes(data)
    np.testing.assert_array_equal(cv2.imread(str(path)), bgr)        # a TIFF that OpenCV reads as it is
    assert exif_reading(path) == ExifFocal(focal_35mm=35.0, pixel_size=(400, 300)) == read_exif_focal(data)
    cal = ClassicalCalibrator().calibrate(path)
    focal = 35 * 500 / FRAME_35MM_DIAGONAL
    assert cal.focal_source == "exif" and cal.exif == f"EXIF FocalLengthIn35mmFilm 35 mm: {focal:.1f} px, a prior of σ 0.1"

    class Where:                                   # any os.PathLike is a path, its EXIF read as a str's
        def __fspath__(self):
            return str(path)

    assert ClassicalCalibrator().calibrate(Where()).exif == cal.exif
    # TIFF/EP writes the lens tags in IFD0 itself, the sensor density under its own numbers (0x920E, 0x9210);
    # the recorded size is then the file's ImageWidth × ImageLength.
    tiff_ep = [(FOCAL_MM, 11, 1, struct.pack("<f", 5.8)), (0x920E, 11, 1, struct.pack("<f", 3000.0)),
               (0x9210, 3, 1, struct.pack("<H", 2))]
    ep = read_exif_focal(tiff_file(bgr, tiff_ep, exif_ifd=False))
    assert ep.pixel_size == (400, 300) and ep.plane_px_per_mm == pytest.approx(3000 / 25.4)
    assert ep.focal_px(400, 300) == (pytest.approx(5.8 * 3000 / 25.4, rel=1e-6),
                                     "EXIF FocalLength 5.8 mm at 118.11 px/mm")
    # A TIFF without either (as OpenCV writes one) has no EXIF, as a JPEG without APP1 has none.
    assert cv2.imwrite(str(tmp_path / "plain.tif"), bgr)
    assert exif_reading(tmp_path / "plain.tif") is None
    assert ClassicalCalibrator().calibrate(tmp_path / "plain.tif").exif == "none"
    # A TIFF file's own IFD that is malformed is named as the file's, not as an EXIF block's.
    cut = tiff_file(bgr, f35)
    ifd0 = struct.unpack("<I", cut[4:8])[0]
    reading = exif_reading(cut[:ifd0 + 2] + bytes(4))         # cut after IFD0's entry count
    assert isinstance(reading, ExifError)
    assert str(reading).startswith("the TIFF file's IFD0 declares") and "more than its" in str(reading)
    # A PNG's eXIf chunk after the image data (the PNG specifications have put it before, and after).
    ok, png = cv2.imencode(".png", bgr)
    png = png.tobytes()
    body = tiff_block("<", f35)
    chunk = struct.pack(">I4s", len(body), b"eXIf") + body + struct.pack(">I", zlib.crc32(b"eXIf" + body))
    late = png[:-12] + chunk + png[-12:]                                 # before IEND (12 bytes)
    (tmp_path / "late.png").write_bytes(late)
    assert exif_reading(tmp_path / "late.png") == ExifFocal(focal_35mm=35.0) == read_exif_focal(late)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "late.png")), bgr)


def test_a_file_is_read_where_its_exif_lies_and_one_that_shrinks_meanwhile_is_an_exif_error(tmp_path):
    from runtime.pipeline.exif import _Bytes, _read

    class Counting(io.FileIO):
        """A file that counts the bytes read from it."""
        read_bytes = 0

        def read(self, n=-1):
            out = super().read(n)
            Counting.read_bytes += len(out)
            return out

    noise = np.random.default_rng(1).integers(0, 256, (600, 800, 3), np.uint8)
    f35 = [(FOCAL_35, 3, 1, struct.pack("<H", 35))]
    ok, png = cv2.imencode(".png", noise)
    body = tiff_block("<", f35)
    late = png.tobytes()[:-12] + struct.pack(">I4s", len(body), b"eXIf") + body + struct.pack(">I", 0) \
        + png.tobytes()[-12:]
    # A JPEG whose APP1 follows 300 KB of other metadata segments and a few stray bytes (libjpeg skips those,
    # as this reader does): found beyond any head, reading the segments' heads only.
    ok, jpg = cv2.imencode(".jpg", noise)
    pads = b"".join(b"\xff\xed" + struct.pack(">H", 60002) + bytes(60000) for _ in range(5))
    app1 = b"\xff\xe1" + struct.pack(">H", len(body) + 8) + b"Exif\x00\x00" + body
    stray = jpg.tobytes()[:2] + pads + b"\x00\x17\xff\xe1\x00\x00" + app1 + jpg.tobytes()[2:]   # and an empty APP1
    assert stray.index(app1) > FAR and np.array_equal(cv2.imdecode(np.frombuffer(stray, np.uint8), 1),
                                                       cv2.imdecode(jpg, 1))
    for name, data in (("webp", encoded(noise, "WEBP", pil_exif(f35=35).tobytes())), ("tif", tiff_file(noise, f35)),
                       ("png", late), ("jpg", stray)):
        path = tmp_path / f"big.{name}"
        path.write_bytes(data)
        Counting.read_bytes = 0
        with Counting(path) as fh:
            assert _read(_Bytes(fh)).focal_35mm == 35.0
        # The chunk headers and the IFDs only: a PNG's headers are 8 bytes per chunk (OpenCV writes
        # 8 KiB chunks), a WebP's, a TIFF's and a JPEG's a few dozen bytes in all.
        bound = 12 * len(data) // 8192 + 400 if name == "png" else 400
        assert Counting.read_bytes < bound, (name, Counting.read_bytes, len(data))
    # A file cut after its size was taken: the read that comes short says so.
    path = tmp_path / "big.tif"
    with open(path, "rb", buffering=0) as fh:
        view = _Bytes(fh)
        with open(path, "r+b") as cut:
            cut.truncate(1000)
        with pytest.raises(ExifError, match=r"the file ended before byte \d+ while its EXIF was read \(it changed meanwhile\)"):
            _read(view)


def test_no_exif_block_is_none_and_unknown_values_are_absent():
    ok, jpg = cv2.imencode(".jpg", BLANK[:32, :32])
    assert read_exif_focal(jpg.tobytes()) is None
    ok, png = cv2.imencode(".png", BLANK[:32, :32])
    assert read_exif_focal(png.tobytes()) is None and read_exif_focal(b"GIF89a") is None
    # A PNG of more chunks than are walked says so, not "none".
    many = png.tobytes()[:33] + (struct.pack(">I4s", 0, b"tEXt") + bytes(4)) * MAX_CHUNKS + png.tobytes()[33:]
    with pytest.raises(ExifError, match=f"more than {MAX_CHUNKS} chunks before its EXIF or its end"):
        read_exif_focal(many)
    # EXIF writes 0 (or 0/0) for an unknown focal: absent, not an error.
    zero = [(FOCAL_35, 3, 1, struct.pack("<H", 0))]
    assert read_exif_focal(jpeg_with_app1(tiff_block("<", zero))) == ExifFocal()


@pytest.mark.parametrize("data, cause", [
    (jpeg_with_app1(b"XX*\x00" + bytes(20)), r"starts with b'XX\*\\x00', not a TIFF header"),
    (jpeg_with_app1(tiff_block("<", [], exif_offset=4000)),
     "the EXIF block's Exif IFD offset 4000 lies outside its 32 bytes"),
    (jpeg_with_app1(b"II*\x00" + struct.pack("<IH", 8, 60000) + bytes(30)), "IFD0 declares 60000 entries"),
    (jpeg_with_app1(tiff_block("<", [(FOCAL_MM, 5, 1, struct.pack("<I", 10**6))])),
     r"tag 0x920A points at bytes 1000000–1000008, beyond its 44"),
    (jpeg_with_app1(tiff_block("<", []))[:40], "the JPEG's EXIF segment declares 40 bytes and is cut short"),
    (b"\xff\xd8" + b"\xff\x01" * 70000 + jpeg_with_app1(tiff_block("<", []))[2:],
     "the JPEG has more than 65536 markers before the image data"),
])
def test_a_malformed_block_is_an_exif_error_naming_its_cause(data, cause):
    with pytest.raises(ExifError, match=cause):
        read_exif_focal(data)
    reading = exif_reading(data)                      # as a value: the photo is still calibrated
    assert isinstance(reading, ExifError)


# --------------------------------------------------------------------------- the calibrator's prior

def test_an_exif_focal_is_the_same_prior_as_a_given_focal_of_sigma_0_1():
    # A level camera down a street: the segments do not fix the focal, so the blind result has the default
    # FoV; with the EXIF focal it is that focal, exactly as focal_px= with focal_sigma=0.1 gives it.
    segs = project_segments(manhattan_frame(0.0, 0.0, 0.0), 700.0, W, H, per_direction=40, seed=7)
    exif = ExifFocal(focal_35mm=40.0)
    focal = 40.0 * 800.0 / FRAME_35MM_DIAGONAL
    cal = ClassicalCalibrator().calibrate(BLANK, segs, exif=exif)
    prior = ClassicalCalibrator(focal_px=focal, focal_sigma=EXIF_FOCAL_SIGMA).calibrate(BLANK, segs)
    assert cal.focal_source == "exif" and cal.status == "ok" and prior.focal_source == "prior"
    assert cal.focal_px == pytest.approx(focal, rel=1e-12) == prior.focal_px
    np.testing.assert_array_equal(cal.horizon, prior.horizon)
    np.testing.assert_array_equal(cal.up, prior.up)
    assert cal.confidence == prior.confidence
    assert cal.exif == f"EXIF FocalLengthIn35mmFilm 40 mm: {focal:.1f} px, a prior of σ 0.1"
    assert cal.to_dict()["quality"]["exif"] == cal.exif and cal.to_dict()["quality"]["focal_source"] == "exif"
    # An array with no reading has none read; off, or a focal given by the caller: the EXIF is not consulted.
    assert ClassicalCalibrator().calibrate(BLANK, segs).exif == ""
    off = ClassicalCalibrator(exif=False).calibrate(BLANK, segs, exif=exif)
    assert off.focal_source == "default" and off.exif == ""
    given = ClassicalCalibrator(focal_px=650.0).calibrate(BLANK, segs, exif=exif)
    assert given.focal_source == "given" and given.focal_px == pytest.approx(650.0) and given.exif == ""


def test_an_exif_focal_gives_way_where_the_vanishing_points_fix_the_focal():
    # Two finite horizontal VPs and the zenith: an EXIF focal 20 % long pulls the result by well under 1 %.
    focal = (H / 2) / math.tan(math.radians(50.0) / 2)
    segs = project_segments(manhattan_frame(9.0, -3.0, 35.0), focal, W, H, per_direction=40, seed=8)
    long = ExifFocal(focal_35mm=1.2 * focal * FRAME_35MM_DIAGONAL / 800.0)
    cal = ClassicalCalibrator().calibrate(BLANK, segs, exif=long)
    assert cal.focal_source == "exif" and 0.0005 < math.log(cal.focal_px / focal) < 0.004


def test_unusable_or_malformed_exif_leaves_the_blind_result_and_says_why():
    segs = project_segments(manhattan_frame(0.0, 0.0, 0.0), 700.0, W, H, per_direction=40, seed=7)
    blind = ClassicalCalibrator(exif=False).calibrate(BLANK, segs)
    for reading, note in [(None, "none"),
                          (ExifError("the EXIF block starts with b'XX'"), "ignored: the EXIF block starts with b'XX'"),
                          (ExifFocal(focal_35mm=26.0, pixel_size=(4032, 2268)),      # 16:9, this one 4:3
                           "ignored: EXIF records a 4032x2268 image and this one is 640x480: cropped, so its focal "
                           "is not the recorded one"),
                          (ExifFocal(focal_35mm=65535.0), "ignored: EXIF FocalLengthIn35mmFilm 65535 mm gives "
                                                          "1.212e+06 px, no focal of a 640x480 image")]:
        cal = ClassicalCalibrator().calibrate(BLANK, segs, exif=reading)
        assert cal.exif == note and cal.focal_source == "default"
        np.testing.assert_array_equal(cal.horizon, blind.horizon)
        assert cal.focal_px == blind.focal_px
    with pytest.raises(InvalidOptionError, match="exif must be an ExifFocal, an ExifError or None, got str"):
        ClassicalCalibrator().calibrate(BLANK, segs, exif="26mm")
    with pytest.raises(InvalidOptionError, match="exif must be True or False"):
        ClassicalCalibrator(exif="yes")


def test_a_photo_file_is_read_with_its_exif_and_a_batch_takes_one_reading_each(tmp_path):
    bgr = photo("brick")
    h, w = bgr.shape[:2]
    path = tmp_path / "brick.jpg"
    path.write_bytes(encoded(bgr, "JPEG", pil_exif(f35=30, px=w, py=h)))
    cal = ClassicalCalibrator().calibrate(path)
    focal = 30.0 * math.hypot(w, h) / FRAME_35MM_DIAGONAL
    assert cal.focal_source == "exif"
    assert cal.exif == f"EXIF FocalLengthIn35mmFilm 30 mm: {focal:.1f} px, a prior of σ 0.1"
    decoded = cv2.imread(str(path))
    same = ClassicalCalibrator().calibrate(decoded, exif=exif_reading(path))
    np.testing.assert_array_equal(same.horizon, cal.horizon)
    assert same.focal_px == cal.focal_px and same.exif == cal.exif
    batch = ClassicalCalibrator().calibrate_batch([decoded, decoded], exif=[exif_reading(path), None],
                                                  errors="return")
    assert batch[0].exif == cal.exif and batch[1].exif == "none"
    with pytest.raises(InvalidOptionError, match=r"one reading per image \(2\)"):
        ClassicalCalibrator().calibrate_batch([decoded, decoded], exif=[None])


def test_the_collection_worker_reads_exif_from_the_bytes_and_from_the_path(tmp_path):
    bgr = photo("brick")
    h, w = bgr.shape[:2]
    data = encoded(bgr, "JPEG", pil_exif(f35=30, px=w, py=h))
    path = tmp_path / "brick.jpg"
    path.write_bytes(data)
    worker = CalibratorWorker(None, None, 1, {}, include_lines=False)
    by_bytes = worker({"input": np.array([str(path)]), "index": np.array([0]), "bytes": np.array([data], object)})
    by_path = worker({"input": np.array([str(path)]), "index": np.array([0]), "path": np.array([str(path)])})
    for table in (by_bytes, by_path):
        row = table.to_pylist()[0]
        assert row["ok"], row["error"]
        quality = json.loads(row["quality"])
        assert quality["focal_source"] == "exif" and quality["exif"].startswith("EXIF FocalLengthIn35mmFilm 30 mm")
    off = CalibratorWorker(None, None, 1, {"exif": False}, include_lines=False)
    row = off({"input": np.array([str(path)]), "index": np.array([0]), "path": np.array([str(path)])}).to_pylist()[0]
    assert json.loads(row["quality"])["exif"] == ""


def test_a_photo_turned_by_its_orientation_tag_keeps_its_exif_focal(tmp_path):
    # OpenCV applies EXIF Orientation 6 (turn 90°): the decoded image is 240×320 while EXIF records 320×240.
    exif = pil_exif(f35=26, px=320, py=240)
    exif[0x0112] = 6
    path = tmp_path / "turned.jpg"
    path.write_bytes(encoded(cv2.resize(photo("brick"), (320, 240)), "JPEG", exif))
    cal = ClassicalCalibrator().calibrate(path)
    assert cal.image_size == (240, 320)
    focal = 26 * 400 / FRAME_35MM_DIAGONAL
    assert cal.exif == f"EXIF FocalLengthIn35mmFilm 26 mm: {focal:.1f} px, a prior of σ 0.1"


# --------------------------------------------------------------------------- the CLI

def test_calibrate_reports_the_exif_focal_and_no_exif_turns_it_off(tmp_path, capsys):
    bgr = photo("brick")
    h, w = bgr.shape[:2]
    path = tmp_path / "brick.jpg"
    path.write_bytes(encoded(bgr, "JPEG", pil_exif(f35=30, px=w, py=h)))
    assert main(["calibrate", str(path), "--json"]) == 0
    quality = json.loads(capsys.readouterr().out)["quality"]
    assert quality["exif"].startswith("EXIF FocalLengthIn35mmFilm 30 mm: ")
    assert main(["calibrate", str(path), "--json", "--no-exif"]) == 0
    quality = json.loads(capsys.readouterr().out)["quality"]
    assert quality["exif"] == "" and quality["focal_source"] != "exif"
    assert main(["calibrate", str(path), "--no-exif", "--model", str(tmp_path / "m.onnx")]) == 2
    assert "--no-exif are for the classical calibrator" in capsys.readouterr().err


# --------------------------------------------------------------------------- eval

def test_eval_takes_each_photos_exif_focal_and_records_the_switch(tmp_path):
    from runtime.evaluation import synth
    from runtime.evaluation.datasets import read_dataset
    from runtime.evaluation.evaluate import dataset_camera, evaluate

    root = tmp_path / "set"
    synth.write_dataset(root, 2, seed=3, width=320, height=240)
    items, _ = read_dataset("synthetic", root)
    for item in items:                                # EXIF 30 % long, injected without re-encoding the pixels
        focal = 1.3 * dataset_camera(item, 320, 240)["focal_px"]
        entries = [(FOCAL_35, 3, 1, struct.pack("<H", round(focal * FRAME_35MM_DIAGONAL / 400.0)))]
        item.image.write_bytes(with_app1(item.image.read_bytes(), tiff_block("<", entries)))
    on = evaluate(items, ClassicalCalibrator()).rows
    off = evaluate(items, ClassicalCalibrator(exif=False)).rows
    for a, b in zip(on, off):
        # The prior pulls the FoV towards the EXIF's (narrower) one; without it the FoV is the blind one.
        assert a["pred-fovy"] < b["pred-fovy"], (a, b)
        assert a["focal-source"] == "exif" and b["focal-source"] == "vanishing points"
        assert a["exif"].startswith("EXIF FocalLengthIn35mmFilm ") and b["exif"] == ""
    for flags, out in (([], "on"), (["--no-exif"], "off")):
        assert main(["eval", "--dataset", "synthetic", "--root", str(root), "--model", "classical", *flags,
                     "--out", str(tmp_path / out), "--no-progress"]) == 0
    assert json.loads((tmp_path / "off" / "summary.json").read_text())["exif"] is False
    # per_image.csv says what each photo's EXIF gave, as the result's quality does.
    written = {r["filename"]: r["exif"] for r in csv.DictReader((tmp_path / "on" / "per_image.csv").open())}
    assert sorted(written.values()) == sorted(a["exif"] for a in on) and all(written.values())
    assert {r["exif"] for r in csv.DictReader((tmp_path / "off" / "per_image.csv").open())} == {""}
