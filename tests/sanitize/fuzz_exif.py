"""Fuzz the EXIF reader and the size probe (atheris): crafted JPEG / PNG / WebP / TIFF files around a valid
EXIF block.

``read_exif_focal`` must return None or an ``ExifFocal``, or raise a one-line ExifError, and the same bytes
read as a file (``exif_focal_of_file``) must give the same; the focal it gives any image size must be a
finite number > 0 or None with a reason. The size probe (``declared_size``, ``late_size``) must give None or
two ints, or (``late_size``) a JpegMarkersError. Any other exception is a bug.
Usage (from the checkout's root): python -m tests.sanitize.fuzz_exif -max_total_time=60
"""
from __future__ import annotations

import math
import os
import struct
import sys
import tempfile
import zlib

import atheris

with atheris.instrument_imports():
    from runtime.pipeline.exif import ExifError, ExifFocal, exif_focal_of_file, read_exif_focal
    from runtime.pipeline.image_header import JpegMarkersError, declared_size, late_size


def _block() -> bytes:
    """A little-endian EXIF block: IFD0 (Orientation, the Exif IFD pointer) → the Exif IFD with the lens tags,
    its rationals out of line after it."""
    rationals = [(0x920A, (58, 10)), (0xA20E, (30000, 10)), (0xA404, (2, 1))]
    inline = [(0xA405, 3, struct.pack("<H", 28)), (0xA002, 4, struct.pack("<I", 4000)),
              (0xA003, 4, struct.pack("<I", 3000)), (0xA210, 3, struct.pack("<H", 2))]
    exif_at = 8 + 2 + 12 * 2 + 4
    data_at = exif_at + 2 + 12 * (len(inline) + len(rationals)) + 4
    entries = [(t, k, v) for t, k, v in inline] + [(t, 5, struct.pack("<I", data_at + 8 * i))
                                                   for i, (t, _) in enumerate(rationals)]
    ifd0 = struct.pack("<H", 2) + struct.pack("<HHIHH", 0x0112, 3, 1, 6, 0) \
        + struct.pack("<HHII", 0x8769, 4, 1, exif_at) + struct.pack("<I", 0)
    exif = struct.pack("<H", len(entries)) + b"".join(struct.pack("<HHI", t, k, 1) + v.ljust(4, b"\0")
                                                      for t, k, v in entries) + struct.pack("<I", 0)
    values = b"".join(struct.pack("<II", *r) for _, r in rationals)
    return b"II*\x00" + struct.pack("<I", 8) + ifd0 + exif + values


def _reading(read) -> ExifFocal | str | None:
    """``read()``'s result, or the message of the ExifError it raised (comparable across paths)."""
    try:
        return read()
    except ExifError as exc:
        return str(exc)


BLOCK = _block()
# One file rewritten for each input, unlinked at once: libFuzzer exits without Python's cleanup, and a
# named temporary file would be left behind by every run. Linux reopens it through /proc while it is open.
_FD, _NAME = tempfile.mkstemp(prefix="fuzz_exif_", suffix=".img")
os.unlink(_NAME)
FILE = os.fdopen(_FD, "w+b")
FILE_PATH = f"/proc/self/fd/{_FD}"
CONTAINERS = (
    lambda b: b"\xff\xd8\xff\xe1" + struct.pack(">H", len(b) + 8) + b"Exif\x00\x00" + b + b"\xff\xda",
    lambda b: b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(b)) + b"eXIf" + b + struct.pack(">I", zlib.crc32(b)),
    lambda b: b"RIFF\x00\x00\x00\x00WEBP" + b"EXIF" + struct.pack("<I", len(b)) + b,
    lambda b: b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 3) + b"IDAT" + b"\x78\x9c\x03" + bytes(4)  # after IDAT
    + struct.pack(">I", len(b)) + b"eXIf" + b + struct.pack(">I", zlib.crc32(b)),
    lambda b: b,                                       # a TIFF file: the block is the file
    lambda b: b"\xff\xd8\xff\xed\x00\x06SOFI\x00\x17\xff\xff"       # a JPEG: stray and fill bytes first
    + b"\xff\xe1" + struct.pack(">H", len(b) + 8) + b"Exif\x00\x00" + b
    + b"\xff\xc0\x00\x11\x08\x01\xe0\x02\x80\x03" + bytes(9) + b"\xff\xda",
    lambda b: b"P6\n#" + b + b"\n#\r640 480\n255\n",     # a PNM (no EXIF): the size probe after a comment
)


@atheris.instrument_func
def one_input(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    block = bytearray(BLOCK)
    for _ in range(fdp.ConsumeIntInRange(0, 8)):       # flip bytes of the valid block
        block[fdp.ConsumeIntInRange(0, len(block) - 1)] = fdp.ConsumeIntInRange(0, 255)
    if fdp.ConsumeBool():
        block = block[:fdp.ConsumeIntInRange(0, len(block))]
    head = CONTAINERS[fdp.ConsumeIntInRange(0, len(CONTAINERS) - 1)](bytes(block))
    if head and fdp.ConsumeBool():                     # or the container's own bytes mangled too
        head = bytearray(head)
        head[fdp.ConsumeIntInRange(0, len(head) - 1)] = fdp.ConsumeIntInRange(0, 255)
        head = bytes(head)
    head += fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 64))
    exif = _reading(lambda: read_exif_focal(head))
    FILE.seek(0)
    FILE.truncate()
    FILE.write(head)
    FILE.flush()
    # The same bytes as a file (read where they are looked at, not whole) give the same answer.
    assert _reading(lambda: exif_focal_of_file(FILE_PATH)) == exif, head
    for probe in (declared_size, late_size):
        try:
            size = probe(head)
        except JpegMarkersError:
            assert probe is late_size
            continue
        assert size is None or (len(size) == 2 and all(isinstance(v, int) for v in size)), (probe, size)
    if isinstance(exif, str):
        assert "\n" not in exif, exif
        return
    if exif is None:
        return
    assert isinstance(exif, ExifFocal)
    w, h = fdp.ConsumeIntInRange(1, 100000), fdp.ConsumeIntInRange(1, 100000)
    focal, why = exif.focal_px(w, h)
    assert isinstance(why, str) and why
    assert focal is None or (math.isfinite(focal) and focal > 0), (exif, focal)


if __name__ == "__main__":
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()
